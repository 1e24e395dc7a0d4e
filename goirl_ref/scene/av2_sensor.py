"""Argoverse 2 *sensor-log* annotations as forecasting scenarios (real traffic), without ``av2`` or pandas.

No paper equation here: this is data input (the paper evaluates on Argoverse 1 / 2 motion forecasting,
Sec. 4.1); it turns one sensor log into windows in the motion-forecasting format ``scene/av2.py`` reads.

A log folder holds ``annotations.feather`` or ``annotations_with_ego.feather`` (3-D cuboids in the
**ego** frame, one row per track and LiDAR sweep), ``city_SE3_egovehicle.feather`` (ego poses in the
**city** frame at their own, denser timestamps) and ``map/log_map_archive_*.json``. A cuboid centre and
heading in the city frame are (``R(q)`` the rotation of a unit quaternion ``q = (w, x, y, z)``)::

    p_city = R(q_ego) p_ego + t_ego,        heading = yaw(R(q_ego) R(q_obj)) = atan2(M[1, 0], M[0, 0])

Choices the AV2 files leave open:
- Ego pose at a sweep: **interpolated** (translation linear, rotation slerp) between the two pose
  samples around the sweep time; measured on both logs in ``toy_data/argoverse2`` every sweep time
  *is* a pose time (max offset 0 ns, 156 of 156 sweeps), so this is exact there and stays correct
  for logs whose pose clock does not hit the sweeps (a nearest pose would be up to half a pose
  interval off, ~2.5 ms in the full logs' 5-ms pose stream). Sweep times outside the pose range are
  an error, never extrapolated.
- 10 Hz: consecutive sweeps must be 0.1 s +- ``SWEEP_TOLERANCE`` apart, else ValueError (no
  resampling: a dropped sweep is reported, not papered over). Measured: 0.0964 .. 0.1033 s. The
  Scenario's ``timestamps`` (AV2 stores only start, end, count) are the uniform 0.1 s grid from the
  window's first sweep; sweeps lie at most 3.3 ms from their grid time on those logs, while
  positions and velocities are those at the true sweep times.
- Velocities: backward differences ``(p_k - p_{k-1}) / (t_k - t_{k-1})`` over consecutive observed
  sweeps of the whole log (causal: the present velocity never sees the future); the first sweep of a
  run copies the next one's (forward difference), an isolated sweep gets 0.
- The ego is the track "AV" (category UNSCORED_TRACK as in AV2): from the EGO_VEHICLE rows when the
  file has them (their track_uuid is dropped, one track), else from the poses at every sweep. It is
  never the focal track (AV2 never makes the AV focal).
- Focal candidates: tracks mapped to "vehicle" or "bus" observed at every step of the window. Other
  tracks keep their mask; static objects (bollards, cones, signs, ...) are dropped unless
  ``keep_static``. Categories: focal 3, AV 1, others fully observed in the window 2, else 0.
"""
from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather

from .av2 import AV_TRACK_ID, load_map, save_scenario
from .scenario import (FOCAL_TRACK, SCORED_TRACK, TRACK_FRAGMENT, UNSCORED_TRACK, Scenario, slice_time,
                       validate_scenario)

SWEEP_PERIOD_NS = 100_000_000      # 10 Hz
SWEEP_TOLERANCE = 0.01             # seconds: allowed deviation of a sweep spacing from 0.1 s
UNIT_TOLERANCE = 1e-6              # allowed | |q| - 1 |
POSE_FILE = "city_SE3_egovehicle.feather"
ANNOTATION_FILES = ("annotations.feather", "annotations_with_ego.feather")
EGO_CATEGORY = "EGO_VEHICLE"
FOCAL_TYPES = ("vehicle", "bus")
STATIC_TYPES = ("static", "construction")
CITY_NAMES = {"PIT": "pittsburgh", "WDC": "washington-dc", "MIA": "miami", "ATX": "austin",
              "PAO": "palo-alto", "DTW": "dearborn"}

# AV2 sensor-dataset categories -> AV2 motion-forecasting object types
CATEGORY_TYPES = {
    **dict.fromkeys(("REGULAR_VEHICLE", "LARGE_VEHICLE", "BOX_TRUCK", "TRUCK", "TRUCK_CAB",
                     "VEHICULAR_TRAILER", "RAILED_VEHICLE", EGO_CATEGORY), "vehicle"),
    **dict.fromkeys(("BUS", "SCHOOL_BUS", "ARTICULATED_BUS"), "bus"),
    **dict.fromkeys(("PEDESTRIAN", "OFFICIAL_SIGNALER", "STROLLER", "WHEELCHAIR"), "pedestrian"),
    **dict.fromkeys(("BICYCLIST", "WHEELED_RIDER"), "cyclist"),
    "MOTORCYCLIST": "motorcyclist", "BICYCLE": "riderless_bicycle",
    **dict.fromkeys(("MOTORCYCLE", "WHEELED_DEVICE", "DOG", "ANIMAL"), "unknown"),
    **dict.fromkeys(("BOLLARD", "STOP_SIGN", "SIGN"), "static"),
    **dict.fromkeys(("CONSTRUCTION_CONE", "CONSTRUCTION_BARREL", "MESSAGE_BOARD_TRAILER",
                     "MOBILE_PEDESTRIAN_SIGN", "TRAFFIC_LIGHT_TRAILER"), "construction"),
}
QUATERNION = ("qw", "qx", "qy", "qz")
TRANSLATION = ("tx_m", "ty_m", "tz_m")
POSE_COLUMNS = ("timestamp_ns",) + QUATERNION + TRANSLATION
ANNOTATION_COLUMNS = ("timestamp_ns", "track_uuid", "category") + QUATERNION + TRANSLATION


# ---------------------------------------------------------------------------------------------------
# SE(3) geometry
# ---------------------------------------------------------------------------------------------------

def quat_to_rotation(q) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices ``R(q)``."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def ego_to_city(q_ego, t_ego, q_obj, t_obj):
    """City-frame centres and headings of ego-frame cuboids: ``R(q_ego) t_obj + t_ego``, yaw(R(q_ego) R(q_obj)).

    Inputs (broadcast over the leading axes): q_ego (..., 4), t_ego (..., 3), q_obj (..., 4), t_obj (..., 3).
    Returns (centres (..., 3), headings (...,) radians in (-pi, pi]).
    """
    r_ego = quat_to_rotation(q_ego)
    centre = np.einsum("...ij,...j->...i", r_ego, np.asarray(t_obj, dtype=np.float64)) + t_ego
    m = r_ego @ quat_to_rotation(q_obj)
    return centre, np.arctan2(m[..., 1, 0], m[..., 0, 0])


def interpolate_poses(pose_times, pose_q, pose_t, times):
    """Ego poses at ``times``: translation linear, rotation slerp between the pose samples around each time.

    Inputs: pose_times (P,) int ns strictly increasing; pose_q (P, 4) unit quaternions; pose_t (P, 3);
    times (S,) int ns inside ``[pose_times[0], pose_times[-1]]``. A time equal to a pose time returns
    that pose (weight 0). Returns (q (S, 4), t (S, 3)).
    """
    pose_times, times = np.asarray(pose_times, dtype=np.int64), np.asarray(times, dtype=np.int64)
    if len(pose_times) == 1:
        return np.repeat(pose_q, len(times), 0), np.repeat(pose_t, len(times), 0)
    i = np.clip(np.searchsorted(pose_times, times, side="right") - 1, 0, len(pose_times) - 2)
    w = ((times - pose_times[i]) / (pose_times[i + 1] - pose_times[i]).astype(np.float64))[:, None]   # S,1
    q0, q1 = pose_q[i], pose_q[i + 1]
    dot = np.sum(q0 * q1, axis=1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)                                       # the shorter arc
    theta = np.arccos(np.clip(np.abs(dot), 0.0, 1.0))
    small = theta < 1e-9
    sin_theta = np.where(small, 1.0, np.sin(theta))
    a = np.where(small, 1 - w, np.sin((1 - w) * theta) / sin_theta)
    b = np.where(small, w, np.sin(w * theta) / sin_theta)
    q = a * q0 + b * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True), pose_t[i] + w * (pose_t[i + 1] - pose_t[i])


# ---------------------------------------------------------------------------------------------------
# Reading and checking the files
# ---------------------------------------------------------------------------------------------------

def _read_feather(path: Path, columns: tuple) -> dict:
    """The named columns of a feather file as numpy arrays, checked for presence, type, nulls, NaN / inf."""
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    try:
        table = feather.read_table(path)
    except (pa.ArrowException, OSError) as err:
        raise ValueError(f"{path}: not a readable feather file ({err})") from None
    out = {}
    for name in columns:
        if name not in table.column_names:
            raise ValueError(f"{path}: missing column '{name}'")
        column = table.column(name)
        if pa.types.is_dictionary(column.type):
            column = column.cast(column.type.value_type)
        kind = "int" if name == "timestamp_ns" else "string" if name in ("track_uuid", "category") else "float"
        ok = {"int": pa.types.is_integer, "float": lambda t: pa.types.is_floating(t) or pa.types.is_integer(t),
              "string": lambda t: pa.types.is_string(t) or pa.types.is_large_string(t)}[kind](column.type)
        if not ok:
            raise ValueError(f"{path}: column '{name}' has type {column.type}, expected {kind}")
        if column.null_count:
            raise ValueError(f"{path}: column '{name}' has {column.null_count} null entries")
        values = column.to_numpy(zero_copy_only=False)
        if kind == "float":
            values = values.astype(np.float64)
            bad = ~np.isfinite(values)
            if bad.any():
                raise ValueError(f"{path}: column '{name}' is NaN/inf on {bad.sum()} rows (first: row "
                                 f"{np.flatnonzero(bad)[0]})")
        out[name] = values.astype(np.str_) if kind == "string" else values.astype(np.int64) if kind == "int" else values
    if table.num_rows == 0:
        raise ValueError(f"{path}: the table has no rows")
    q = np.stack([out[k] for k in QUATERNION], axis=1)
    norm = np.linalg.norm(q, axis=1)
    bad = np.abs(norm - 1) > UNIT_TOLERANCE
    if bad.any():
        row = np.flatnonzero(bad)[0]
        raise ValueError(f"{path}: columns 'qw, qx, qy, qz' are not a unit quaternion on {bad.sum()} rows "
                         f"(first: row {row}, norm {norm[row]:.6g})")
    out["q"], out["t"] = q / norm[:, None], np.stack([out[k] for k in TRANSLATION], axis=1)
    return out


def _annotation_file(folder: Path) -> Path:
    found = [folder / name for name in ANNOTATION_FILES if (folder / name).is_file()]
    if len(found) != 1:
        what = "neither" if not found else "both"
        raise ValueError(f"{folder}: expected one of {' or '.join(ANNOTATION_FILES)}, found {what}")
    return found[0]


def _map_file(folder: Path) -> Path:
    found = sorted((folder / "map").glob("log_map_archive_*.json"))
    if len(found) != 1:
        raise ValueError(f"{folder / 'map'}: expected one file log_map_archive_*.json, found {len(found)}")
    return found[0]


def read_log_tracks(folder) -> dict:
    """Every track of a sensor log in the city frame, on the log's sweeps.

    Returns a dict: log_id str; sweep_times (S,) int ns; track_ids list of N str ("AV" first);
    object_types list of N str; positions (N, S, 2), headings (N, S), velocities (N, S, 2) float64
    (0 where not observed); valid (N, S) bool; map_path Path; city str.
    Bad input raises ValueError naming the file and the column (see ``load_sensor_log``).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{folder}: sensor-log folder not found")
    ann_path, pose_path, map_path = _annotation_file(folder), folder / POSE_FILE, _map_file(folder)
    pose = _read_feather(pose_path, POSE_COLUMNS)
    ann = _read_feather(ann_path, ANNOTATION_COLUMNS)
    order = np.argsort(pose["timestamp_ns"], kind="stable")
    pose_times = pose["timestamp_ns"][order]
    if np.any(np.diff(pose_times) <= 0):
        raise ValueError(f"{pose_path}: column 'timestamp_ns' has duplicate pose timestamps")
    sweeps = np.unique(ann["timestamp_ns"])
    outside = (sweeps < pose_times[0]) | (sweeps > pose_times[-1])
    if outside.any():
        raise ValueError(f"{ann_path}: column 'timestamp_ns': {outside.sum()} sweep times lie outside the pose "
                         f"range [{pose_times[0]}, {pose_times[-1]}] of {pose_path.name} (first: {sweeps[outside][0]})")
    spacing = np.diff(sweeps) / 1e9
    off = np.abs(spacing - SWEEP_PERIOD_NS / 1e9) > SWEEP_TOLERANCE
    if off.any():
        k = np.flatnonzero(off)[0]
        raise ValueError(f"{ann_path}: column 'timestamp_ns': sweeps must be 0.1 +- {SWEEP_TOLERANCE} s apart "
                         f"(10 Hz); sweep {k + 1} is {spacing[k]:.4f} s after sweep {k}")
    unknown = sorted(str(c) for c in set(ann["category"]) - set(CATEGORY_TYPES))
    if unknown:
        raise ValueError(f"{ann_path}: column 'category': unknown categories {unknown}")
    q_ego, t_ego = interpolate_poses(pose_times, pose["q"][order], pose["t"][order], sweeps)
    step = np.searchsorted(sweeps, ann["timestamp_ns"])                   # row -> sweep index
    centre, heading = ego_to_city(q_ego[step], t_ego[step], ann["q"], ann["t"])

    is_ego = ann["category"] == EGO_CATEGORY
    uuids = np.where(is_ego, AV_TRACK_ID, ann["track_uuid"])
    ego_uuids = sorted(set(ann["track_uuid"][is_ego]))
    if len(ego_uuids) > 1:
        raise ValueError(f"{ann_path}: column 'track_uuid': {len(ego_uuids)} EGO_VEHICLE tracks, expected one")
    if np.any(~is_ego & (ann["track_uuid"] == AV_TRACK_ID)):
        raise ValueError(f"{ann_path}: column 'track_uuid': {AV_TRACK_ID!r} is reserved for the ego vehicle")
    if not is_ego.any():                                                  # the ego from its poses
        ego_heading = ego_to_city(q_ego, t_ego, np.array([1.0, 0, 0, 0]), np.zeros(3))[1]
        uuids = np.concatenate([np.full(len(sweeps), AV_TRACK_ID), uuids])
        step = np.concatenate([np.arange(len(sweeps)), step])
        centre = np.concatenate([t_ego, centre])
        heading = np.concatenate([ego_heading, heading])
        categories = np.concatenate([np.full(len(sweeps), EGO_CATEGORY), ann["category"]])
    else:
        categories = ann["category"]
    names, first, agent = np.unique(uuids, return_index=True, return_inverse=True)
    rank = np.lexsort((names, step[first], names != AV_TRACK_ID))        # AV, then by first sweep, uuid
    new = np.empty_like(rank)
    new[rank] = np.arange(len(rank))
    agent = new[agent]
    track_ids = [str(names[r]) for r in rank]
    cell = agent * len(sweeps) + step
    if len(np.unique(cell)) != len(cell):
        dup = np.flatnonzero(np.bincount(cell) > 1)[0]
        raise ValueError(f"{ann_path}: columns 'track_uuid', 'timestamp_ns': track {track_ids[dup // len(sweeps)]!r} "
                         f"has two rows at timestamp {sweeps[dup % len(sweeps)]}")
    first_category = categories[first[rank]]
    if np.any(categories != first_category[agent]):
        row = np.flatnonzero(categories != first_category[agent])[0]
        raise ValueError(f"{ann_path}: column 'category' changes within track {str(uuids[row])!r}")
    n, s = len(track_ids), len(sweeps)
    positions, headings, valid = np.zeros((n, s, 2)), np.zeros((n, s)), np.zeros((n, s), dtype=bool)
    positions[agent, step], headings[agent, step], valid[agent, step] = centre[:, :2], heading, True
    city = re.search(r"____([A-Z]+)_city", map_path.name)
    return dict(log_id=folder.name, sweep_times=sweeps, track_ids=track_ids,
                object_types=[CATEGORY_TYPES[c] for c in first_category], positions=positions, headings=headings,
                velocities=track_velocities(positions, valid, sweeps), valid=valid, map_path=map_path,
                city=CITY_NAMES.get(city.group(1), city.group(1).lower()) if city else "")


def track_velocities(positions, valid, times_ns) -> np.ndarray:
    """Backward-difference velocities (m/s) of (N, S, 2) positions observed where ``valid`` (N, S).

    ``v_k = (p_k - p_{k-1}) / (t_k - t_{k-1})`` where steps k-1 and k are both observed; the first step
    of a run copies the velocity of the next step; an isolated step (and every unobserved one) gets 0.
    """
    dt = (np.diff(np.asarray(times_ns, dtype=np.int64)) / 1e9)[None, :, None]      # 1,S-1,1
    pair = valid[:, 1:] & valid[:, :-1]                                            # N,S-1
    backward = np.zeros_like(positions)
    backward[:, 1:] = np.where(pair[..., None], (positions[:, 1:] - positions[:, :-1]) / dt, 0.0)
    has_back = np.zeros_like(valid)
    has_back[:, 1:] = pair
    starts_run = valid & ~has_back
    forward = np.zeros_like(positions)
    forward[:, :-1] = backward[:, 1:]
    has_forward = np.zeros_like(valid)
    has_forward[:, :-1] = pair
    return np.where((starts_run & has_forward)[..., None], forward, backward)


# ---------------------------------------------------------------------------------------------------
# Windows
# ---------------------------------------------------------------------------------------------------

def window_timestamps(first_sweep_ns: int, n_steps: int) -> np.ndarray:
    """(n_steps,) seconds on the 0.1 s grid from ``first_sweep_ns``, as AV2 files store them.

    ``save_scenario`` writes ``t[0] * 1e9`` and ``t[-1] * 1e9``, ``load_scenario`` reads
    ``linspace(start, end, n) / 1e9``; this applies that map until it is a fixed point, so a written
    window reads back bitwise.
    """
    t = np.linspace(float(first_sweep_ns), float(first_sweep_ns) + (n_steps - 1) * SWEEP_PERIOD_NS, n_steps) / 1e9
    for _ in range(4):
        again = np.linspace(t[0] * 1e9, t[-1] * 1e9, n_steps) / 1e9
        if np.array_equal(again, t):
            break
        t = again
    return t


def load_sensor_log(folder, n_observed: int = 20, n_future: int = 30, stride: int = 10,
                    keep_static: bool = False) -> list:
    """One Scenario per (focal vehicle track observed over the whole window, window start) of a sensor log.

    Windows of ``n_observed + n_future`` sweeps start at sweeps 0, ``stride``, 2 ``stride``, ...; each
    vehicle / bus track (not the AV) valid at every step of a window is the focal agent of one
    scenario; the other tracks with an observation in the window are kept with their mask. Scenario
    ids are ``<log id>_<first sweep:03d>_<focal track_uuid>``; the map is the log's
    ``map/log_map_archive_*.json`` read by ``scene.av2.load_map`` (shared by the windows of a log).

    Bad input raises ValueError naming the file and the field: a missing file or column, a column of
    the wrong type, nulls, NaN / inf, non-unit quaternions, duplicate pose timestamps, sweep times
    outside the pose range, sweeps not 0.1 s apart, an unknown category, a track with two rows at one
    timestamp or changing category, more than one EGO_VEHICLE track, a log shorter than a window.
    Returns a list of Scenarios (T = n_observed + n_future steps), windows in order, then tracks.
    """
    for name, value, low in (("n_observed", n_observed, 1), ("n_future", n_future, 0), ("stride", stride, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"load_sensor_log: {name} must be an int >= {low}, got {value!r}")
    log = read_log_tracks(folder)
    map_data = load_map(log["map_path"])
    n_sweeps, length = len(log["sweep_times"]), n_observed + n_future
    if length > n_sweeps:
        raise ValueError(f"{folder}: the log has {n_sweeps} sweeps, a window needs {length}")
    types = np.array(log["object_types"])
    keep = np.ones(len(types), dtype=bool) if keep_static else ~np.isin(types, STATIC_TYPES)
    track_ids = [t for t, k in zip(log["track_ids"], keep) if k]
    arrays = {k: log[k][keep] for k in ("positions", "headings", "velocities", "valid")}
    types = types[keep]
    av_index = track_ids.index(AV_TRACK_ID)
    candidates = np.isin(types, FOCAL_TYPES) & (np.arange(len(types)) != av_index)
    movable = ~np.isin(types, STATIC_TYPES)
    scenarios = []
    for start in range(0, n_sweeps - length + 1, stride):
        window = slice(start, start + length)
        full = arrays["valid"][:, window].all(axis=1)
        for focal in np.flatnonzero(candidates & full):
            categories = np.where(full, np.where(movable, SCORED_TRACK, UNSCORED_TRACK), TRACK_FRAGMENT)
            categories[focal], categories[av_index] = FOCAL_TRACK, UNSCORED_TRACK
            whole = Scenario(
                scenario_id=f"{log['log_id']}_{start:03d}_{track_ids[focal]}", **arrays,
                track_ids=track_ids, object_types=[str(t) for t in types], track_categories=categories,
                focal_index=int(focal), n_observed=start + n_observed,
                timestamps=log["sweep_times"] / 1e9, map=map_data, av_index=av_index, city=log["city"])
            s = slice_time(whole, n_observed, n_future, drop_empty=True)
            scenarios.append(validate_scenario(replace(s, timestamps=window_timestamps(log["sweep_times"][start],
                                                                                       length))))
    return scenarios


def log_folders(in_dir) -> list:
    """``in_dir`` itself if it is a sensor log (holds city_SE3_egovehicle.feather), else its log subfolders."""
    in_dir = Path(in_dir)
    if (in_dir / POSE_FILE).is_file():
        return [in_dir]
    logs = sorted(p for p in in_dir.iterdir() if (p / POSE_FILE).is_file()) if in_dir.is_dir() else []
    if not logs:
        raise ValueError(f"{in_dir}: no sensor log (a folder with {POSE_FILE}) here or one level below")
    return logs


def convert_sensor_logs(in_dir, out_dir, n_observed=20, n_future=30, stride=10, split="test") -> dict:
    """Write every window of every log under ``in_dir`` as an AV2 scenario folder ``<out_dir>/<split>/<id>/``.

    The layout is the one ``--av2-dir`` reads (``experiments.load_split_scenarios``); ``scene.av2.load_scenario``
    reads each folder back with ``n_observed`` / ``n_future``. Returns {log id: number of windows}.
    """
    counts = {}
    for folder in log_folders(in_dir):
        scenarios = load_sensor_log(folder, n_observed, n_future, stride)
        for s in scenarios:
            save_scenario(s, Path(out_dir) / split / s.scenario_id)
        counts[folder.name] = len(scenarios)
    return counts
