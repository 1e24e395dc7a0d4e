"""The one in-memory data model: ``Scenario`` (agents + map + blocked regions).

Both the Argoverse 2 reader (``scene/av2.py``) and the synthetic generator (``scene/synthetic/``)
produce it; preprocessing (``scene/preprocess.py``) consumes it. Coordinates are metres in the
scenario's own (city / world) frame; preprocessing moves them to the agent-centric frame.

Helpers: ``validate_scenario`` (shapes, dtypes, NaN, indices) and ``slice_time`` (history / future
lengths around the present step). Storage as one ``.npz`` file: ``scene/npz.py``. The paper's barricade
(``block``, Fig. 1 / 5) lives in ``scene/barricade.py``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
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
