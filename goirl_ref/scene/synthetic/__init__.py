"""The synthetic-data generator: random road layouts, traffic on them, recorded scenes, the dataset.

    layouts     map layout families (``make_map``) and scenes on them (``make_scenario(s)``)
    real_maps   the ``real_map`` family: crops of real Argoverse 2 maps (``load_real_maps``, ``make_real_map``)
    config      ``TrafficConfig``: the settings of the traffic model
    lane_graph  a ``MapData`` lane graph as arrays (smoothed centerlines, curve speeds, routes)
    traffic     the traffic model (IDM, route choice, lane changes) on any lane graph
    recording   scenes from traffic runs (``RecordingConfig``): focal choice, manoeuvre labels, noise
    kinematics  focal kinds (moving / slow / starting / stopping / stationary), parked cars, ``focal_mix``
    realism     the realism report of a split, and beside real Argoverse 2 sensor logs
    dataset     the scaled-down dataset: generated splits and their realism report
    toy_data    the committed scenes in ``toy_data/`` (``python -m goirl_ref.scene.synthetic.toy_data``)
"""
from goirl_ref.scene.synthetic.config import TrafficConfig
from goirl_ref.scene.synthetic.lane_graph import LaneGraph, build_lane_graph
from goirl_ref.scene.synthetic.traffic import TrafficResult, idm_acceleration, simulate_traffic, simulate_traffic_batch
from goirl_ref.scene.synthetic.recording import (MANEUVERS, FocalInfo, RecordingConfig, classify_future,
                                                 classify_futures, focal_candidates, scenarios_on_map,
                                                 scenarios_on_maps, split_options)
from goirl_ref.scene.synthetic.layouts import LAYOUT_WEIGHTS, LAYOUTS, make_map, make_scenario, make_scenarios
from goirl_ref.scene.synthetic.real_maps import REAL_LAYOUT, load_real_maps, make_real_map
from goirl_ref.scene.synthetic.dataset import generate_dataset, load_generated_split, realism_report

__all__ = [
    "TrafficConfig", "LaneGraph", "build_lane_graph", "TrafficResult", "idm_acceleration", "simulate_traffic",
    "simulate_traffic_batch", "MANEUVERS", "FocalInfo", "RecordingConfig", "split_options", "classify_future",
    "classify_futures", "focal_candidates", "scenarios_on_map", "scenarios_on_maps", "LAYOUT_WEIGHTS", "LAYOUTS",
    "make_map", "make_scenario", "make_scenarios", "REAL_LAYOUT", "load_real_maps", "make_real_map",
    "generate_dataset", "load_generated_split", "realism_report",
]
