"""Argoverse 2 motion-forecasting reader and writer, without the ``av2`` package.

A scenario folder holds ``scenario_<id>.parquet`` (one row per track and observed time step, 10 Hz,
110 steps of which the first 50 are ``observed``) and ``log_map_archive_<id>.json`` (lane segments,
drivable areas, pedestrian crossings). ``load_scenario`` places the rows by ``timestep`` into
(N, 110, 2) arrays with a validity mask and slices ``n_observed`` / ``n_future`` steps around the present
step (the last observed one): the default 20 / 30 keeps steps 30..79 (Argoverse 1 style, as GoIRL's
AV1 experiments), ``n_observed=50, n_future=60`` (or ``None, None``) keeps the full AV2 horizon.
``save_scenario`` writes both files in the same schema, so synthetic scenes round-trip.

Parquet columns (AV2 schema; ``object_category`` is the AV2 track category 0..3):
observed, track_id, object_type, object_category, timestep, position_x, position_y, heading,
velocity_x, velocity_y, scenario_id, start_timestamp, end_timestamp (ns), num_timestamps,
focal_track_id, city (and map_id, slice_id, which are ignored on reading).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .geometry import resample_polyline_by_count
from .scenario import LaneSegment, MapData, Scenario, slice_time, validate_scenario

AV_TRACK_ID = "AV"                 # the autonomous vehicle's track id in AV2 files
NUM_CENTERLINE_INTERP_PTS = 10     # av2.geometry.interpolate: points of a centerline derived from boundaries
BLOCKED_REGIONS_KEY = "goirl_blocked_regions"   # our extension key in the map JSON (ignored by av2)

# column -> expected kind; "number" accepts int or float
SCENARIO_COLUMNS = {
    "observed": "bool", "track_id": "string", "object_type": "string", "object_category": "int",
    "timestep": "int", "position_x": "float", "position_y": "float", "heading": "float",
    "velocity_x": "float", "velocity_y": "float", "scenario_id": "string", "start_timestamp": "number",
    "end_timestamp": "number", "num_timestamps": "int", "focal_track_id": "string", "city": "string",
}
_PER_FILE = ("scenario_id", "start_timestamp", "end_timestamp", "num_timestamps", "focal_track_id", "city")
_KIND_CHECK = {
    "bool": pa.types.is_boolean, "int": pa.types.is_integer, "float": pa.types.is_floating,
    "number": lambda t: pa.types.is_integer(t) or pa.types.is_floating(t),
    "string": lambda t: pa.types.is_string(t) or pa.types.is_large_string(t),
}
LANE_KEYS = ("id", "left_lane_boundary", "right_lane_boundary", "predecessors", "successors",
             "left_neighbor_id", "right_neighbor_id", "is_intersection", "lane_type")


# ---------------------------------------------------------------------------------------------------
# Map
# ---------------------------------------------------------------------------------------------------

def _points(value, where: str, name: str, min_points: int) -> np.ndarray:
    """AV2 point list ``[{"x": .., "y": .., "z": ..}, ...]`` -> (P, 2) float64 (z dropped)."""
    try:
        if not isinstance(value, list):
            raise TypeError("not a list")
        xy = np.array([[p["x"], p["y"]] for p in value], dtype=np.float64).reshape(-1, 2)
    except (TypeError, KeyError, ValueError) as err:
        raise ValueError(f"{where}: '{name}' must be a list of {{'x', 'y', 'z'}} points ({err})") from None
    if len(xy) < min_points or not np.all(np.isfinite(xy)):
        raise ValueError(f"{where}: '{name}' needs at least {min_points} finite points, got {len(xy)}")
    return xy


def _lane_id(value, where: str, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{where}: '{name}' must be a non-negative int lane id, got {value!r}")
    return value


def _parse_lane(raw, key: str, where: str) -> LaneSegment:
    where = f"{where}: lane_segments[{key!r}]"
    if not isinstance(raw, dict):
        raise ValueError(f"{where} must be an object, got {type(raw).__name__}")
    missing = [k for k in LANE_KEYS if k not in raw]
    if missing:
        raise ValueError(f"{where}: missing key {missing[0]!r}")
    lane_id = _lane_id(raw["id"], where, "id")
    if str(lane_id) != str(key):
        raise ValueError(f"{where}: 'id' {lane_id} differs from its key")
    left = _points(raw["left_lane_boundary"], where, "left_lane_boundary", 2)
    right = _points(raw["right_lane_boundary"], where, "right_lane_boundary", 2)
    if "centerline" in raw:
        centerline = _points(raw["centerline"], where, "centerline", 2)
    else:   # the official API: mean of both boundaries resampled to 10 points
        centerline = 0.5 * (resample_polyline_by_count(left, NUM_CENTERLINE_INTERP_PTS)
                            + resample_polyline_by_count(right, NUM_CENTERLINE_INTERP_PTS))
    n = len(centerline)
    ids = {}
    for name in ("predecessors", "successors"):
        if not isinstance(raw[name], list):
            raise ValueError(f"{where}: '{name}' must be a list of lane ids, got {raw[name]!r}")
        ids[name] = [_lane_id(v, where, name) for v in raw[name]]
    for name in ("left_neighbor_id", "right_neighbor_id"):
        ids[name] = None if raw[name] is None else _lane_id(raw[name], where, name)
    if not isinstance(raw["is_intersection"], bool):
        raise ValueError(f"{where}: 'is_intersection' must be true or false, got {raw['is_intersection']!r}")
    if not isinstance(raw["lane_type"], str):
        raise ValueError(f"{where}: 'lane_type' must be a string, got {raw['lane_type']!r}")
    return LaneSegment(
        id=lane_id, centerline=centerline,
        left_boundary=left if len(left) == n else resample_polyline_by_count(left, n),
        right_boundary=right if len(right) == n else resample_polyline_by_count(right, n),
        predecessors=ids["predecessors"], successors=ids["successors"],
        left_neighbor=ids["left_neighbor_id"], right_neighbor=ids["right_neighbor_id"],
        is_intersection=raw["is_intersection"], lane_type=raw["lane_type"])


def _read_map(json_path) -> tuple:
    """(MapData, blocked regions) of a ``log_map_archive_*.json``."""
    path = Path(json_path)
    if not path.is_file():
        raise ValueError(f"{path}: map file not found")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a valid JSON map archive ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: the map archive must be a JSON object")
    for key in ("lane_segments", "drivable_areas"):
        if not isinstance(data.get(key), dict):
            raise ValueError(f"{path}: missing key '{key}' (an object keyed by id)")
    if not data["lane_segments"]:
        raise ValueError(f"{path}: 'lane_segments' is empty (a map needs at least one lane)")
    lanes = {}
    for key, raw in data["lane_segments"].items():
        lane = _parse_lane(raw, key, str(path))
        lanes[lane.id] = lane
    drivable = []
    for key, raw in data["drivable_areas"].items():
        if not isinstance(raw, dict) or "area_boundary" not in raw:
            raise ValueError(f"{path}: drivable_areas[{key!r}]: missing key 'area_boundary'")
        drivable.append(_points(raw["area_boundary"], f"{path}: drivable_areas[{key!r}]", "area_boundary", 3))
    blocked = data.get(BLOCKED_REGIONS_KEY, [])
    if not isinstance(blocked, list):
        raise ValueError(f"{path}: '{BLOCKED_REGIONS_KEY}' must be a list of point lists")
    blocked = [_points(b, f"{path}: {BLOCKED_REGIONS_KEY}[{i}]", "points", 3) for i, b in enumerate(blocked)]
    return MapData(lanes=lanes, drivable_areas=drivable), blocked


def load_map(json_path) -> MapData:
    """Read an AV2 ``log_map_archive_*.json`` into ``MapData`` (x, y only; z is ignored).

    Lanes are keyed by int id. ``centerline`` comes from the file's ``centerline`` key; when absent it
    is derived as the official API does: the mean of both boundaries resampled to 10 points by arc
    length. Boundaries whose point count differs from the centerline's are resampled to it (equal
    counts are kept as they are, so written maps read back exactly). Drivable areas are the
    ``area_boundary`` polygons in file order; pedestrian crossings are not used. Dangling lane ids
    (neighbours outside this local map) are kept. Malformed content raises ValueError naming the file,
    the lane / area and the key.
    """
    return _read_map(json_path)[0]


def _point_list(points: np.ndarray) -> list:
    return [{"x": float(x), "y": float(y), "z": 0.0} for x, y in points]


def save_map(map_data: MapData, json_path, blocked_regions: Optional[list] = None) -> Path:
    """Write ``map_data`` as an AV2 ``log_map_archive`` JSON (z = 0, mark types "NONE").

    Drivable areas get ids 0..M-1; ``blocked_regions``, if any, go under the extension key
    ``goirl_blocked_regions`` that AV2 tools ignore. Floats are written exactly (``repr``).
    """
    if not map_data.lanes:
        raise ValueError(f"{json_path}: cannot write a map without lanes (the reader rejects empty maps)")
    lanes = {str(lane.id): {
        "centerline": _point_list(lane.centerline), "id": int(lane.id),
        "is_intersection": bool(lane.is_intersection), "lane_type": str(lane.lane_type),
        "left_lane_boundary": _point_list(lane.left_boundary), "left_lane_mark_type": "NONE",
        "left_neighbor_id": None if lane.left_neighbor is None else int(lane.left_neighbor),
        "predecessors": [int(i) for i in lane.predecessors],
        "right_lane_boundary": _point_list(lane.right_boundary), "right_lane_mark_type": "NONE",
        "right_neighbor_id": None if lane.right_neighbor is None else int(lane.right_neighbor),
        "successors": [int(i) for i in lane.successors],
    } for lane in map_data.lanes.values()}
    areas = {str(i): {"area_boundary": _point_list(p), "id": i} for i, p in enumerate(map_data.drivable_areas)}
    data = {"drivable_areas": areas, "lane_segments": lanes, "pedestrian_crossings": {}}
    if blocked_regions:
        data[BLOCKED_REGIONS_KEY] = [_point_list(p) for p in blocked_regions]
    path = Path(json_path)
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


# ---------------------------------------------------------------------------------------------------
# Scenario
# ---------------------------------------------------------------------------------------------------

def _find_file(folder: Path, pattern: str) -> Path:
    """The one file matching ``pattern`` in ``folder`` (preferring ``<pattern with folder name>``)."""
    matches = sorted(folder.glob(pattern))
    named = [m for m in matches if m.name == pattern.replace("*", folder.name)]
    if len(matches) == 1 or named:
        return (named or matches)[0]
    what = "no" if not matches else f"{len(matches)}"
    raise ValueError(f"{folder}: expected one file {pattern}, found {what}")


def _read_columns(path: Path) -> dict:
    """The AV2 columns of a scenario parquet as numpy arrays, type- and null-checked."""
    if not path.is_file():
        raise ValueError(f"{path}: scenario file not found")
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as err:
        raise ValueError(f"{path}: not a readable parquet file ({err})") from None
    if table.num_rows == 0:
        raise ValueError(f"{path}: the scenario table has no rows")
    columns = {}
    for name, kind in SCENARIO_COLUMNS.items():
        if name not in table.column_names:
            raise ValueError(f"{path}: missing column '{name}'")
        column = table.column(name)
        if pa.types.is_dictionary(column.type):
            column = column.cast(column.type.value_type)
        if not _KIND_CHECK[kind](column.type):
            raise ValueError(f"{path}: column '{name}' has type {column.type}, expected {kind}")
        if column.null_count:
            raise ValueError(f"{path}: column '{name}' has {column.null_count} null entries")
        values = column.to_numpy(zero_copy_only=False)
        columns[name] = values.astype(np.str_) if kind == "string" else values
    for name in _PER_FILE:
        if np.any(columns[name] != columns[name][0]):
            raise ValueError(f"{path}: column '{name}' must hold one value for the whole file")
    return columns


def load_scenario(folder, n_observed: Optional[int] = 20, n_future: Optional[int] = 30) -> Scenario:
    """Read an AV2 scenario folder into a ``Scenario`` (world frame, metres, seconds).

    Steps: rows -> (track, timestep) cells of full (N, num_timestamps) arrays (tracks in order of first
    appearance, ``valid`` where a row exists); the present step is the last ``observed`` one; keep
    ``n_observed`` steps up to it and ``n_future`` after it (``None`` = all available); drop tracks with
    no row in that window. ``track_categories`` come from ``object_category``; ``av_index`` is the
    track "AV" (None if absent or not in the window); timestamps are ``linspace(start, end, num) / 1e9``.

    Malformed input raises ValueError naming the file and the field: missing file or column, wrong
    column type, nulls, NaN/inf values, timesteps outside ``[0, num_timestamps)``, duplicated
    (track, timestep) rows, ``observed`` not marking exactly the first steps, a focal track id absent
    from the tracks, a track that changes type, a window longer than the file, an invalid map.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{folder}: scenario folder not found")
    path = _find_file(folder, "scenario_*.parquet")
    map_data, blocked = _read_map(_find_file(folder, "log_map_archive_*.json"))
    c = _read_columns(path)
    n_steps = int(c["num_timestamps"][0])
    steps = c["timestep"].astype(np.int64)
    if n_steps < 1 or np.any((steps < 0) | (steps >= n_steps)):
        raise ValueError(f"{path}: column 'timestep' must lie in [0, num_timestamps = {n_steps})")
    unique_ids, first_row, inverse = np.unique(c["track_id"], return_index=True, return_inverse=True)
    order = np.argsort(first_row)                                   # tracks by first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    agent = rank[inverse]                                           # (R,) row -> agent index
    track_ids = [str(t) for t in unique_ids[order]]
    cell = agent * n_steps + steps
    if len(np.unique(cell)) != len(cell):
        raise ValueError(f"{path}: columns 'track_id', 'timestep': a track has two rows for one timestep")
    for name in ("object_type", "object_category"):
        if np.any(c[name] != c[name][first_row[order]][agent]):
            raise ValueError(f"{path}: column '{name}' changes within a track")
    for name in ("position_x", "position_y", "heading", "velocity_x", "velocity_y"):
        bad = ~np.isfinite(c[name])
        if np.any(bad):
            row = np.flatnonzero(bad)[0]
            raise ValueError(f"{path}: column '{name}' is NaN/inf on {bad.sum()} rows "
                             f"(first: track {str(c['track_id'][row])!r}, timestep {steps[row]})")
    n_history = int(steps[c["observed"]].max()) + 1 if c["observed"].any() else 0
    if n_history == 0 or np.any(c["observed"] != (steps < n_history)):
        raise ValueError(f"{path}: column 'observed' must be True exactly on the timesteps before the "
                         f"present (here < {n_history})")
    focal_id = str(c["focal_track_id"][0])
    if focal_id not in track_ids:
        raise ValueError(f"{path}: column 'focal_track_id': track {focal_id!r} has no rows")
    n_agents = len(track_ids)
    positions = np.zeros((n_agents, n_steps, 2))
    velocities = np.zeros((n_agents, n_steps, 2))
    headings = np.zeros((n_agents, n_steps))
    valid = np.zeros((n_agents, n_steps), dtype=bool)
    positions[agent, steps] = np.stack([c["position_x"], c["position_y"]], axis=1)
    velocities[agent, steps] = np.stack([c["velocity_x"], c["velocity_y"]], axis=1)
    headings[agent, steps] = c["heading"]
    valid[agent, steps] = True
    full = Scenario(
        scenario_id=str(c["scenario_id"][0]), positions=positions, valid=valid, headings=headings,
        velocities=velocities, track_ids=track_ids,
        object_types=[str(t) for t in c["object_type"][first_row[order]]],
        track_categories=c["object_category"][first_row[order]].astype(np.int64),
        focal_index=track_ids.index(focal_id), n_observed=n_history,
        timestamps=np.linspace(float(c["start_timestamp"][0]), float(c["end_timestamp"][0]), n_steps) / 1e9,
        map=map_data, av_index=track_ids.index(AV_TRACK_ID) if AV_TRACK_ID in track_ids else None,
        city=str(c["city"][0]), blocked_regions=blocked)
    try:
        if n_observed is not None and not 1 <= n_observed <= n_history:
            raise ValueError(f"n_observed = {n_observed} but the file has {n_history} observed steps")
        if n_future is not None and not 0 <= n_future <= n_steps - n_history:
            raise ValueError(f"n_future = {n_future} but the file has {n_steps - n_history} future steps")
        return validate_scenario(slice_time(full, n_observed, n_future, drop_empty=True))
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def save_scenario(scenario: Scenario, folder) -> tuple:
    """Write ``scenario`` as ``<folder>/scenario_<id>.parquet`` + ``log_map_archive_<id>.json``.

    Rows: one per valid (agent, step), agents in order, ``timestep`` counted from the scenario's first
    step, ``observed`` = step < ``n_observed``; ``start/end_timestamp`` in ns from ``timestamps``
    (which must be uniformly spaced, as AV2 stores only start, end and count); ``map_id`` 0,
    ``slice_id`` "". ``load_scenario(folder, scenario.n_observed, scenario.n_future)`` reads it back
    (agents with no valid step cannot be stored and are dropped). The AV, if any, must carry track id
    "AV" (that is how AV2 marks it). Returns (parquet path, json path).
    """
    validate_scenario(scenario)
    sid = scenario.scenario_id
    if not sid or any(ch in sid for ch in "/\\") or sid in (".", ".."):
        raise ValueError(f"save_scenario: scenario_id {sid!r} cannot be used in a file name")
    av_rows = [i for i, t in enumerate(scenario.track_ids) if t == AV_TRACK_ID]
    if av_rows != ([] if scenario.av_index is None else [scenario.av_index]):
        raise ValueError(f"save_scenario: field 'av_index' = {scenario.av_index} must be the (only) track "
                         f"with id {AV_TRACK_ID!r}; tracks named so: {av_rows}")
    times = scenario.timestamps
    if len(times) > 1 and not np.allclose(np.diff(times), (times[-1] - times[0]) / (len(times) - 1),
                                          rtol=1e-6, atol=1e-9):
        raise ValueError("save_scenario: field 'timestamps' must be uniformly spaced for the AV2 format")
    agent, step = np.nonzero(scenario.valid)                        # row-major: by agent, then step
    n_rows = len(agent)
    track_ids = np.array(scenario.track_ids, dtype=np.str_)
    object_types = np.array(scenario.object_types, dtype=np.str_)
    table = pa.table({
        "observed": pa.array(step < scenario.n_observed, pa.bool_()),
        "track_id": pa.array(track_ids[agent], pa.string()),
        "object_type": pa.array(object_types[agent], pa.string()),
        "object_category": pa.array(scenario.track_categories[agent], pa.int64()),
        "timestep": pa.array(step, pa.int64()),
        "position_x": pa.array(scenario.positions[agent, step, 0], pa.float64()),
        "position_y": pa.array(scenario.positions[agent, step, 1], pa.float64()),
        "heading": pa.array(scenario.headings[agent, step], pa.float64()),
        "velocity_x": pa.array(scenario.velocities[agent, step, 0], pa.float64()),
        "velocity_y": pa.array(scenario.velocities[agent, step, 1], pa.float64()),
        "scenario_id": pa.array([sid] * n_rows, pa.string()),
        "start_timestamp": pa.array(np.full(n_rows, times[0] * 1e9), pa.float64()),
        "end_timestamp": pa.array(np.full(n_rows, times[-1] * 1e9), pa.float64()),
        "num_timestamps": pa.array(np.full(n_rows, len(times)), pa.int64()),
        "focal_track_id": pa.array([scenario.track_ids[scenario.focal_index]] * n_rows, pa.string()),
        "city": pa.array([scenario.city] * n_rows, pa.string()),
        "map_id": pa.array(np.zeros(n_rows, dtype=np.uint64), pa.uint64()),
        "slice_id": pa.array([""] * n_rows, pa.string()),
    })
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    parquet_path = folder / f"scenario_{sid}.parquet"
    json_path = folder / f"log_map_archive_{sid}.json"
    save_map(scenario.map, json_path, scenario.blocked_regions)
    pq.write_table(table, parquet_path)
    return parquet_path, json_path
