"""The ``real_map`` layout family: the traffic model on crops of real Argoverse 2 lane graphs.

The six synthetic families (``layouts.py``) are regular; real maps have parking lanes, wide drivable
areas, irregular junctions and lanes that end at the map's edge. ``make_real_map`` cuts a square of
``2 CROP_HALF`` metres (about the size of a synthetic layout) around a random point of a random
drivable lane out of one of the maps ``load_real_maps`` read, and ``real_lane_graph`` builds the lane
graph the traffic model (``traffic.py``) runs on:

* lanes: every lane with a centerline point inside the square, whole, with its successors,
  predecessors, neighbours and centerline as in the file; drivable areas: every polygon whose bounding
  box overlaps the kept lanes' (whole polygons, so each kept lane stays covered);
* lane ends: a lane naming successors that were cropped away or are not in the file leads off the
  map, and vehicles leave at its end (as at the edges of a synthetic layout); a lane whose
  ``successors`` list is empty in the file is a dead end (a parking lane, a closed road), and vehicles
  stop before its end (``build_lane_graph(stop_at_dead_ends=True)``);
* lanes whose predecessors were cropped away are entries, where new vehicles appear.

Coordinates stay in the map's city frame (preprocessing moves scenes to the agent frame anyway).
``layouts.make_scenarios(real_maps=..., real_map_share=...)`` mixes these runs into the layout mix.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from goirl_ref.scene.av2 import load_map
from goirl_ref.scene.scenario import MapData
from goirl_ref.scene.synthetic.config import TrafficConfig
from goirl_ref.scene.synthetic.lane_graph import LaneGraph, build_lane_graph

REAL_LAYOUT = "real_map"      # the family's name in scene ids (``syn-real_map-...``) and cities
MAP_PATTERN = "log_map_archive_*.json"
CROP_HALF = 90.0              # m, half the side of the square cut out of a real map


def find_map_files(path) -> list:
    """``path`` itself (a map archive JSON) or every ``log_map_archive_*.json`` below the folder ``path``,
    sorted; ValueError if there is none."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise ValueError(f"real maps: {path} is neither a map archive file nor a folder")
    files = sorted(path.rglob(MAP_PATTERN))
    if not files:
        raise ValueError(f"real maps: no {MAP_PATTERN} file below {path}")
    return files


def load_real_maps(path, config: TrafficConfig = TrafficConfig()) -> list:
    """The ``MapData`` of every map file of ``path`` (``find_map_files``), each checked to hold a
    drivable lane (``lane_type`` in ``config.lane_types``); malformed files raise the reader's
    ValueError, a map without drivable lanes a ValueError naming the file."""
    maps = []
    for file in find_map_files(path):
        map_data = load_map(file)
        if not _drivable_ids(map_data, config):
            raise ValueError(f"real maps: {file} has no drivable lane (lane_type in {config.lane_types})")
        maps.append(map_data)
    return maps


def map_files_record(path) -> list:
    """``[{"file": name, "sha256": first 16 hex digits of its bytes}, ...]`` of the map files of ``path``
    (what a dataset manifest records of the real maps it used)."""
    return [dict(file=f.name, sha256=hashlib.sha256(f.read_bytes()).hexdigest()[:16]) for f in find_map_files(path)]


def _drivable_ids(map_data: MapData, config: TrafficConfig) -> list:
    return [k for k, l in map_data.lanes.items() if l.lane_type in config.lane_types and len(l.centerline) >= 2]


def crop_map(map_data: MapData, centre, half_size: float = CROP_HALF) -> MapData:
    """The lanes of ``map_data`` with a centerline point in the square ``|p - centre|_inf <= half_size``
    (whole: the same ``LaneSegment`` objects, so links to dropped lanes dangle and ``build_lane_graph``
    ignores them) and the drivable-area polygons whose bounding box overlaps the kept lanes'. ValueError
    if no lane is in the square."""
    centre = np.asarray(centre, dtype=np.float64).reshape(2)
    lanes = {k: l for k, l in map_data.lanes.items()
             if np.any(np.abs(np.asarray(l.centerline) - centre).max(axis=1) <= half_size)}
    if not lanes:
        raise ValueError(f"crop_map: no lane within {half_size} m of {centre.tolist()}")
    points = np.concatenate([np.concatenate([l.centerline, l.left_boundary, l.right_boundary]) for l in lanes.values()])
    lo, hi = points.min(axis=0), points.max(axis=0)
    areas = [a for a in map_data.drivable_areas if np.all(a.min(axis=0) <= hi) and np.all(a.max(axis=0) >= lo)]
    return MapData(lanes=lanes, drivable_areas=areas)


def make_real_map(rng: np.random.Generator, maps: list, config: TrafficConfig = TrafficConfig()) -> MapData:
    """A crop (``crop_map``) of a map drawn uniformly from ``maps`` around a centerline point of one of
    its drivable lanes, the lane drawn in proportion to its length (so the many short junction connectors
    do not dominate the crop centres)."""
    if not maps:
        raise ValueError("make_real_map: no real map given")
    map_data = maps[int(rng.integers(len(maps)))]
    ids = _drivable_ids(map_data, config)
    lines = [np.asarray(map_data.lanes[k].centerline) for k in ids]
    length = np.array([np.hypot(*np.diff(c, axis=0).T).sum() for c in lines])
    if not np.all(np.isfinite(length)) or length.sum() <= 0:
        raise ValueError("make_real_map: the map's drivable lanes have no finite length")
    line = lines[int(rng.choice(len(lines), p=length / length.sum()))]
    return crop_map(map_data, line[int(rng.integers(len(line)))])


def real_lane_graph(map_data: MapData, config: TrafficConfig = TrafficConfig()) -> LaneGraph:
    """``build_lane_graph`` of a real-map crop: lanes with an empty successor list are dead ends."""
    return build_lane_graph(map_data, config, stop_at_dead_ends=True)
