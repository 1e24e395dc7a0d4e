"""Scenes: the ``Scenario`` data model and everything that makes or reads one.

    scenario    Scenario / MapData / LaneSegment, validation, time slicing
    npz         .npz storage of a Scenario (``save_scenario_npz`` / ``load_scenario_npz``)
    geometry    polyline resampling, normals and offsets, angle wrapping, the Bernstein basis
    barricade   barricades (``block``), lane routes, the exit-arm block and its measures
    av2         Argoverse 2 reader and writer (parquet + map JSON), no av2 package needed
    av2_sensor  Argoverse 2 sensor logs -> forecasting windows (feather + map JSON)
    av2_toy_data  the real Argoverse 2 files in ``toy_data/argoverse2`` (paths) and their trimming
    barricade   barricades for the drivable-area experiment
    synthetic/  the synthetic-data generator: layouts, traffic, recording, dataset, toy_data
    preprocess  agent frame, lane graph, drivable-area lattice, grids, demonstrations
    timing      milliseconds per preprocessing stage (``benchmark_preprocess``)
"""
