"""Barricades for the drivable-area-change experiment (paper Fig. 1 and 5, App. C.1).

The paper turns a previously free region of a scene into an undrivable one at test time and asks
whether the predictor adapts. Here the region follows from the lane graph:

1. ``lane_routes``: every route (chain of successor lanes) from the focal agent's lane, long enough
   to reach beyond its future (``1.5 x`` the reach of the ground truth or of constant velocity, plus
   ``depth`` + 30 m, so that a slow agent's routes still leave the junction);
2. the *divergence point*: the end of the last lane all routes share (arc length ``s_div``);
3. ``barricade_case``: the route the ground truth follows is blocked from where it has separated from
   every other route (centerlines ``separation`` metres apart) to ``depth`` metres into its exit arm;
   inside the junction the block is one lane wide, on the exit arm it spans the arm's whole width
   (every lane of either direction there, plus ``margin`` for the drivable area beyond the lanes);
4. a scene *qualifies* when the ground truth enters the block, at least one route does not, and the
   block keeps ``clearance`` metres from the agent's present position.

``block(scenario, polygon)`` marks the polygon undrivable; preprocessing then drops the
drivable-area nodes inside it. ``barricade_measures`` scores predictions (see its docstring);
``barricade_polygon`` is the toy scene's fixed barricade, ``arm_barricade`` the older corridor over the
later ground truth (tutorial 03). The junction test set: ``scene/barricade_data.py``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from matplotlib.path import Path
from scipy.spatial import cKDTree

from goirl_ref.scene.scenario import Scenario, check_polygon


def block(scenario: Scenario, polygon) -> Scenario:
    """The paper's barricade (Fig. 1 / Fig. 5): a new Scenario with ``polygon`` marked undrivable.

    Inputs: ``polygon`` (P, 2) array-like of (x, y) metres in the scenario frame, P >= 3, finite, with
    non-zero area. Returns a new Scenario whose ``blocked_regions`` is the old list plus a float64 copy
    of the polygon; all other fields are shared with ``scenario`` (nothing is mutated).
    Preprocessing drops the drivable-area nodes inside blocked regions.
    """
    try:
        polygon = np.array(polygon, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"block: polygon must be a (P, 2) array of numbers ({err})") from None
    if polygon.ndim != 2 or polygon.shape[1] != 2:
        raise ValueError(f"block: polygon must have shape (P, 2), got {polygon.shape}")
    check_polygon("block", "polygon", polygon)
    x, y = polygon[:, 0], polygon[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))   # shoelace formula
    if area <= 0.0:
        raise ValueError("block: polygon has zero area (its points are collinear)")
    return replace(scenario, blocked_regions=list(scenario.blocked_regions) + [polygon])


# ------------------------------------------------------------------------------- lane routes

@dataclass(frozen=True)
class Route:
    """One chain of successor lanes from the agent: ``lanes`` ids in travel order; ``points`` (P, 2)
    its centerline from the agent's projection on the first lane; ``arclength`` (P,); ``lane_start``
    (len(lanes),) arc length where each lane begins (0 for the first)."""
    lanes: tuple
    points: np.ndarray
    arclength: np.ndarray
    lane_start: np.ndarray


def _arclength(points):
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])


def focal_heading(scenario: Scenario) -> float:
    """Heading of the focal at present: displacement over the last 5 steps, else the recorded one."""
    f, p = scenario.focal_index, scenario.n_observed - 1
    earlier = np.flatnonzero(scenario.valid[f, :max(p - 4, 0)])
    if earlier.size:
        d = scenario.positions[f, p] - scenario.positions[f, earlier[-1]]
        if np.hypot(*d) >= 0.5:
            return float(np.arctan2(d[1], d[0]))
    return float(scenario.headings[f, p])


def agent_lane(scenario: Scenario, max_angle: float = np.deg2rad(60.0)):
    """(lane id, vertex index) of the centerline point nearest the focal's present position among
    lanes whose direction there is within ``max_angle`` of its heading (any lane if none is); None
    for a map without lanes."""
    xy = scenario.positions[scenario.focal_index, scenario.n_observed - 1]
    u = np.array([np.cos(focal_heading(scenario)), np.sin(focal_heading(scenario))])
    best = None
    for lane in scenario.map.lanes.values():
        c = lane.centerline
        i = int(np.argmin(np.hypot(*(c - xy).T)))
        t = c[min(i + 1, len(c) - 1)] - c[max(i - 1, 0)]
        aligned = np.dot(t, u) >= np.cos(max_angle) * np.hypot(*t)
        key = (not aligned, float(np.hypot(*(c[i] - xy))))
        if best is None or key < best[0]:
            best = (key, lane.id, i)
    return None if best is None else (best[1], best[2])


def project_on_polyline(points, xy) -> tuple:
    """(segment index i, fraction t in [0, 1], distance): the point of the polyline ``points`` (P, 2)
    nearest to ``xy`` (2,) is ``points[i] + t (points[i + 1] - points[i])``."""
    a, ab = points[:-1], np.diff(points, axis=0)                           # S,2 segments
    t = np.clip(np.einsum("ij,ij->i", xy - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0.0, 1.0)
    dist = np.hypot(*(a + t[:, None] * ab - xy).T)
    i = int(np.argmin(dist))
    return i, float(t[i]), float(dist[i])


def start_lanes(scenario: Scenario, max_angle: float = np.deg2rad(60.0), slack: float = 0.5) -> list:
    """Every lane the focal may be driving on: [(lane id, vertex index), ...], nearest first.

    A lane qualifies when its centerline polyline passes within its half-width (half the median
    distance from its left boundary's points to its right boundary) plus ``slack`` metres of the
    focal's present position and its direction there is within ``max_angle`` of the focal's heading
    (``focal_heading``). The vertex
    index is the start of the centerline segment nearest to the agent, so a route from it begins at
    or behind the agent. A qualifying lane that is a successor of another qualifying lane is dropped
    (the routes from its predecessor pass through it; of lanes that are all each other's successors,
    one is kept). Empty when no lane qualifies."""
    xy = scenario.positions[scenario.focal_index, scenario.n_observed - 1]
    heading = focal_heading(scenario)
    u = np.array([np.cos(heading), np.sin(heading)])
    found = {}
    for lane in scenario.map.lanes.values():
        i, _, dist = project_on_polyline(lane.centerline, xy)
        step = lane.centerline[i + 1] - lane.centerline[i]
        if dist > 10.0 + slack or np.dot(step, u) < np.cos(max_angle) * np.hypot(*step):
            continue                                                       # wider than any lane, or not aligned
        half = 0.5 * np.median(cKDTree(lane.right_boundary).query(lane.left_boundary)[0])
        if dist <= half + slack:
            found[lane.id] = (dist, i)
    successors = {s for k in found for s in scenario.map.lanes[k].successors}
    keep = [k for k in found if k not in successors] or sorted(found, key=lambda k: found[k])[:1]   # a loop
    return [(k, found[k][1]) for k in sorted(keep, key=lambda k: (found[k][0], k))]


def lane_routes(scenario: Scenario, max_length: float, max_lanes: int = 12, starts=None) -> list:
    """Every successor chain from the focal's lane, each cut at ``max_length`` metres of centerline
    from its first point or ended at a lane without successors in the map.

    ``starts``: list of (lane id, vertex index) to begin from (e.g. ``start_lanes``); default the
    single ``agent_lane``. Returns a list of ``Route``, depth first, successors in the map's order,
    the routes of each start in the order of ``starts``."""
    if starts is None:
        start = agent_lane(scenario)
        starts = [] if start is None else [start]
    lanes = scenario.map.lanes
    routes, stack = [], [((k,), lanes[k].centerline[i:], [0.0]) for k, i in reversed(starts)]
    while stack:
        ids, points, lane_start = stack.pop()
        arc = _arclength(points)
        nxt = [s for s in lanes[ids[-1]].successors if s in lanes and s not in ids]
        if arc[-1] >= max_length or not nxt or len(ids) >= max_lanes:
            keep = int(np.searchsorted(arc, max_length, side="right"))
            routes.append(Route(ids, points[:max(keep, 2)], arc[:max(keep, 2)], np.array(lane_start)))
            continue
        for s in reversed(nxt):
            c = lanes[s].centerline
            c = c[1:] if np.hypot(*(c[0] - points[-1])) < 1e-6 else c
            stack.append((ids + (s,), np.concatenate([points, c]), lane_start + [float(arc[-1])]))
    return routes


def divergence(routes) -> tuple:
    """(number of leading lanes all routes share, arc length s_div where the last shared lane ends);
    (len(lanes), inf) for a single route."""
    if len(routes) < 2:
        return (len(routes[0].lanes) if routes else 0), np.inf
    m = 0
    while all(len(r.lanes) > m + 1 and r.lanes[m] == routes[0].lanes[m] for r in routes):
        m += 1
    return m, float(routes[0].lane_start[m])


def _distance_to(points, polyline):
    return cKDTree(polyline).query(points)[0]


def _inside(polygon, points):
    return Path(polygon).contains_points(np.asarray(points).reshape(-1, 2))


def route_enters(route: Route, polygon) -> bool:
    """Does the route's centerline (resampled every 0.5 m) have a point inside the polygon?"""
    s = np.arange(0.0, route.arclength[-1] + 1e-9, 0.5)
    pts = np.stack([np.interp(s, route.arclength, route.points[:, k]) for k in (0, 1)], axis=1)
    return bool(_inside(polygon, pts).any())


# --------------------------------------------------------------------------------- the block

@dataclass(frozen=True)
class BarricadeCase:
    """A qualifying scene's barricade (world frame): ``polygon`` (P, 2); ``routes`` list of Route;
    ``blocked`` (R,) bool, route r enters the polygon; ``truth_route`` index of the route the ground
    truth follows; ``divergence_s`` s_div; ``exit_lane`` the blocked arm's first lane;
    ``decision_time`` seconds until the ground truth passes the divergence point."""
    polygon: np.ndarray
    routes: list
    blocked: np.ndarray
    truth_route: int
    divergence_s: float
    exit_lane: int
    decision_time: float


def road_width(scenario, centre, tangent, max_half_width, margin):
    """(lo, hi) lateral extent (along the left normal) of all non-junction lanes of either direction
    crossing the line through ``centre`` across ``tangent``, within ``max_half_width``."""
    normal = np.array([-tangent[1], tangent[0]])
    lo, hi = 0.0, 0.0
    for lane in scenario.map.lanes.values():
        if lane.is_intersection:
            continue
        c = lane.centerline
        t = np.gradient(c, axis=0)
        t /= np.maximum(np.hypot(*t.T), 1e-9)[:, None]
        near = (np.abs((c - centre) @ tangent) <= 1.0) & (np.abs(t @ tangent) >= np.cos(np.deg2rad(20)))
        near &= np.abs((c - centre) @ normal) <= max_half_width
        if near.any():
            side = np.concatenate([lane.left_boundary[near], lane.right_boundary[near]]) - centre
            lo, hi = min(lo, (side @ normal).min()), max(hi, (side @ normal).max())
    return lo - margin, hi + margin


def barricade_case(scenario: Scenario, depth: float = 12.0, separation: float = 4.0, margin: float = 1.0,
                   clearance: float = 2.0, max_half_width: float = 15.0):
    """The exit-arm barricade of the module docstring: (BarricadeCase or None, reason str).

    Reasons for None: "standing" (future reach < 2 m), "no lane", "one route" (the routes from the
    agent's lane never split), "no exit arm" (the truth's route ends inside the junction), "covers the
    agent", "truth does not enter", "every route enters". The reason of a qualifying scene is "ok".
    """
    f, t0 = scenario.focal_index, scenario.n_observed
    future = scenario.positions[f, t0:][scenario.valid[f, t0:]]
    present = scenario.positions[f, t0 - 1]
    path = np.concatenate([present[None], future])
    speed = np.hypot(*scenario.velocities[f, t0 - 1])
    reach = max(_arclength(path)[-1], speed * (scenario.timestamps[-1] - scenario.timestamps[t0 - 1]))
    if len(future) < 2 or reach < 2.0:
        return None, "standing"
    routes = lane_routes(scenario, 1.5 * reach + depth + 30.0)
    if not routes:
        return None, "no lane"
    m, s_div = divergence(routes)
    if len(routes) < 2:
        return None, "one route"
    truth = int(np.argmin([_distance_to(future, r.points).mean() for r in routes]))
    route = routes[truth]
    lanes = scenario.map.lanes
    exits = [j for j in range(m, len(route.lanes)) if not lanes[route.lanes[j]].is_intersection]
    if not exits:
        return None, "no exit arm"
    s_exit = float(route.lane_start[exits[0]])
    others = [r for r in routes if route.lanes[exits[0]] not in r.lanes]
    apart = np.min([_distance_to(route.points, r.points) for r in others] + [np.full(len(route.points), np.inf)], 0)
    after = np.flatnonzero((route.arclength >= s_div) & (apart >= separation))
    if after.size == 0 or route.arclength[-1] < s_exit + 0.5:
        return None, "no exit arm"
    s0, s1 = float(route.arclength[after[0]]), min(s_exit + depth, float(route.arclength[-1]))
    s = np.unique(np.concatenate([np.arange(s0, s1, 1.0), [s1], [s_exit] if s0 < s_exit < s1 else []]))
    xy = np.stack([np.interp(s, route.arclength, route.points[:, k]) for k in (0, 1)], axis=1)
    left, right = [], []
    for k, (c, sk) in enumerate(zip(xy, s)):
        t = xy[min(k + 1, len(s) - 1)] - xy[max(k - 1, 0)]
        t = t / max(np.hypot(*t), 1e-9)
        n = np.array([-t[1], t[0]])
        if sk < s_exit:                   # inside the junction: the truth's connector, one lane wide
            lane = lanes[route.lanes[int(np.searchsorted(route.lane_start, sk, side="right")) - 1]]
            half = 0.5 * np.median(np.hypot(*(lane.left_boundary - lane.right_boundary).T)) + 0.5
            gap = float(np.interp(sk, route.arclength, apart)) - half - 0.25
            lo, hi = -min(half, gap), min(half, gap)
        else:                             # the exit arm: its whole width
            lo, hi = road_width(scenario, c, t, max_half_width, margin)
        left.append(c + hi * n)
        right.append(c + lo * n)
    polygon = np.concatenate([left, right[::-1]])
    if len(s) < 2 or _inside(polygon, present).any() or np.min(np.hypot(*(polygon - present).T)) < clearance:
        return None, "covers the agent"
    if not _inside(polygon, future).any():
        return None, "truth does not enter"
    blocked = np.array([route_enters(r, polygon) for r in routes])
    if blocked.all():
        return None, "every route enters"
    _, j = cKDTree(route.points).query(future)
    passed = np.flatnonzero(route.arclength[j] >= s_div)
    dt = scenario.timestamps[t0:][scenario.valid[f, t0:]] - scenario.timestamps[t0 - 1]
    decision = float(dt[passed[0]]) if passed.size else np.inf
    return BarricadeCase(polygon, routes, blocked, truth, s_div, route.lanes[exits[0]], decision), "ok"


# ------------------------------------------------------------------------------------ measures

def mass_entering(pred, prob, polygon) -> np.ndarray:
    """Probability mass of the predicted trajectories with at least one point inside ``polygon``.

    Inputs: pred (N, K, T, 2) or (K, T, 2), prob (N, K) or (K,), polygon (P, 2) in the same frame.
    Returns (N,) floats in [0, 1] (a float for unbatched input); probabilities are renormalised.
    """
    pred = np.asarray(pred, dtype=np.float64)
    prob = np.asarray(prob, dtype=np.float64)
    single = pred.ndim == 3
    if single:
        pred, prob = pred[None], prob[None]
    if pred.ndim != 4 or prob.shape != pred.shape[:2]:
        raise ValueError(f"mass_entering: pred (N, K, T, 2) and prob (N, K) expected, got {pred.shape}, {prob.shape}")
    inside = _inside(np.asarray(polygon, dtype=np.float64), pred.reshape(-1, 2))
    enters = inside.reshape(pred.shape[:3]).any(axis=2)                    # N,K
    mass = (prob * enters).sum(axis=1) / prob.sum(axis=1)
    return float(mass[0]) if single else mass


def follows(endpoints, routes, divergence_s: float, lateral: float = 2.0) -> np.ndarray:
    """(K,) int: the route each endpoint follows, or -1.

    An endpoint e follows route r when r is the route nearest to e (distance to the centerline
    polyline's vertices, sampled <= 1 m), that distance is at most ``lateral`` metres and the arc
    length of e's nearest vertex on r is beyond ``divergence_s`` (a trajectory that stops before the
    routes split follows none of them). Inputs: endpoints (K, 2); routes list of (P_r, 2) polylines
    starting at the agent; all in one frame.
    """
    endpoints = np.asarray(endpoints, dtype=np.float64).reshape(-1, 2)
    if not routes:
        return np.full(len(endpoints), -1)
    query = [cKDTree(r).query(endpoints) for r in routes]
    dist = np.array([d for d, _ in query])                                 # R,K
    beyond = np.array([_arclength(r)[j] > divergence_s for r, (_, j) in zip(routes, query)])
    nearest = np.argmin(dist, axis=0)
    k = np.arange(len(endpoints))
    ok = (dist[nearest, k] <= lateral) & beyond[nearest, k]
    return np.where(ok, nearest, -1)


def barricade_measures(pred, prob, polygon, remaining, blocked_routes=(), divergence_s=0.0, plans=None,
                       plan_lengths=None, coarse_grid=None, lateral: float = 2.0) -> dict:
    """The experiment's three numbers for one scene (all inputs in one frame, e.g. the agent's).

    ``mass_entering``: sum of p_k over trajectories with a point inside the polygon (p renormalised);
    ``mass_remaining``: sum of p_k over trajectories whose endpoint follows (``follows``) one of the
    ``remaining`` routes (those that do not enter the block) rather than one of ``blocked_routes``;
    ``plan_share`` (when plans are given): the share of plans with a cell whose *centre* lies inside
    the polygon (``coarse_grid.cell_centers()``; plans (L, H, 2) int cells, plan_lengths (L,)).

    Inputs: pred (K, T, 2), prob (K,), polygon (P, 2), remaining / blocked_routes lists of (P_r, 2).
    Returns {"mass_entering", "mass_remaining"[, "plan_share"]} floats in [0, 1].
    """
    pred, prob = np.asarray(pred, dtype=np.float64), np.asarray(prob, dtype=np.float64)
    if pred.ndim != 3 or prob.shape != pred.shape[:1]:
        raise ValueError(f"barricade_measures: pred (K, T, 2), prob (K,) expected, got {pred.shape}, {prob.shape}")
    routes = list(remaining) + list(blocked_routes)
    on = follows(pred[:, -1], routes, divergence_s, lateral)
    out = {"mass_entering": mass_entering(pred, prob, polygon),
           "mass_remaining": float((prob * ((on >= 0) & (on < len(remaining)))).sum() / prob.sum())}
    if plans is not None:
        plans = np.asarray(plans)
        inside = _inside(polygon, coarse_grid.cell_centers().reshape(-1, 2)).reshape(coarse_grid.shape)
        steps = np.arange(plans.shape[1])[None] < np.asarray(plan_lengths)[:, None]          # L,H
        out["plan_share"] = float((inside[plans[..., 0], plans[..., 1]] & steps).any(axis=1).mean())
    return out


def _nearest_lane(scenario: Scenario, xy) -> int:
    lanes = list(scenario.map.lanes.values())
    return lanes[int(np.argmin([np.hypot(*(l.centerline - xy).T).min() for l in lanes]))].id


def _carriageway(scenario: Scenario, lane_id: int) -> list:
    """The lane and all its same-direction neighbours, left to right."""
    lanes, ids = scenario.map.lanes, [lane_id]
    while lanes[ids[0]].left_neighbor in lanes and lanes[ids[0]].left_neighbor not in ids:
        ids.insert(0, lanes[ids[0]].left_neighbor)
    while lanes[ids[-1]].right_neighbor in lanes and lanes[ids[-1]].right_neighbor not in ids:
        ids.append(lanes[ids[-1]].right_neighbor)
    return ids


def barricade_polygon(scenario: Scenario) -> np.ndarray:
    """A (4, 2) polygon across the exit arm the focal could take at its next junction but does not
    (the toy scene ``crossing_barricade``): 3 m deep across all its same-direction lanes, 0.5 m
    after the junction box."""
    lanes, f, p = scenario.map.lanes, scenario.focal_index, scenario.n_observed - 1
    lane = _nearest_lane(scenario, scenario.positions[f, p])
    for _ in range(4):                                   # follow the route to the next choice
        if len(lanes[lane].successors) >= 2:
            break
        if not lanes[lane].successors:
            raise ValueError(f"barricade_polygon: scene {scenario.scenario_id}: no junction ahead of the focal")
        lane = lanes[lane].successors[0]
    exits = [lanes[c].successors[0] for c in lanes[lane].successors if lanes[c].successors]
    if len(exits) < 2:
        raise ValueError(f"barricade_polygon: scene {scenario.scenario_id}: the focal has no alternative exit")
    future = scenario.positions[f, scenario.n_observed:]
    far = max(exits, key=lambda e: np.hypot(*(lanes[e].centerline[:, None] - future[None]).T).min())
    centre = lanes[far].centerline
    origin, tangent = centre[0], (centre[1] - centre[0]) / np.hypot(*(centre[1] - centre[0]))
    normal = np.array([-tangent[1], tangent[0]])
    way = _carriageway(scenario, far)
    side = np.concatenate([np.stack([lanes[i].left_boundary[0], lanes[i].right_boundary[0]]) for i in way]) - origin
    lo, hi = (side @ normal).min() - 0.3, (side @ normal).max() + 0.3
    return np.array([origin + a * tangent + b * normal for a, b in ((0.5, lo), (3.5, lo), (3.5, hi), (0.5, hi))])


def arm_barricade(scenario: Scenario, half_width: float = 3.0, start_fraction: float = 0.5,
                  extend: float = 4.0):
    """A corridor polygon over the junction arm the focal's ground truth drives into, or None.

    The older experiment's region (tutorial 03): None unless the ground truth touches a junction lane;
    else the ground truth from the later of (junction entry, ``start_fraction`` of its length) to its
    end, ``extend`` metres further, ``half_width`` to each side. Returns (P, 2) world frame, or None.
    """
    lanes = list(scenario.map.lanes.values())
    if not lanes:
        return None
    points = np.concatenate([lane.centerline for lane in lanes])
    flags = np.concatenate([np.full(len(lane.centerline), bool(lane.is_intersection)) for lane in lanes])
    f, t0 = scenario.focal_index, scenario.n_observed
    future = scenario.positions[f, t0:][scenario.valid[f, t0:]]
    if len(future) < 3:
        return None
    _, nearest = cKDTree(points).query(future)
    on_junction = np.flatnonzero(flags[nearest])
    if on_junction.size == 0:
        return None
    arclen = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(future, axis=0), axis=1))])
    if arclen[-1] < 2.0:                                   # (nearly) standing: nothing to block
        return None
    s0 = max(arclen[on_junction[0]], start_fraction * arclen[-1])
    path = future[arclen >= s0]
    if len(path) < 2:
        path = future[-2:]
    direction = path[-1] - path[-2]
    direction = direction / max(np.hypot(*direction), 1e-9)
    path = np.concatenate([path, path[-1:] + extend * direction[None]])
    tangent = np.gradient(path, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    left, right = path + half_width * normal, path - half_width * normal
    return np.concatenate([left, right[::-1]]).astype(np.float64)
