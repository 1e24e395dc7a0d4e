"""Focal-agent kinematics: the kind of motion of a track over its window, and parked vehicles.

No paper equation here: this is data realism (the paper trains and evaluates on Argoverse, Sec. 4.1,
whose focal agents include parked, slow, starting and stopping cars). One definition serves the
generator (which focal to record, ``recording.py``) and the realism report (``realism.py``), so real
and synthetic windows are measured alike.

Kind of a (T, 2) track, from its **1-s displacement speed** ``v_k = |p_{k+h} - p_{k-h}| / (2 h dt)``
(``h = 0.5 s / dt``; over a whole second tracking noise of a few cm moves it by < 0.1 m/s). "At rest"
is ``v < REST_SPEED`` at the first / last such step (the first / last second of the window):

    stationary   v < REST_SPEED at every step of the window
    starting     at rest at the start, not at rest at the end
    stopping     not at rest at the start, at rest at the end
    slow         otherwise, median v < SLOW_SPEED
    moving       otherwise

``REAL_FOCAL_SHARES`` are these kinds measured on the focal windows of the two real Argoverse 2 sensor
logs (``realism.real_windows()``: every vehicle / bus track observed over a 2 + 3 s window, windows
every 1 s; 986 windows, which overlap, so they are far from 986 independent cars)::

    python -c "from goirl_ref.scene.synthetic import realism as r; print(r.realism_report(r.real_windows())['kinds'])"

Parked vehicles (``park_vehicles``) stand beside the rightmost lane of a road, in one of two places:

* a kerb bay: a drivable-area rectangle added to the map along the lane's right boundary, so the car is
  on the drivable area without blocking the lane, heading along it;
* a lot (``LOT_SHARE`` of them): a parking lot or driveway further out, ``LOT_GAP`` beyond the lane's
  edge, heading along the lane or across it (``LOT_ACROSS_SHARE``); its space is part of the drivable
  area (a rectangle added to the map) for ``LOT_DRIVABLE_SHARE`` of the lot cars, off it otherwise.

Moving traffic does not see parked cars. Their true speed is 0; the recording adds the same tracking
noise as to every other vehicle. The lot shares come from where the stationary focal cars of the two
real logs stand (``realism.placement_shares``; of 657 stationary windows, 26 % stand in a lane, 30 %
beside one and 44 % 4 m or more from any lane centreline, 26 % off the drivable area and 16 % across the
lane), which a kerb bay alone (every parked car beside a lane, on the drivable area, along the lane)
does not cover::

    python -c "from goirl_ref.scene.synthetic import realism as r; print(r.realism_report(r.real_windows())['stationary_placement'])"

``LOT_SHARE`` = 0.44 / (0.30 + 0.44) of the cars not in a lane stand away from the lanes;
``LOT_DRIVABLE_SHARE`` = 1 - 0.26 / 0.44 of those on the drivable area; ``LOT_ACROSS_SHARE`` = 0.16 / 0.44
across (every car standing across a lane counted as a lot car); all rounded to one decimal.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from goirl_ref.scene.scenario import MapData
from goirl_ref.scene.synthetic.lane_graph import locate

FOCAL_KINDS = ("moving", "slow", "starting", "stopping", "stationary")
REST_SPEED = 0.5          # m/s, "at rest" (1-s displacement speed)
SLOW_SPEED = 2.0          # m/s, median speed of a slow window (the synthetic min_focal_speed)
REAL_FOCAL_SHARES = dict(moving=0.224, slow=0.042, starting=0.032, stopping=0.035, stationary=0.666)
BAY_LENGTH, BAY_WIDTH = 7.0, 2.4         # m, a parking bay
BAY_SPACING = 7.5                        # m, least distance between two parked cars on a lane
LOT_SHARE = 0.6                          # of parked cars: in a lot or driveway, not a kerb bay
LOT_DRIVABLE_SHARE = 0.4                 # of lot cars: their space is on the drivable area
LOT_ACROSS_SHARE = 0.4                   # of lot cars: standing across the lane direction
LOT_GAP = (1.0, 6.0)                     # m, clearance between the lane's edge and a lot car's near side


def displacement_speed(xy, dt: float) -> np.ndarray:
    """(C, T, 2) tracks -> (C, T - 2h) speeds ``|p_{k+h} - p_{k-h}| / (2 h dt)``, ``h = round(0.5 / dt)``."""
    xy = np.asarray(xy, dtype=np.float64)
    h = max(int(round(0.5 / dt)), 1)
    if xy.ndim != 3 or xy.shape[2] != 2 or xy.shape[1] <= 2 * h:
        raise ValueError(f"displacement_speed: need (C, T, 2) tracks with T > {2 * h}, got shape {xy.shape}")
    step = xy[:, 2 * h:] - xy[:, :-2 * h]
    return np.hypot(step[..., 0], step[..., 1]) / (2 * h * dt)


def focal_kinds(xy, dt: float) -> np.ndarray:
    """The kind (``FOCAL_KINDS``) of each of C (C, T, 2) fully observed tracks: (C,) str array."""
    v = displacement_speed(xy, dt)
    rest_start, rest_end = v[:, 0] < REST_SPEED, v[:, -1] < REST_SPEED
    kind = np.where(np.median(v, axis=1) < SLOW_SPEED, "slow", "moving")
    kind = np.where(rest_start & ~rest_end, "starting", np.where(~rest_start & rest_end, "stopping", kind))
    return np.where((v < REST_SPEED).all(axis=1), "stationary", kind).astype("<U10")


def focal_shares(mix) -> dict:
    """``RecordingConfig.focal_mix`` -> ``{kind: share}`` (summing to 1), or None for "synthetic".

    ``mix``: "synthetic" (moving focals above ``min_focal_speed`` only), "real" (``REAL_FOCAL_SHARES``)
    or a sequence of five shares >= 0 in ``FOCAL_KINDS`` order (normalised to sum 1).
    """
    if isinstance(mix, str):
        if mix == "synthetic":
            return None
        if mix == "real":
            mix = [REAL_FOCAL_SHARES[k] for k in FOCAL_KINDS]
        else:
            raise ValueError(f"focal_mix: expected 'synthetic', 'real' or {len(FOCAL_KINDS)} shares, got {mix!r}")
    try:
        shares = np.asarray(mix, dtype=np.float64)
    except (TypeError, ValueError):
        shares = np.full(0, np.nan)
    if shares.shape != (len(FOCAL_KINDS),) or not np.all(np.isfinite(shares)) or np.any(shares < 0) \
            or shares.sum() <= 0:
        raise ValueError(f"focal_mix: need {len(FOCAL_KINDS)} finite shares >= 0 ({', '.join(FOCAL_KINDS)}) "
                         f"with a positive sum, got {mix!r}")
    return dict(zip(FOCAL_KINDS, (shares / shares.sum()).tolist()))


def _half_width(map_data: MapData, lane_id, point) -> float:
    """Distance from ``point`` to the lane's right boundary (its nearest vertex)."""
    right = np.asarray(map_data.lanes[lane_id].right_boundary, dtype=np.float64)
    return float(np.min(np.hypot(right[:, 0] - point[0], right[:, 1] - point[1])))


def park_vehicles(result, map_data: MapData, rng: np.random.Generator, density: float) -> tuple:
    """Parked cars beside the rightmost non-intersection lanes of one run, ``density`` per metre of lane.

    Per lane a Poisson number of cars at uniform arclengths (4 m clear of the lane ends, at least
    ``BAY_SPACING`` apart). A bay car is centred ``half width + 1.1 m`` right of the centreline and heads
    along it. A lot car (``LOT_SHARE``) heads along the lane or, with ``LOT_ACROSS_SHARE``, at right
    angles to it, and its near side is ``LOT_GAP`` (uniform) beyond the lane's right edge. Returns
    ``(TrafficResult with the parked cars appended as rows, MapData with a bay polygon per bay car and a
    space polygon per lot car on the drivable area (LOT_DRIVABLE_SHARE) added to the drivable areas)``;
    with no car, the inputs unchanged.
    """
    g, n_steps = result.graph, result.active.shape[1]
    lanes = np.flatnonzero(~g.is_intersection & (g.right < 0) & (g.length > 2 * BAY_LENGTH))
    count = rng.poisson(density * g.length[lanes])
    lane = np.repeat(lanes, count)
    s = 4.0 + rng.random(lane.size) * (g.length[lane] - 8.0)
    order = np.lexsort((s, lane))
    lane, s = lane[order], s[order]
    keep = np.concatenate([[True], (lane[1:] != lane[:-1]) | (np.diff(s) > BAY_SPACING)])[:lane.size]
    lane, s = lane[keep], s[keep]
    if lane.size == 0:
        return result, map_data
    point, tangent, _ = locate(g, lane, s)
    right = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    k = lane.size
    half_width = np.array([_half_width(map_data, g.ids[j], p) for j, p in zip(lane, point)])
    lot = rng.random(k) < LOT_SHARE
    across = lot & (rng.random(k) < LOT_ACROSS_SHARE)
    on_drivable = ~lot | (rng.random(k) < LOT_DRIVABLE_SHARE)
    half_depth = np.where(across, BAY_LENGTH, BAY_WIDTH) / 2          # the space's extent away from the lane
    offset = np.where(lot, half_width + rng.uniform(*LOT_GAP, k) + half_depth, half_width + 1.1)
    centre = point + offset[:, None] * right
    heading = np.arctan2(tangent[:, 1], tangent[:, 0]) + np.where(across, np.pi / 2, 0.0)
    corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * [BAY_LENGTH, BAY_WIDTH]
    forward = np.stack([np.cos(heading), np.sin(heading)], axis=1)                   # the car's own axes
    side = np.stack([-forward[:, 1], forward[:, 0]], axis=1)
    spaces = [c + corners[:, :1] * f + corners[:, 1:] * sd
            for c, f, sd, keep_space in zip(centre, forward, side, on_drivable) if keep_space]
    parked = dict(
        positions=np.repeat(centre[:, None], n_steps, axis=1), headings=np.repeat(heading[:, None], n_steps, axis=1),
        velocities=np.zeros((k, n_steps, 2)), speed=np.zeros((k, n_steps)), active=np.ones((k, n_steps), bool),
        lane=np.repeat(lane[:, None], n_steps, axis=1), s_lane=np.repeat(s[:, None], n_steps, axis=1),
        length=rng.uniform(4.0, 5.2, k), is_bus=np.zeros(k, bool))
    grown = result._replace(**{name: np.concatenate([getattr(result, name), value]) for name, value in parked.items()})
    return grown, replace(map_data, drivable_areas=list(map_data.drivable_areas) + spaces)
