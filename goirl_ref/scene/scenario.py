"""The one in-memory data model: ``Scenario`` (agents + map + blocked regions).

Both the Argoverse 2 reader (``scene/av2.py``) and the synthetic generator (``scene/synthetic.py``)
produce it; preprocessing (``scene/preprocess.py``) consumes it. Coordinates are metres in the
scenario's own (city / world) frame; preprocessing moves them to the agent-centric frame.

Helpers: ``validate_scenario`` (shapes, dtypes, NaN, indices), ``slice_time`` (history / future lengths
around the present step) and ``save_scenario_npz`` / ``load_scenario_npz`` (one pickle-free ``.npz`` file,
exact round trip). The paper's barricade (``block``, Fig. 1 / 5) lives in ``scene/barricade.py``.
"""
from __future__ import annotations

import zipfile
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional

import numpy as np

# AV2 track categories (``track_category`` column of the parquet)
TRACK_FRAGMENT, UNSCORED_TRACK, SCORED_TRACK, FOCAL_TRACK = 0, 1, 2, 3


@dataclass
class LaneSegment:
    """One lane segment of the map (Argoverse 2 vocabulary).

    ``centerline``, ``left_boundary``, ``right_boundary``: (P, 2) float polylines in metres, in the
    direction of travel. Neighbour ids may name lanes that are not in the map (dangling ids are
    tolerated everywhere and simply ignored when building graphs).
    """
    id: int
    centerline: np.ndarray
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    predecessors: list = field(default_factory=list)
    successors: list = field(default_factory=list)
    left_neighbor: Optional[int] = None
    right_neighbor: Optional[int] = None
    is_intersection: bool = False
    lane_type: str = "VEHICLE"


@dataclass
class MapData:
    """The map part of a scenario: lane segments keyed by int id and drivable-area polygons."""
    lanes: dict                      # int id -> LaneSegment
    drivable_areas: list             # list of (P, 2) float polygons (outer rings, metres)


@dataclass
class Scenario:
    """Agents, map and blocked regions of one scene.

    Shapes: N agents, T time steps (``n_observed`` history steps followed by the future).

    positions:  (N, T, 2) float, metres; entries where ``valid`` is False are 0 and meaningless.
    valid:      (N, T) bool, True where the agent was observed at that step.
    headings:   (N, T) float, radians.
    velocities: (N, T, 2) float, m/s.
    track_ids:  list of N str.
    object_types: list of N str (AV2 names: "vehicle", "pedestrian", "cyclist", "bus", ...).
    track_categories: (N,) int, AV2 codes (0 fragment, 1 unscored, 2 scored, 3 focal).
    focal_index: row of the focal (target) agent; ``av_index``: row of the autonomous vehicle or None.
    n_observed: number of history steps (the present is step ``n_observed - 1``).
    timestamps: (T,) float seconds.
    blocked_regions: list of (P, 2) polygons that are undrivable at test time (barricades).
    """
    scenario_id: str
    positions: np.ndarray
    valid: np.ndarray
    headings: np.ndarray
    velocities: np.ndarray
    track_ids: list
    object_types: list
    track_categories: np.ndarray
    focal_index: int
    n_observed: int
    timestamps: np.ndarray
    map: MapData
    av_index: Optional[int] = None
    city: str = ""
    blocked_regions: list = field(default_factory=list)

    @property
    def n_agents(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.positions.shape[1])

    @property
    def n_future(self) -> int:
        return self.n_steps - self.n_observed


# ---------------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------------

def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _check_array(where: str, name: str, value, shape: tuple, dtype) -> None:
    """``value`` is an ndarray of ``dtype`` whose shape matches ``shape`` (None = any length)."""
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{where}: field '{name}' must be a numpy array, got {type(value).__name__}")
    if value.dtype != dtype:
        raise ValueError(f"{where}: field '{name}' must have dtype {np.dtype(dtype)}, got {value.dtype}")
    if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{where}: field '{name}' must have shape {want}, got {value.shape}")


def check_polygon(where: str, name: str, value, min_points: int = 3) -> None:
    """``value`` is a finite float64 (P, 2) array with P >= ``min_points`` (polylines use 2)."""
    _check_array(where, name, value, (None, 2), np.float64)
    if value.shape[0] < min_points:
        raise ValueError(f"{where}: field '{name}' needs at least {min_points} points, got {value.shape[0]}")
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{where}: field '{name}' holds NaN or inf coordinates")


def _check_lane(where: str, key, lane) -> None:
    here = f"{where}: map.lanes[{key!r}]"
    if not isinstance(lane, LaneSegment):
        raise ValueError(f"{here} must be a LaneSegment, got {type(lane).__name__}")
    if not _is_int(key) or key != lane.id or key < 0:
        raise ValueError(f"{here}: key must be the lane's non-negative int id, lane.id is {lane.id!r}")
    for name in ("centerline", "left_boundary", "right_boundary"):
        check_polygon(here, name, getattr(lane, name), min_points=2)
    for name in ("predecessors", "successors"):
        ids = getattr(lane, name)
        if not isinstance(ids, list) or not all(_is_int(i) and i >= 0 for i in ids):
            raise ValueError(f"{here}: field '{name}' must be a list of non-negative int lane ids, got {ids!r}")
    for name in ("left_neighbor", "right_neighbor"):
        value = getattr(lane, name)
        if value is not None and not (_is_int(value) and value >= 0):
            raise ValueError(f"{here}: field '{name}' must be None or a non-negative int id, got {value!r}")
    if not isinstance(lane.is_intersection, (bool, np.bool_)):
        raise ValueError(f"{here}: field 'is_intersection' must be a bool, got {lane.is_intersection!r}")
    if not isinstance(lane.lane_type, str):
        raise ValueError(f"{here}: field 'lane_type' must be a str, got {lane.lane_type!r}")


def validate_scenario(s: Scenario) -> Scenario:
    """Check shapes, dtypes and consistency of a Scenario; return it unchanged.

    Raises ValueError naming the field when: an array has the wrong shape or dtype (float arrays
    float64, ``valid`` bool, ``track_categories`` int); positions/headings/velocities are NaN or inf
    where ``valid``; ``n_observed`` is outside ``[1, T]``; ``focal_index``/``av_index`` is out of range;
    the focal agent is not valid at the present step ``n_observed - 1``; timestamps are not finite and
    strictly increasing; track ids are not unique strings; a lane, drivable area or blocked region is
    malformed (polylines (P >= 2, 2), polygons (P >= 3, 2), finite; lane ids non-negative ints).
    """
    if not isinstance(s, Scenario):
        raise ValueError(f"validate_scenario: expected a Scenario, got {type(s).__name__}")
    if not isinstance(s.scenario_id, str):
        raise ValueError(f"Scenario: field 'scenario_id' must be a str, got {s.scenario_id!r}")
    where = f"Scenario {s.scenario_id!r}"
    if not isinstance(s.positions, np.ndarray) or s.positions.ndim != 3:
        raise ValueError(f"{where}: field 'positions' must be an (N, T, 2) array")
    n, t = s.positions.shape[:2]
    if n < 1 or t < 1:
        raise ValueError(f"{where}: field 'positions' needs N >= 1 agents and T >= 1 steps, got {s.positions.shape}")
    _check_array(where, "positions", s.positions, (n, t, 2), np.float64)
    _check_array(where, "valid", s.valid, (n, t), np.bool_)
    _check_array(where, "headings", s.headings, (n, t), np.float64)
    _check_array(where, "velocities", s.velocities, (n, t, 2), np.float64)
    _check_array(where, "timestamps", s.timestamps, (t,), np.float64)
    if not isinstance(s.track_categories, np.ndarray) or s.track_categories.dtype.kind not in "iu":
        raise ValueError(f"{where}: field 'track_categories' must be an int array")
    _check_array(where, "track_categories", s.track_categories, (n,), s.track_categories.dtype)
    if np.any((s.track_categories < TRACK_FRAGMENT) | (s.track_categories > FOCAL_TRACK)):
        raise ValueError(f"{where}: field 'track_categories' must hold AV2 codes 0..3")
    for name, arr in (("positions", s.positions), ("headings", s.headings), ("velocities", s.velocities)):
        finite = np.isfinite(arr) if arr.ndim == 2 else np.isfinite(arr).all(axis=-1)
        if np.any(s.valid & ~finite):
            agent, step = np.argwhere(s.valid & ~finite)[0]
            raise ValueError(f"{where}: field '{name}' is NaN/inf where valid (first: agent {agent}, step {step})")
    if not np.all(np.isfinite(s.timestamps)) or np.any(np.diff(s.timestamps) <= 0):
        raise ValueError(f"{where}: field 'timestamps' must be finite and strictly increasing")
    for name in ("track_ids", "object_types"):
        values = getattr(s, name)
        if not isinstance(values, list) or len(values) != n or not all(isinstance(v, str) for v in values):
            raise ValueError(f"{where}: field '{name}' must be a list of {n} str")
    if len(set(s.track_ids)) != n:
        raise ValueError(f"{where}: field 'track_ids' must be unique")
    if not _is_int(s.n_observed) or not 1 <= s.n_observed <= t:
        raise ValueError(f"{where}: field 'n_observed' must be an int in [1, {t}], got {s.n_observed!r}")
    if not _is_int(s.focal_index) or not 0 <= s.focal_index < n:
        raise ValueError(f"{where}: field 'focal_index' must be an int in [0, {n}), got {s.focal_index!r}")
    if not s.valid[s.focal_index, s.n_observed - 1]:
        raise ValueError(f"{where}: field 'focal_index': agent {s.focal_index} is not valid at the present "
                         f"step {s.n_observed - 1}")
    if s.av_index is not None and (not _is_int(s.av_index) or not 0 <= s.av_index < n):
        raise ValueError(f"{where}: field 'av_index' must be None or an int in [0, {n}), got {s.av_index!r}")
    if not isinstance(s.city, str):
        raise ValueError(f"{where}: field 'city' must be a str, got {s.city!r}")
    if not isinstance(s.map, MapData) or not isinstance(s.map.lanes, dict):
        raise ValueError(f"{where}: field 'map' must be a MapData with a dict of lanes")
    for key, lane in s.map.lanes.items():
        _check_lane(where, key, lane)
    for name, polygons in (("map.drivable_areas", s.map.drivable_areas), ("blocked_regions", s.blocked_regions)):
        if not isinstance(polygons, list):
            raise ValueError(f"{where}: field '{name}' must be a list of (P, 2) arrays")
        for i, polygon in enumerate(polygons):
            check_polygon(where, f"{name}[{i}]", polygon)
    return s


# ---------------------------------------------------------------------------------------------------
# Editing: time windows
# ---------------------------------------------------------------------------------------------------

def slice_time(scenario: Scenario, n_observed: Optional[int] = None, n_future: Optional[int] = None, *,
               drop_empty: bool = False) -> Scenario:
    """A new Scenario with ``n_observed`` history steps and ``n_future`` future steps around the present.

    The present step (``scenario.n_observed - 1``) stays the present: the window is steps
    ``[scenario.n_observed - n_observed, scenario.n_observed + n_future)``. ``None`` keeps the current
    length. E.g. an AV2 scenario (50 / 60) sliced to 20 / 30 keeps steps 30..79 (Argoverse 1 style).
    With ``drop_empty`` agents that have no valid step inside the window are removed and
    ``focal_index`` / ``av_index`` renumbered (``av_index`` becomes None if the AV is dropped); without
    it every agent row is kept, so indices stay the same. Arrays are copies.
    """
    n_observed = scenario.n_observed if n_observed is None else n_observed
    n_future = scenario.n_future if n_future is None else n_future
    if not _is_int(n_observed) or not 1 <= n_observed <= scenario.n_observed:
        raise ValueError(f"slice_time: n_observed must be an int in [1, {scenario.n_observed}], got {n_observed!r}")
    if not _is_int(n_future) or not 0 <= n_future <= scenario.n_future:
        raise ValueError(f"slice_time: n_future must be an int in [0, {scenario.n_future}], got {n_future!r}")
    window = slice(scenario.n_observed - n_observed, scenario.n_observed + n_future)
    keep = np.arange(scenario.n_agents)
    if drop_empty:
        keep = np.flatnonzero(scenario.valid[:, window].any(axis=1) | (keep == scenario.focal_index))
    new_index = np.full(scenario.n_agents, -1)
    new_index[keep] = np.arange(len(keep))
    av_index = None if scenario.av_index is None else int(new_index[scenario.av_index])
    return replace(
        scenario,
        positions=scenario.positions[keep, window].copy(),
        valid=scenario.valid[keep, window].copy(),
        headings=scenario.headings[keep, window].copy(),
        velocities=scenario.velocities[keep, window].copy(),
        track_ids=[scenario.track_ids[i] for i in keep],
        object_types=[scenario.object_types[i] for i in keep],
        track_categories=scenario.track_categories[keep].copy(),
        focal_index=int(new_index[scenario.focal_index]),
        av_index=None if av_index is None or av_index < 0 else av_index,
        n_observed=int(n_observed),
        timestamps=scenario.timestamps[window].copy(),
    )


# ---------------------------------------------------------------------------------------------------
# .npz storage (no pickle): ragged polylines as concatenated points + offsets, None ids as -1
# ---------------------------------------------------------------------------------------------------

NPZ_FORMAT = "goirl-ref-scenario-v1"


def _pack_points(polylines: list) -> tuple:
    """List of (P_i, 2) arrays -> (sum P_i, 2) points and (M + 1,) offsets."""
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in polylines], dtype=np.int64)]).astype(np.int64)
    points = np.concatenate(polylines, axis=0) if polylines else np.zeros((0, 2), dtype=np.float64)
    return points, offsets


def _pack_ids(id_lists: list) -> tuple:
    """List of int lists -> flat (sum len_i,) ids and (M + 1,) offsets."""
    flat = np.array([i for ids in id_lists for i in ids], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum([len(ids) for ids in id_lists], dtype=np.int64)]).astype(np.int64)
    return flat, offsets


def save_scenario_npz(scenario: Scenario, path) -> Path:
    """Write ``scenario`` to one ``.npz`` file (no pickle; exact round trip with ``load_scenario_npz``).

    Layout: the agent arrays as they are; strings as fixed-width unicode arrays; ``av_index`` and lane
    neighbours ``None`` as -1; each ragged list (lane polylines, predecessor / successor lists,
    drivable areas, blocked regions) as ``<name>_points`` (or ``<name>``) concatenated along axis 0 plus
    ``<name>_offsets`` (M + 1,) so that item i is ``points[offsets[i]:offsets[i + 1]]``.
    Returns the path written (exactly ``path``: no ``.npz`` suffix is appended).
    """
    validate_scenario(scenario)
    lanes = list(scenario.map.lanes.values())
    arrays = dict(
        format=np.array(NPZ_FORMAT),
        scenario_id=np.array(scenario.scenario_id), city=np.array(scenario.city),
        positions=scenario.positions, valid=scenario.valid, headings=scenario.headings,
        velocities=scenario.velocities, timestamps=scenario.timestamps,
        track_ids=np.array(scenario.track_ids, dtype=np.str_),
        object_types=np.array(scenario.object_types, dtype=np.str_),
        track_categories=scenario.track_categories.astype(np.int64),
        focal_index=np.array(scenario.focal_index, dtype=np.int64),
        n_observed=np.array(scenario.n_observed, dtype=np.int64),
        av_index=np.array(-1 if scenario.av_index is None else scenario.av_index, dtype=np.int64),
        lane_ids=np.array([lane.id for lane in lanes], dtype=np.int64),
        lane_left_neighbor=np.array([-1 if l.left_neighbor is None else l.left_neighbor for l in lanes], np.int64),
        lane_right_neighbor=np.array([-1 if l.right_neighbor is None else l.right_neighbor for l in lanes], np.int64),
        lane_is_intersection=np.array([bool(lane.is_intersection) for lane in lanes], dtype=np.bool_),
        lane_type=np.array([lane.lane_type for lane in lanes], dtype=np.str_),
    )
    for name in ("centerline", "left_boundary", "right_boundary"):
        arrays[f"lane_{name}_points"], arrays[f"lane_{name}_offsets"] = _pack_points([getattr(l, name) for l in lanes])
    for name in ("predecessors", "successors"):
        arrays[f"lane_{name}"], arrays[f"lane_{name}_offsets"] = _pack_ids([getattr(l, name) for l in lanes])
    arrays["drivable_area_points"], arrays["drivable_area_offsets"] = _pack_points(scenario.map.drivable_areas)
    arrays["blocked_region_points"], arrays["blocked_region_offsets"] = _pack_points(scenario.blocked_regions)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    return path


_KINDS = {"f": "float", "b": "bool", "iu": "int", "U": "str"}


def _npz_field(data, path: Path, name: str, kinds: str, ndim: int) -> np.ndarray:
    """Read one member, checking it exists and has the expected dtype kind and number of dimensions."""
    if name not in data.files:
        raise ValueError(f"{path}: missing field '{name}'")
    try:
        value = data[name]
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as err:
        raise ValueError(f"{path}: field '{name}' cannot be read ({err})") from None
    if value.dtype.kind not in kinds or value.ndim != ndim:
        raise ValueError(f"{path}: field '{name}' must be a {ndim}-d {_KINDS[kinds]} array, "
                         f"got dtype {value.dtype} with shape {value.shape}")
    return value


def _unpack(path: Path, name: str, items: np.ndarray, offsets: np.ndarray, count: int) -> list:
    """Inverse of ``_pack_points`` / ``_pack_ids``, checking the offsets."""
    if (offsets.shape != (count + 1,) or offsets[0] != 0 or np.any(np.diff(offsets) < 0)
            or offsets[-1] != len(items)):
        raise ValueError(f"{path}: field '{name}_offsets' must be {count + 1} non-decreasing offsets from 0 "
                         f"to {len(items)}, got {offsets.tolist()}")
    return [items[a:b].copy() for a, b in zip(offsets[:-1], offsets[1:])]


def load_scenario_npz(path) -> Scenario:
    """Read a Scenario written by ``save_scenario_npz`` (``allow_pickle=False``) and validate it.

    A missing, truncated or corrupt file, a missing field, a field of the wrong dtype / rank, or
    inconsistent offsets raise ValueError naming the file and the field.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: not a readable .npz archive ({err})") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: expected an .npz archive of named fields, found a single .npy array")
    with data:
        field_ = lambda name, kinds, ndim: _npz_field(data, path, name, kinds, ndim)  # noqa: E731
        if str(field_("format", "U", 0)) != NPZ_FORMAT:
            raise ValueError(f"{path}: field 'format' must be {NPZ_FORMAT!r}")
        lane_ids = field_("lane_ids", "iu", 1)
        n_lanes = len(lane_ids)
        polylines = {name: _unpack(path, f"lane_{name}", field_(f"lane_{name}_points", "f", 2).astype(np.float64),
                                   field_(f"lane_{name}_offsets", "iu", 1), n_lanes)
                     for name in ("centerline", "left_boundary", "right_boundary")}
        id_lists = {name: _unpack(path, f"lane_{name}", field_(f"lane_{name}", "iu", 1),
                                  field_(f"lane_{name}_offsets", "iu", 1), n_lanes)
                    for name in ("predecessors", "successors")}
        per_lane = {name: field_(name, kinds, 1) for name, kinds in (
            ("lane_left_neighbor", "iu"), ("lane_right_neighbor", "iu"), ("lane_is_intersection", "b"),
            ("lane_type", "U"))}
        for name, value in per_lane.items():
            if len(value) != n_lanes:
                raise ValueError(f"{path}: field '{name}' must have {n_lanes} entries, got {len(value)}")
        lanes = {}
        for i, lane_id in enumerate(lane_ids.tolist()):
            left, right = int(per_lane["lane_left_neighbor"][i]), int(per_lane["lane_right_neighbor"][i])
            lanes[lane_id] = LaneSegment(
                id=lane_id, centerline=polylines["centerline"][i], left_boundary=polylines["left_boundary"][i],
                right_boundary=polylines["right_boundary"][i],
                predecessors=id_lists["predecessors"][i].tolist(), successors=id_lists["successors"][i].tolist(),
                left_neighbor=None if left < 0 else left, right_neighbor=None if right < 0 else right,
                is_intersection=bool(per_lane["lane_is_intersection"][i]), lane_type=str(per_lane["lane_type"][i]))
        offsets_da = field_("drivable_area_offsets", "iu", 1)
        drivable = _unpack(path, "drivable_area", field_("drivable_area_points", "f", 2).astype(np.float64),
                           offsets_da, len(offsets_da) - 1)
        offsets_br = field_("blocked_region_offsets", "iu", 1)
        blocked = _unpack(path, "blocked_region", field_("blocked_region_points", "f", 2).astype(np.float64),
                          offsets_br, len(offsets_br) - 1)
        av_index = int(field_("av_index", "iu", 0))
        scenario = Scenario(
            scenario_id=str(field_("scenario_id", "U", 0)),
            positions=field_("positions", "f", 3), valid=field_("valid", "b", 2),
            headings=field_("headings", "f", 2), velocities=field_("velocities", "f", 3),
            track_ids=[str(v) for v in field_("track_ids", "U", 1)],
            object_types=[str(v) for v in field_("object_types", "U", 1)],
            track_categories=field_("track_categories", "iu", 1),
            focal_index=int(field_("focal_index", "iu", 0)), n_observed=int(field_("n_observed", "iu", 0)),
            timestamps=field_("timestamps", "f", 1), map=MapData(lanes=lanes, drivable_areas=drivable),
            av_index=None if av_index < 0 else av_index, city=str(field_("city", "U", 0)),
            blocked_regions=blocked)
    try:
        return validate_scenario(scenario)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
