"""Scenes: the ``Scenario`` data model and everything that makes or reads one.

    scenario    Scenario / MapData / LaneSegment, validation, .npz storage
    barricade   barricades (``block``), lane routes, the exit-arm block and its measures
    av2         Argoverse 2 reader and writer (parquet + map JSON), no av2 package needed
    synthetic   synthetic intersections (layout families with randomised geometry)
    traffic     lane-graph traffic model (IDM, route choice, lane changes) on any map
    recording   scenes from traffic runs: focal choice, manoeuvre labels, tracking noise, view radius
    dataset     the scaled-down dataset: generated splits and their realism report
    preprocess  agent frame, lane graph, drivable-area lattice, grids, demonstrations
"""
