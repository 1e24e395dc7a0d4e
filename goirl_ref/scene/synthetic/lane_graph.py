"""The lane graph of a ``MapData`` as arrays: smoothed centerlines, curve speed limits, routes.

``build_lane_graph`` turns the drivable lanes of any map (synthetic or Argoverse 2) into flat arrays the
traffic model (``traffic.py``) indexes by lane: centerlines resampled every <= ``GRAPH_SPACING`` m and
smoothed, the curvature speed profile ``v_allow``, successors with route-choice weights and same-way
neighbours. ``merge_graphs`` puts several maps side by side, ``locate`` maps (lane, arclength) to a
point and tangent, ``sample_routes`` draws lane chains.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from goirl_ref.scene.geometry import resample_polylines_by_spacing, wrap_angle
from goirl_ref.scene.synthetic.config import TrafficConfig

V_CAP = 30.0       # m/s, speed limit where a lane is straight
GRAPH_SPACING = 0.5   # m, centerline resampling of the lane graph
SMOOTH_HALF = 5       # points either side in the centerline moving average (2.5 m)
CURVATURE_HALF = 2    # segments either side in the heading difference of the curvature
B_CURVE = 2.0      # m/s^2, comfortable braking used for the curve speed profile


class LaneGraph(NamedTuple):
    """A ``MapData`` lane graph as arrays (L drivable lanes, P resampled centerline points)."""
    ids: np.ndarray            # (L,) map lane ids
    points: np.ndarray         # (P, 2) smoothed centerlines, each lane resampled every <= GRAPH_SPACING
    first: np.ndarray          # (L,) index of a lane's first point
    n_points: np.ndarray       # (L,)
    step: np.ndarray           # (L,) spacing of a lane's points
    length: np.ndarray         # (L,)
    v_allow: np.ndarray        # (P,) fastest speed from which every curve ahead (same lane) is reachable
    successors: np.ndarray     # (L, S) lane indices, -1 padded
    successor_weight: np.ndarray  # (L, S) route-choice weights (0 where padded)
    left: np.ndarray           # (L,) neighbour lane index or -1 (same direction only)
    right: np.ndarray
    is_intersection: np.ndarray  # (L,) bool
    sources: np.ndarray        # lanes without a predecessor (vehicles enter here)
    dead_end: np.ndarray       # (L,) bool, the road ends with the lane: vehicles stop there instead of leaving


def _padded(rows: list, fill, dtype) -> np.ndarray:
    width = max([len(r) for r in rows] + [1])
    out = np.full((len(rows), width), fill, dtype=dtype)
    for i, r in enumerate(rows):
        out[i, :len(r)] = r
    return out


def build_lane_graph(map_data, config: TrafficConfig = TrafficConfig(), b_comf: float = B_CURVE,
                     stop_at_dead_ends: bool = False) -> LaneGraph:
    """Arrays of the drivable lanes (``lane_type`` in ``config.lane_types``, length > 0.1 m).

    Centerlines are resampled every <= ``GRAPH_SPACING`` m and smoothed by a centred moving average of
    up to ``2 SMOOTH_HALF + 1`` points (shrinking towards the fixed lane ends), so vehicles follow
    smooth paths even on coarse real polylines. Curvature ``kappa_i = |wrap(psi_{i+c} - psi_{i-c})| /
    (2 c h)`` from segment headings psi (c = ``CURVATURE_HALF``); ``v_lim = min(sqrt(a_lat_max / kappa),
    V_CAP)``; ``v_allow_i = sqrt(min_{j >= i} (v_lim_j^2 + 2 b s_j) - 2 b s_i)`` within the lane (a reverse
    cumulative minimum). Unknown neighbour / successor ids and neighbours driving the other way are
    dropped.

    Where a lane has no successor in the graph, vehicles leave the map at its end. With
    ``stop_at_dead_ends`` a lane whose ``successors`` list is empty in ``map_data`` is a ``dead_end``
    instead (the road ends there; vehicles stop before its end), while a lane naming successors that are
    not in the map still leads off it. On the synthetic layouts an empty list is a road leaving the
    map, hence the default False (no dead end).
    """
    lanes = [l for l in map_data.lanes.values() if l.lane_type in config.lane_types]
    raw = [np.asarray(l.centerline, dtype=np.float64).reshape(-1, 2) for l in lanes]
    length = np.array([np.hypot(*np.diff(c, axis=0).T).sum() for c in raw])
    lanes = [l for l, n in zip(lanes, length) if n > 0.1]
    if not lanes:
        raise ValueError("build_lane_graph: the map has no drivable lane (lane_type in "
                         f"{config.lane_types}, length > 0.1 m)")
    raw = [np.asarray(l.centerline, dtype=np.float64).reshape(-1, 2) for l in lanes]
    if not all(np.all(np.isfinite(c)) for c in raw):
        raise ValueError("build_lane_graph: a lane centerline holds NaN or inf")
    n_lanes = len(lanes)
    # resample every lane at once (a tiny jitter keeps the joint arclength axis strictly increasing)
    points, n_seg, length = resample_polylines_by_spacing(raw, GRAPH_SPACING, axis="running", arc_jitter=1e-9,
                                                          return_length=True)
    first = np.cumsum(n_seg + 1) - (n_seg + 1)
    lane_of = np.repeat(np.arange(n_lanes), n_seg + 1)
    local = np.arange(lane_of.size) - first[lane_of]
    step = length / n_seg
    half = np.minimum(np.minimum(local, n_seg[lane_of] - local), SMOOTH_HALF)       # window never leaves the lane
    window_sum = np.concatenate([np.zeros((1, 2)), np.cumsum(points, axis=0)])
    points = (window_sum[np.arange(len(points)) + half + 1] - window_sum[np.arange(len(points)) - half]) \
        / (2 * half + 1)[:, None]

    # curvature and the comfortable speed profile
    d = np.diff(points, axis=0, append=points[-1:])
    psi = np.arctan2(d[:, 1], d[:, 0])                              # heading of segment i -> i+1
    lo = first[lane_of] + np.maximum(local - CURVATURE_HALF, 0)
    hi = first[lane_of] + np.minimum(local + CURVATURE_HALF - 1, n_seg[lane_of] - 1)
    turn = np.abs(wrap_angle(psi[hi] - psi[lo]))
    kappa = np.where(hi > lo, turn / np.maximum(hi - lo, 1) / step[lane_of], 0.0)
    v_lim = np.minimum(np.sqrt(config.a_lat_max / np.maximum(kappa, 1e-9)), V_CAP)
    s_local = local * step[lane_of]
    q = np.full((n_lanes, int(n_seg.max()) + 1), np.inf)
    q[lane_of, local] = v_lim ** 2 + 2 * b_comf * s_local
    q = np.minimum.accumulate(q[:, ::-1], axis=1)[:, ::-1]
    v_allow = np.sqrt(np.maximum(q[lane_of, local] - 2 * b_comf * s_local, 0.0))

    index = {l.id: i for i, l in enumerate(lanes)}
    heading_in = psi[first]
    heading_out = psi[first + n_seg - 1]
    succ = [[index[s] for s in l.successors if s in index] for l in lanes]
    has_pred = np.zeros(n_lanes, dtype=bool)
    for i, l in enumerate(lanes):
        has_pred[i] = any(p in index for p in l.predecessors)
        for s in succ[i]:
            has_pred[s] = True
    successors = _padded(succ, -1, np.int64)
    turning = np.abs(wrap_angle(heading_out - heading_in)) > np.deg2rad(30)
    weight = np.where(successors >= 0, np.where(turning[successors], config.turn_weight, 1.0), 0.0)

    def neighbour(name):
        nb = np.array([index.get(getattr(l, name), -1) for l in lanes], dtype=np.int64)
        same_way = np.cos(heading_in - heading_in[nb]) > 0.5
        return np.where((nb >= 0) & same_way, nb, -1)

    return LaneGraph(ids=np.array([l.id for l in lanes], dtype=np.int64), points=points, first=first,
                     n_points=n_seg + 1, step=step, length=length, v_allow=v_allow, successors=successors,
                     successor_weight=weight, left=neighbour("left_neighbor"), right=neighbour("right_neighbor"),
                     is_intersection=np.array([bool(l.is_intersection) for l in lanes]),
                     sources=np.flatnonzero(~has_pred),
                     dead_end=np.array([stop_at_dead_ends and not l.successors for l in lanes], dtype=bool))


def merge_graphs(graphs: list) -> tuple:
    """Several lane graphs side by side as one (indices shifted); returns ``(graph, lane_offsets)``."""
    if len(graphs) == 1:
        return graphs[0], np.zeros(1, dtype=np.int64)
    n_lanes = np.array([len(g.ids) for g in graphs])
    lane_off = np.concatenate([[0], np.cumsum(n_lanes)[:-1]])
    point_off = np.concatenate([[0], np.cumsum([len(g.points) for g in graphs])[:-1]])
    width = max(g.successors.shape[1] for g in graphs)
    shift = lambda a, o: np.where(a >= 0, a + o, -1)  # noqa: E731
    pad = lambda a, fill: np.pad(a, ((0, 0), (0, width - a.shape[1])), constant_values=fill)  # noqa: E731
    cat = lambda name: np.concatenate([getattr(g, name) for g in graphs])  # noqa: E731
    merged = LaneGraph(
        ids=cat("ids"), points=cat("points"), first=np.concatenate([g.first + o for g, o in zip(graphs, point_off)]),
        n_points=cat("n_points"), step=cat("step"), length=cat("length"), v_allow=cat("v_allow"),
        successors=np.concatenate([pad(shift(g.successors, o), -1) for g, o in zip(graphs, lane_off)]),
        successor_weight=np.concatenate([pad(g.successor_weight, 0.0) for g in graphs]),
        left=np.concatenate([shift(g.left, o) for g, o in zip(graphs, lane_off)]),
        right=np.concatenate([shift(g.right, o) for g, o in zip(graphs, lane_off)]),
        is_intersection=cat("is_intersection"), dead_end=cat("dead_end"),
        sources=np.concatenate([g.sources + o for g, o in zip(graphs, lane_off)]))
    return merged, lane_off


def locate(graph: LaneGraph, lane, s_lane):
    """(K,) lane indices and arclengths on them -> ((K, 2) points, (K, 2) unit tangents, (K,) v_allow)."""
    h = graph.step[lane]
    k = np.minimum(np.maximum(np.floor(s_lane / h).astype(np.int64), 0), graph.n_points[lane] - 2)
    j = graph.first[lane] + k
    frac = np.minimum(np.maximum(s_lane / h - k, 0.0), 1.0)[:, None]
    chord = graph.points[j + 1] - graph.points[j]
    tangent = chord / np.maximum(np.hypot(chord[:, 0], chord[:, 1]), 1e-9)[:, None]
    return graph.points[j] + frac * chord, tangent, graph.v_allow[j + 1]


def sample_routes(graph: LaneGraph, start_lane, rng, config: TrafficConfig):
    """Random lane chains from ``start_lane`` (K,): successors drawn with ``successor_weight``.

    Returns ``(route (K, R) lane indices -1 padded, offsets (K, R + 1) arclength where each route lane
    starts, inf after the end)``; chains stop after ``config.route_length`` metres or at a dead end.
    """
    k = len(start_lane)
    route = np.full((k, 40), -1, dtype=np.int64)
    route[:, 0] = start_lane
    total = graph.length[start_lane].copy()
    n_used = 1
    for r in range(1, route.shape[1]):                   # loop over route depth, vectorised over vehicles
        last = route[:, r - 1]
        going = (last >= 0) & (total < config.route_length)
        if not going.any():
            break
        w = graph.successor_weight[last] * going[:, None]
        cum = np.cumsum(w, axis=1)
        pick = (cum <= rng.random(k)[:, None] * cum[:, -1:]).sum(axis=1)
        nxt = np.where(cum[:, -1] > 0, graph.successors[last, np.minimum(pick, w.shape[1] - 1)], -1)
        route[:, r] = nxt
        total += np.where(nxt >= 0, graph.length[nxt], 0.0)
        n_used = r + 1
    route = route[:, :n_used]
    lengths = np.where(route >= 0, graph.length[route], np.inf)
    return route, np.concatenate([np.zeros((k, 1)), np.cumsum(lengths, axis=1)], axis=1)
