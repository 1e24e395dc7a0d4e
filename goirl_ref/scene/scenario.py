"""The one in-memory data model: ``Scenario`` (agents + map + blocked regions).

Both the Argoverse 2 reader (``scene/av2.py``) and the synthetic generator (``scene/synthetic.py``)
produce it; preprocessing (``scene/preprocess.py``) consumes it. Coordinates are metres in the
scenario's own (city / world) frame; preprocessing moves them to the agent-centric frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field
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
