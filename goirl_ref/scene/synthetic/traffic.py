"""Traffic on any lane graph: lane-graph routes, IDM car following, curvature limits, lane changes.

A microscopic simulator at 10 Hz that only needs a ``MapData`` lane graph, so it runs on the synthetic
layouts of ``synthetic/layouts.py`` and on a real Argoverse 2 map alike (docs/data.md). Each vehicle
holds a *route* (a chain of lanes drawn among the successors, turns weighted by ``turn_weight``) and
its arclength ``s`` along it. One Python loop over time steps; every step is vectorised over vehicles:

* leader: the nearest vehicle ahead on the route. Each vehicle b is entered on its current lane and
  its next two at ``u_b(c) = s_b - start_b(c)`` (negative before b reaches c); a's leader is the
  nearest entry ahead of ``u_a(c)`` on a's next ``K_AHEAD`` lanes, found by one sort and one
  ``searchsorted``. On a shared lane that is the car in front; before a merge it is the car nearer to
  the merge point (a "virtual vehicle"), so merging vehicles queue instead of overlapping.
* desired speed ``v_des = min(v0, v_allow)``: the curvature limit ``v <= sqrt(a_lat_max / kappa)``
  braked for comfortably, ``v_allow(s) = min_{s' >= s} sqrt(v_lim(s')^2 + 2 b (s' - s))``;
* IDM (Treiber, Hennecke & Helbing 2000): ``a = a_max [1 - (v / v_des)^4 - (s*(v, dv) / gap)^2]``,
  ``s* = s0 + v T + v dv / (2 sqrt(a_max b))``, gap bumper to bumper, never below 0.2 m; a stopping
  vehicle brakes for a virtual obstacle, waits ``stop_wait`` (1-3 s) and drives on (stop-and-go);
* every ``lc_every`` steps a MOBIL-lite lane change (Kesting, Treiber & Helbing 2007) to a left / right
  neighbour: safe if both new gaps exceed s0 and the new follower brakes less than ``b_safe``; taken if
  ``a_new - a_old + p (a_f_new - a_f_old) > lc_threshold``, or at random (``lc_discretionary``) when
  safe. The lateral move is a smoothstep over the distance driven in ``lc_duration`` at the current
  or desired speed (at least 20 m), so a car that stops mid-change stops moving sideways too;
* vehicles enter at lanes without predecessors (``spawn_rate``) and leave where their route ends,
  except at a dead end (``LaneGraph.dead_end``, real maps), where they stop before the lane's end.

``simulate_traffic_batch`` runs several maps at once (their lane graphs side by side), which is how the
dataset generator gets its throughput; ``synthetic/recording.py`` turns runs into recorded ``Scenario``s.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from goirl_ref.scene.synthetic.config import TrafficConfig
from goirl_ref.scene.synthetic.lane_graph import (B_CURVE, LaneGraph, build_lane_graph, locate, merge_graphs,
                                                  sample_routes)

K_AHEAD = 4        # route lanes searched for a leader (current + 3)
SPAWN_EVERY = 5    # steps between checks for entering vehicles
DEAD_END_MARGIN = 1.0   # m, vehicles stop this far (front bumper) before the end of a dead-end lane


# ------------------------------------------------------------------------------------------ simulation

class TrafficResult(NamedTuple):
    """Ground truth of one run on one map: A vehicles (every one ever on it), T steps."""
    positions: np.ndarray      # (A, T, 2) true positions (lane centre + lane-change offset), 0 when inactive
    headings: np.ndarray       # (A, T)
    velocities: np.ndarray     # (A, T, 2)
    speed: np.ndarray          # (A, T) along the route
    active: np.ndarray         # (A, T) bool, on the map at that step
    lane: np.ndarray           # (A, T) lane index into ``graph`` (-1 when inactive)
    s_lane: np.ndarray         # (A, T) arclength on that lane
    length: np.ndarray         # (A,) vehicle lengths
    is_bus: np.ndarray         # (A,) bool
    graph: LaneGraph


def idm_acceleration(v, v_des, gap, dv, a_max, b_comf, headway, s0):
    """IDM: ``a_max [1 - (v / v_des)^4 - (s* / gap)^2]``, ``s* = s0 + max(0, v T + v dv / (2 sqrt(a b)))``.

    ``gap`` may be inf (free road); the result is clipped to [-9, a_max] m/s^2.
    """
    s_star = s0 + np.maximum(0.0, v * headway + v * dv / (2.0 * np.sqrt(a_max * b_comf)))
    a = a_max * (1.0 - (v / np.maximum(v_des, 0.5)) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)
    return np.maximum(np.minimum(a, a_max), -9.0)


class _Fleet:
    """Per-vehicle state arrays (capacity A; a slot is used once, so a slot is one track)."""

    def __init__(self, graph: LaneGraph, capacity: int, config: TrafficConfig, rng):
        self.g, self.cfg, self.rng, self.n = graph, config, rng, 0
        a = capacity
        self.active = np.zeros(a, dtype=bool)
        self.route = np.full((a, K_AHEAD), -1, dtype=np.int64)    # (A, W) lanes, >= K_AHEAD spare -1 columns
        self.offset = np.full((a, K_AHEAD + 1), np.inf)            # (A, W + 1) where each route lane starts
        self.s, self.v, self.d0 = np.zeros(a), np.zeros(a), np.zeros(a)
        self.lc_x, self.lc_len = np.ones(a), np.full(a, 20.0)     # lane-change progress 0..1 over lc_len m
        self.lc_cool = np.zeros(a)
        self.stop_at, self.stop_wait, self.s_stop = np.full(a, -1), np.zeros(a), np.full(a, np.inf)
        self.stop_steps = set()
        self.length, self.v0, self.is_bus = np.full(a, 4.5), np.full(a, 10.0), np.zeros(a, dtype=bool)
        self.a_max, self.b_comf, self.headway, self.s0 = np.ones(a), np.full(a, 2.0), np.ones(a), np.full(a, 2.0)

    def set_routes(self, idx, start_lane):
        route, offset = sample_routes(self.g, start_lane, self.rng, self.cfg)
        if route.shape[1] + K_AHEAD > self.route.shape[1]:         # widen, keeping K_AHEAD spare columns
            pad = route.shape[1] + K_AHEAD - self.route.shape[1]
            self.route = np.pad(self.route, ((0, 0), (0, pad)), constant_values=-1)
            self.offset = np.pad(self.offset, ((0, 0), (0, pad)), constant_values=np.inf)
        self.route[idx], self.offset[idx] = -1, np.inf
        self.route[idx, :route.shape[1]] = route
        self.offset[idx, :offset.shape[1]] = offset

    def spawn(self, lanes, s_lane, step, n_steps, speed_cap):
        """New vehicles on ``lanes`` at ``s_lane`` (vectorised over the K newcomers)."""
        k = min(len(lanes), len(self.active) - self.n)
        if k <= 0:
            return
        idx = np.arange(self.n, self.n + k)
        self.n += k
        rng, cfg = self.rng, self.cfg
        kind = rng.random(k)
        bus, slow = kind < cfg.bus_share, (kind >= cfg.bus_share) & (kind < cfg.bus_share + cfg.slow_share)
        self.is_bus[idx] = bus
        self.length[idx] = np.where(bus, rng.uniform(11.0, 12.0, k), rng.uniform(4.0, 5.2, k))
        self.v0[idx] = np.where(bus, rng.uniform(5.0, 9.0, k),
                                np.where(slow, rng.uniform(*cfg.slow_v0, k), rng.uniform(*cfg.v0, k)))
        self.a_max[idx], self.b_comf[idx] = rng.uniform(1.0, 2.0, k), rng.uniform(1.5, 2.5, k)
        self.headway[idx], self.s0[idx] = rng.uniform(1.0, 1.8, k), rng.uniform(1.5, 3.0, k)
        stops = rng.random(k) < cfg.stop_share
        self.stop_at[idx] = np.where(stops, step + rng.integers(0, max(n_steps - step, 1), k), -1)
        self.stop_wait[idx] = rng.uniform(*cfg.stop_wait, k) / cfg.dt
        self.stop_steps.update(self.stop_at[idx][stops].tolist())
        self.set_routes(idx, lanes[:k])
        self.s[idx] = s_lane[:k]
        _, _, v_allow = locate(self.g, lanes[:k], s_lane[:k])
        self.v[idx] = np.minimum(np.minimum(self.v0[idx] * rng.uniform(0.7, 1.0, k), v_allow), speed_cap[:k])
        self.active[idx] = True


def _initial_positions(graph: LaneGraph, rng, config: TrafficConfig, density):
    """Vehicles scattered over the non-intersection lanes, at least 12 m apart on a lane; lanes ending in
    a route choice and their predecessors get ``approach_boost`` times the density (per lane, (L,))."""
    lanes = np.flatnonzero(~graph.is_intersection)
    if lanes.size == 0:
        lanes = np.arange(len(graph.ids))
    choice = ((graph.successors >= 0).sum(axis=1) >= 2) & ~graph.is_intersection        # route choice at its end
    approach = choice | (choice[graph.successors] & (graph.successors >= 0)).any(axis=1)
    weight = graph.length[lanes] * np.where(approach[lanes], config.approach_boost, 1.0) * density[lanes]
    n = rng.poisson(weight.sum())
    lane = lanes[np.minimum(np.searchsorted(np.cumsum(weight) / weight.sum(), rng.random(n)), lanes.size - 1)]
    s = rng.random(n) * graph.length[lane]
    order = np.lexsort((s, lane))
    lane, s = lane[order], s[order]
    keep = np.concatenate([[True], (lane[1:] != lane[:-1]) | (np.diff(s) > 12.0)])[:n]
    lane, s = lane[keep], s[keep]
    gap_ahead = np.where(np.append(lane[1:] == lane[:-1], False), np.append(np.diff(s), np.inf), np.inf)
    return lane, s, np.maximum((gap_ahead - 8.0) / 1.5, 0.0)


def _nearest_ahead(sorted_keys, owners, query, valid, bound, side="right"):
    """For each query key (``lane * span + u``): the first sorted entry after it, if below ``bound``
    (the end of the query's lane) and ``valid``. Returns ``(distance key - query (inf if none), owner)``."""
    idx = np.searchsorted(sorted_keys, query, side=side)
    at = np.minimum(idx, len(sorted_keys) - 1)
    hit = valid & (idx < len(sorted_keys)) & (sorted_keys[at] < bound)
    return np.where(hit, sorted_keys[at], np.inf) - np.where(hit, query, 0.0), owners[at]


def _lane_changes(f: _Fleet, g: LaneGraph, lane, s_lane, v_des, acc, span, key) -> None:
    """MOBIL-lite decisions for every candidate vehicle at once; at most one vehicle enters a given lane.

    New leader / follower on the target lane come from all entries of the leader search (``key``: (A, K),
    current and next two lanes), so vehicles about to enter the target lane count as followers.
    """
    cfg = f.cfg
    safe_lane = np.maximum(lane, 0)
    ready = (f.active & (f.lc_cool <= 0) & (f.lc_x >= 1.0) & ((g.left[safe_lane] >= 0) | (g.right[safe_lane] >= 0))
             & ~g.is_intersection[safe_lane] & (s_lane > 3.0) & (g.length[safe_lane] - s_lane > 15.0)
             & ~np.isfinite(f.s_stop))
    c = np.flatnonzero(ready)                                   # C candidates
    if c.size == 0:
        return
    entries = key[:, :3].ravel()
    order = np.argsort(entries)
    sorted_keys, owners = entries[order], order // 3
    rev_keys, rev_order = -sorted_keys[::-1], owners[::-1]
    chance = f.rng.random(c.size) < cfg.lc_discretionary
    best_gain, best_target, best_s = np.full(c.size, -np.inf), np.full(c.size, -1), np.zeros(c.size)
    v, length = f.v[c], f.length[c]
    for side in (g.left, g.right):
        target = side[safe_lane[c]]
        s_target = s_lane[c] * g.length[np.maximum(target, 0)] / g.length[safe_lane[c]]
        q = target * span + s_target
        ok = target >= 0
        d_front, lead = _nearest_ahead(sorted_keys, owners, q, ok, (target + 0.5) * span, side="left")
        d_back, nf = _nearest_ahead(rev_keys, rev_order, -q, ok, (0.5 - target) * span)   # nearest behind
        gap_front = d_front - 0.5 * (length + f.length[lead])
        gap_back = d_back - 0.5 * (length + f.length[nf])
        a_self = idm_acceleration(v, v_des[c], gap_front, v - f.v[lead], f.a_max[c], f.b_comf[c], f.headway[c], f.s0[c])
        has_follower = np.isfinite(gap_back)
        a_follow_new = np.where(has_follower, idm_acceleration(f.v[nf], v_des[nf], gap_back, f.v[nf] - v, f.a_max[nf],
                                                              f.b_comf[nf], f.headway[nf], f.s0[nf]), 0.0)
        a_follow_old = np.where(has_follower, acc[nf], 0.0)
        safe = (target >= 0) & (gap_front > f.s0[c]) & (gap_back > f.s0[c]) & (a_follow_new > -cfg.b_safe)
        gain = a_self - acc[c] + cfg.lc_politeness * (a_follow_new - a_follow_old)
        better = safe & ((gain > cfg.lc_threshold) | chance) & (gain > best_gain)
        best_gain = np.where(better, gain, best_gain)
        best_target, best_s = np.where(better, target, best_target), np.where(better, s_target, best_s)
    pick = np.flatnonzero(best_target >= 0)
    if pick.size == 0:
        return
    _, first = np.unique(best_target[pick], return_index=True)
    pick = pick[np.sort(first)]
    movers, target, s_new = c[pick], best_target[pick], best_s[pick]
    xy, _, _ = locate(g, lane[movers], s_lane[movers])    # on the lane centre: lc_x == 1 => no offset
    f.set_routes(movers, target)
    f.s[movers] = s_new
    point, tangent, _ = locate(g, target, s_new)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    f.d0[movers] = np.sum((xy - point) * normal, axis=1)        # start where the car is, glide to 0
    f.lc_x[movers], f.lc_len[movers] = 0.0, np.maximum(np.maximum(f.v, v_des)[movers] * cfg.lc_duration, 20.0)
    f.lc_cool[movers] = cfg.lc_duration + 2.0


def simulate_traffic(map_data, rng: np.random.Generator, n_steps: int, config: TrafficConfig = TrafficConfig(),
                     graph: LaneGraph | None = None) -> TrafficResult:
    """Run the traffic model for ``n_steps`` steps of ``config.dt`` on one ``MapData`` (synthetic or a
    real Argoverse 2 map; ``graph``: a prebuilt ``build_lane_graph`` of it). See
    ``simulate_traffic_batch``."""
    return simulate_traffic_batch([map_data], rng, n_steps, config, None if graph is None else [graph])[0]


def simulate_traffic_batch(maps: list, rng: np.random.Generator, n_steps: int,
                           config: TrafficConfig = TrafficConfig(), graphs: list | None = None) -> list:
    """Independent runs on several maps at once (lane graphs side by side, no interaction across maps).

    Inputs: ``maps`` list of ``MapData`` (ignored where ``graphs`` holds prebuilt lane graphs), ``rng``
    the only randomness, ``n_steps`` >= 1. Returns one ``TrafficResult`` per map with the true state of
    every vehicle ever on it (rows in spawn order); step 0 is the initial state.

    A step: ``_positions``, ``_leaders``, ``_record_step``, ``_dead_end_stops`` (if any), ``_stop_and_go``,
    ``_desired_speed`` (IDM), ``_lane_changes`` every ``lc_every`` steps, ``_integrate``,
    ``_spawn_entering`` every ``SPAWN_EVERY``.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"simulate_traffic: rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if int(n_steps) < 1:
        raise ValueError(f"simulate_traffic: n_steps must be >= 1, got {n_steps}")
    n_steps, cfg = int(n_steps), config
    graphs = [build_lane_graph(m, cfg) for m in maps] if graphs is None else list(graphs)
    g, lane_off = merge_graphs(graphs)
    map_of_lane = np.repeat(np.arange(len(graphs)), [len(gr.ids) for gr in graphs])
    span = 2.0 * K_AHEAD * g.length.max() + 10.0       # lane key spacing: |u| < (K_AHEAD - 1) max length
    lane0, s0, cap0 = _initial_positions(g, rng, cfg, rng.uniform(*cfg.density, size=len(graphs))[map_of_lane])
    capacity = len(lane0) + int(2 * len(g.sources) * cfg.spawn_rate * n_steps * cfg.dt) + 8
    f = _Fleet(g, capacity, cfg, rng)
    f.spawn(lane0, s0, 0, n_steps, cap0)
    rec = {k: np.zeros((n_steps, capacity)) for k in ("s_lane", "speed", "lateral", "lateral_rate")}
    rec["lane"] = np.full((n_steps, capacity), -1, dtype=np.int64)
    stopping = False
    for t in range(n_steps):
        ahead, u, lane, s_lane = _positions(f)
        key, gap, v_lead, hard_gap = _leaders(f, ahead, u, span)
        if t == 0:               # initial placement checked spacing within lanes only: drop overlaps
            f.active &= ~(gap < 1.0)
            lane, s_lane = np.where(f.active, lane, -1), np.where(f.active, s_lane, 0.0)
        _record_step(rec, t, f, lane, s_lane)
        if t == n_steps - 1:
            break
        if g.dead_end.any():
            gap, v_lead, hard_gap = _dead_end_stops(f, g, ahead, u, gap, v_lead, hard_gap)
        gap, v_lead, stopping = _stop_and_go(f, t, gap, v_lead, stopping)
        v_allow, v_des, acc = _desired_speed(f, g, ahead, u, lane, s_lane, gap, v_lead)
        if t % cfg.lc_every == 0:
            _lane_changes(f, g, lane, s_lane, v_des, acc, span, key)
        _integrate(f, acc, v_allow, hard_gap)
        if t % SPAWN_EVERY == 0:
            _spawn_entering(f, g, rng, t, n_steps, span)
    return _split_runs(f, g, graphs, lane_off, map_of_lane, rec)


def _positions(f: _Fleet) -> tuple:
    """``ahead`` (A, K) current and next route lanes (-1: none), ``u`` (A, K) positions relative to their
    starts, ``lane`` / ``s_lane`` (A,); vehicles beyond their route's last lane leave (``f.active``)."""
    ar, cols = np.arange(len(f.active)), np.arange(K_AHEAD)
    r = np.argmax(f.offset[:, 1:] > f.s[:, None], axis=1)            # offsets end in inf
    ahead = f.route[ar[:, None], r[:, None] + cols]                   # A, K lane indices
    f.active &= ahead[:, 0] >= 0                 # beyond the route's last lane: left the map
    ahead[~f.active] = -1
    u = f.s[:, None] - f.offset[ar[:, None], r[:, None] + cols]       # A, K position relative to lane starts
    lane = ahead[:, 0]
    s_lane = np.where(f.active, u[:, 0], 0.0)
    return ahead, u, lane, s_lane


def _leaders(f: _Fleet, ahead, u, span: float) -> tuple:
    """The nearest vehicle ahead on a's next K lanes, either on that lane now ("real") or about to enter
    it within its next two lanes ("virtual", counted within ``merge_distance``).

    Returns ``(key (A, K) lane keys, gap (A,) to the leader (inf beyond lookahead), v_lead (A,),
    hard_gap (A,))``; the hard gap counts real leaders and virtual ones in the last 5 m before the merge
    (a yield line).
    """
    cfg, ar = f.cfg, np.arange(len(f.active))
    key = np.where(ahead >= 0, ahead * span + u, np.inf)              # A, K; entries = queries
    bound, to_start = (ahead + 0.5) * span, -u                        # A, K: end of key range; way to lane
    real_order = np.argsort(key[:, 0])
    d_real, own_real = _nearest_ahead(key[real_order, 0], real_order, key, ahead >= 0, bound)
    virtual = key[:, 1:3].ravel()
    virtual_order = np.argsort(virtual)
    d_virtual, own_virtual = _nearest_ahead(virtual[virtual_order], virtual_order // 2, key,
                                            (ahead >= 0) & (to_start < cfg.merge_distance), bound)
    # (a's own entries equal its query keys and are skipped: side="right")
    is_real = d_real <= d_virtual
    dist = np.where(is_real, d_real, d_virtual)
    k_best = np.argmin(dist, axis=1)
    lead = np.where(is_real, own_real, own_virtual)[ar, k_best]
    gap = dist[ar, k_best] - 0.5 * (f.length + f.length[lead])
    gap[gap > cfg.lookahead] = np.inf
    v_lead = f.v[lead]
    d_yield = np.where(to_start < 5.0, d_virtual, np.inf)
    hard = np.minimum(d_real, d_yield)
    k_hard = np.argmin(hard, axis=1)
    hard_lead = np.where(d_real <= d_yield, own_real, own_virtual)[ar, k_hard]
    hard_gap = hard[ar, k_hard] - 0.5 * (f.length + f.length[hard_lead])
    return key, gap, v_lead, hard_gap


def _dead_end_stops(f: _Fleet, g: LaneGraph, ahead, u, gap, v_lead, hard_gap) -> tuple:
    """A standing obstacle ``DEAD_END_MARGIN`` before the end of a dead-end lane (``g.dead_end``) among
    a's next K route lanes: the nearer of it and the leader is followed, and it bounds the hard gap, so
    vehicles queue and stop there instead of leaving the map. Returns ``(gap, v_lead, hard_gap)``."""
    lanes = np.maximum(ahead, 0)
    dead = (ahead >= 0) & g.dead_end[lanes]
    to_end = np.where(dead, g.length[lanes] - u, np.inf).min(axis=1) - 0.5 * f.length - DEAD_END_MARGIN
    closer = to_end < gap
    return np.where(closer, to_end, gap), np.where(closer, 0.0, v_lead), np.minimum(hard_gap, to_end)


def _record_step(rec: dict, t: int, f: _Fleet, lane, s_lane) -> None:
    """Row ``t`` of the record: lane, arclength, speed and the lane-change offset (a smoothstep from d0 to 0)."""
    x = f.lc_x
    rec["lateral"][t] = f.d0 * (1.0 - x * x * (3.0 - 2.0 * x))             # smoothstep from d0 to 0
    rec["lateral_rate"][t] = -f.d0 * 6.0 * x * (1.0 - x) * f.v / f.lc_len
    rec["lane"][t], rec["s_lane"][t], rec["speed"][t] = lane, s_lane, f.v


def _stop_and_go(f: _Fleet, t: int, gap, v_lead, stopping: bool) -> tuple:
    """A virtual obstacle (leader at speed 0) ahead of vehicles whose stop time came, gone once they waited
    ``stop_wait``."""
    if t in f.stop_steps:
        trigger = f.active & (f.stop_at == t)
        f.s_stop = np.where(trigger, f.s + f.v ** 2 / (2 * f.b_comf) + 3.0, f.s_stop)
        stopping = True
    if stopping:
        gap_stop = f.s_stop - f.s - 0.5 * f.length
        at_stop = gap_stop < gap
        gap, v_lead = np.where(at_stop, gap_stop, gap), np.where(at_stop, 0.0, v_lead)
        waiting = np.isfinite(f.s_stop) & (f.v < 0.3) & (gap_stop < 5.0)
        f.stop_wait -= waiting
        f.s_stop[waiting & (f.stop_wait <= 0)] = np.inf
        stopping = bool(np.isfinite(f.s_stop).any())
    return gap, v_lead, stopping


def _desired_speed(f: _Fleet, g: LaneGraph, ahead, u, lane, s_lane, gap, v_lead) -> tuple:
    """``(v_allow, v_des, IDM acc)``: own wish, curves on this lane and at the entries of the next two."""
    safe_lane = np.maximum(lane, 0)
    k = np.minimum((s_lane / g.step[safe_lane]).astype(np.int64), g.n_points[safe_lane] - 2)
    v_entry = g.v_allow[g.first]
    v_next = np.where(ahead[:, 1:3] >= 0, np.sqrt(v_entry[ahead[:, 1:3]] ** 2
                                                   + 2.0 * B_CURVE * np.maximum(-u[:, 1:3], 0.0)), np.inf)
    v_allow = np.minimum(g.v_allow[g.first[safe_lane] + k + 1], np.minimum(v_next[:, 0], v_next[:, 1]))
    v_des = np.minimum(f.v0, v_allow)
    acc = idm_acceleration(f.v, v_des, gap, f.v - v_lead, f.a_max, f.b_comf, f.headway, f.s0)
    return v_allow, v_des, acc


def _integrate(f: _Fleet, acc, v_allow, hard_gap) -> None:
    """Ballistic update; never closer than 0.2 m to the leader, never faster than the curve allows."""
    dt = f.cfg.dt
    v_new = np.minimum(np.maximum(f.v + acc * dt, 0.0), v_allow)
    ds_free = 0.5 * (f.v + v_new) * dt
    ds = np.minimum(ds_free, np.maximum(hard_gap - 0.2, 0.0))
    clamped = np.minimum(v_new, np.maximum(2.0 * ds / dt - f.v, 0.0))    # consistent with ds
    f.v = np.where(ds < ds_free, clamped, v_new) * f.active
    f.s = f.s + ds * f.active
    f.lc_x = np.minimum(f.lc_x + ds / f.lc_len, 1.0)
    f.lc_cool -= dt


def _spawn_entering(f: _Fleet, g: LaneGraph, rng, t: int, n_steps: int, span: float) -> None:
    """Vehicles entering at lanes without predecessors (chance ``spawn_rate dt SPAWN_EVERY``) if clear."""
    cfg, ar = f.cfg, np.arange(len(f.active))
    draw = rng.random(len(g.sources)) < cfg.spawn_rate * cfg.dt * SPAWN_EVERY
    if not np.any(draw):
        return
    src = g.sources[draw]
    r = np.argmax(f.offset[:, 1:] > f.s[:, None], axis=1)                  # after this step's moves
    now = np.where(f.active, f.route[ar, r], -1)
    occupied = np.sort(np.where(now >= 0, now * span + f.s - f.offset[ar, r], np.inf))
    first_s, _ = _nearest_ahead(occupied, ar, src * span - 1e-9, True, (src + 0.5) * span)
    clear = first_s > 15.0
    f.spawn(src[clear], np.zeros(clear.sum()), t + 1, n_steps, np.maximum((first_s[clear] - 10.0) / 1.5, 0.0))


def _split_runs(f: _Fleet, g: LaneGraph, graphs: list, lane_off, map_of_lane, rec: dict) -> list:
    """Positions, headings, velocities of all steps at once (lane point + lane-change offset), per map."""
    n = f.n
    lane, s_lane = rec["lane"][:, :n].T, rec["s_lane"][:, :n].T                     # A, T
    active = lane >= 0
    point, tangent, _ = locate(g, np.maximum(lane, 0).ravel(), s_lane.ravel())
    lateral, lateral_rate = rec["lateral"][:, :n].T.ravel(), rec["lateral_rate"][:, :n].T.ravel()
    speed = rec["speed"][:, :n].T
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    shape = lane.shape
    positions = (point + lateral[:, None] * normal).reshape(shape + (2,))
    velocities = (speed.ravel()[:, None] * tangent + lateral_rate[:, None] * normal).reshape(shape + (2,))
    headings = (np.arctan2(tangent[:, 1], tangent[:, 0])
                + np.arctan2(lateral_rate, np.maximum(speed.ravel(), 0.5))).reshape(shape)
    first_lane = lane[np.arange(n), np.argmax(active, axis=1)]
    vehicle_map = map_of_lane[np.maximum(first_lane, 0)]
    out = []
    for b, graph in enumerate(graphs):                  # loop over the runs of the batch
        rows = np.flatnonzero((vehicle_map == b) & active.any(axis=1))
        act = active[rows]
        out.append(TrafficResult(
            positions=np.where(act[..., None], positions[rows], 0.0), headings=np.where(act, headings[rows], 0.0),
            velocities=np.where(act[..., None], velocities[rows], 0.0), speed=np.where(act, speed[rows], 0.0),
            active=act, lane=np.where(act, lane[rows] - lane_off[b], -1), s_lane=np.where(act, s_lane[rows], 0.0),
            length=f.length[rows].copy(), is_bus=f.is_bus[rows].copy(), graph=graph))
    return out
