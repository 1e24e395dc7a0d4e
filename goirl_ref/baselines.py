"""Training-free baselines on the same data and metrics as GoIRL: constant velocity (fixed or fitted
speed x yaw-rate grid), nearest neighbour and lane routes (the behaviour-cloning baselines are in
``goirl_ref.bc``).

Constant velocity and nearest neighbour work in the agent-centric frame of ``scene.preprocess``
(present position at the origin, heading along +x) on the focal agent's history ``(N, T_obs, 2)``
with its validity ``(N, T_obs)``, and return ``(pred (N, K, t_f, 2), prob (N, K))`` for
``metrics.forecasting_metrics``. Lane routes (``lane_route_multimodal``) is the simplest map-aware
rule: it drives the lane graph's routes from the agent at the observed speed, so it reads the raw
``Scenario``s beside the preprocessed scenes and returns the same shapes in the same frame.
"""
from __future__ import annotations

import numpy as np
from matplotlib.path import Path
from sklearn.neighbors import NearestNeighbors

from goirl_ref.scene.barricade import lane_routes, project_on_polyline, start_lanes

DT = 0.1  # seconds between steps (10 Hz, Argoverse)


def _check_history(history, valid):
    history = np.asarray(history, dtype=np.float64)
    if history.ndim != 3 or history.shape[-1] != 2 or history.shape[1] < 2:
        raise ValueError(f"baselines: history must be (N, T_obs >= 2, 2), got {history.shape}")
    valid = np.ones(history.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    if valid.shape != history.shape[:2]:
        raise ValueError(f"baselines: valid must be {history.shape[:2]}, got {valid.shape}")
    if not np.all(valid[:, -1]):
        raise ValueError("baselines: the present step (last history step) must be valid for every agent")
    if not np.all(np.isfinite(history[valid])):
        raise ValueError("baselines: history holds NaN or inf at valid steps")
    return history, valid


def last_velocity(history, valid=None, window: int = 5):
    """Mean velocity (m/s) over the last ``window`` valid steps: (N, 2); zero if only one valid step.

    Uses the displacement between the present and the earliest valid step within the window."""
    history, valid = _check_history(history, valid)
    n, t_obs, _ = history.shape
    window = min(window, t_obs - 1)
    steps = np.arange(t_obs - 1 - window, t_obs - 1)                  # candidate earlier steps
    ok = valid[:, steps]                                             # N,window
    first = np.where(ok.any(axis=1), steps[np.argmax(ok, axis=1)], t_obs - 1)
    span = (t_obs - 1 - first) * DT
    disp = history[:, -1] - history[np.arange(n), first]
    vel = np.zeros((n, 2))
    moving = span > 0
    vel[moving] = disp[moving] / span[moving, None]
    return vel


def constant_velocity(history, t_f: int, valid=None):
    """K = 1: extrapolate the last observed velocity. Returns (pred (N, 1, t_f, 2), prob (N, 1))."""
    history, valid = _check_history(history, valid)
    vel = last_velocity(history, valid)
    t = DT * np.arange(1, t_f + 1)
    pred = history[:, -1, None, :] + t[None, :, None] * vel[:, None, :]
    return pred[:, None], np.ones((history.shape[0], 1))


def constant_velocity_multimodal(history, t_f: int, valid=None,
                                 speed_factors=(1.0, 0.75, 1.25, 1.0, 1.0, 0.5),
                                 yaw_rates=(0.0, 0.0, 0.0, 0.25, -0.25, 0.0)):
    """K modes by varying the speed (factor) and the yaw rate (rad/s) of a constant-turn-rate model.

    Mode j moves with speed ``factor_j * |v|`` and turns at ``yaw_rate_j`` starting from the current
    heading of ``v``; mode 0 is plain constant velocity and gets the highest probability.
    """
    history, valid = _check_history(history, valid)
    vel = last_velocity(history, valid)
    speed = np.linalg.norm(vel, axis=1)                               # N
    heading = np.arctan2(vel[:, 1], vel[:, 0])                        # N
    factors = np.asarray(speed_factors, dtype=np.float64)             # K
    rates = np.asarray(yaw_rates, dtype=np.float64)                   # K
    if factors.shape != rates.shape:
        raise ValueError("constant_velocity_multimodal: speed_factors and yaw_rates differ in length")
    t = DT * np.arange(1, t_f + 1)                                    # t_f
    yaw = heading[:, None, None] + rates[None, :, None] * t[None, None, :]          # N,K,t_f
    step = (factors[None, :, None] * speed[:, None, None]) * DT                      # N,K,1
    xy = np.cumsum(step[..., None] * np.stack([np.cos(yaw), np.sin(yaw)], -1), axis=2)  # N,K,t_f,2
    pred = history[:, None, None, -1, :] + xy
    prob = np.tile(np.where(np.arange(len(factors)) == 0, 2.0, 1.0), (history.shape[0], 1))
    return pred, prob / prob.sum(axis=1, keepdims=True)


class NearestNeighbour:
    """Retrieve the futures of the training scenes whose focal history is closest.

    Feature: the history positions of the last ``n_steps`` steps (agent frame, invalid steps filled by
    constant-velocity back-extrapolation) flattened; Euclidean distance. The ``k`` nearest training
    futures are the modes, with probabilities proportional to ``1 / (distance + 0.1)``.
    """

    def __init__(self, n_steps: int = 10):
        self.n_steps = n_steps

    def _features(self, history, valid):
        history, valid = _check_history(history, valid)
        vel = last_velocity(history, valid)
        t_obs = history.shape[1]
        back = history[:, -1:, :] - DT * (t_obs - 1 - np.arange(t_obs))[None, :, None] * vel[:, None, :]
        filled = np.where(valid[..., None], history, back)
        return filled[:, -self.n_steps:].reshape(len(filled), -1)

    def fit(self, history, future, valid=None):
        future = np.asarray(future, dtype=np.float64)
        if future.ndim != 3 or future.shape[0] != np.asarray(history).shape[0]:
            raise ValueError(f"NearestNeighbour.fit: future must be (N, t_f, 2), got {future.shape}")
        self.futures_ = future
        self.index_ = NearestNeighbors().fit(self._features(history, valid))
        return self

    def predict(self, history, t_f: int, k: int = 6, valid=None):
        if self.futures_.shape[1] < t_f:
            raise ValueError(f"NearestNeighbour: training futures have {self.futures_.shape[1]} < {t_f} steps")
        k = min(k, len(self.futures_))
        dist, idx = self.index_.kneighbors(self._features(history, valid), n_neighbors=k)
        pred = self.futures_[idx, :t_f]                                # N,k,t_f,2
        weight = 1.0 / (dist + 0.1)
        return pred, weight / weight.sum(axis=1, keepdims=True)


class FittedConstantVelocity:
    """CV-6 whose K (speed factor, yaw rate) pairs and probabilities are fitted on training futures.

    Candidates: every pair of ``speed_factors`` x ``yaw_rates`` (rad/s), each a mode of
    ``constant_velocity_multimodal``. Fit, greedy forward selection: the next mode is the candidate
    that most lowers the mean minFDE (final-step error of the best chosen mode) over the training
    focal futures, ties to the first candidate in grid order, until K are chosen. Probabilities: how
    often each chosen mode is the best of the K on the training futures, plus one (Laplace
    smoothing), normalised. ``fit`` sets ``speed_factors_``, ``yaw_rates_`` (K,) and ``prob_`` (K,).
    """

    def __init__(self, k: int = 6, speed_factors=(0.25, 0.5, 0.75, 1.0, 1.25, 1.5),
                 yaw_rates=tuple(np.round(np.linspace(-0.6, 0.6, 13), 2))):
        self.k = k
        self.grid = np.array([(f, w) for f in speed_factors for w in yaw_rates], dtype=np.float64)   # C,2
        if not 1 <= k <= len(self.grid):
            raise ValueError(f"FittedConstantVelocity: k must be in 1..{len(self.grid)} (grid size), got {k}")

    def fit(self, history, future, valid=None, chunk: int = 256):
        """Choose the modes on training histories (N, T_obs, 2) and futures (N, t_f, 2); returns self."""
        history, valid = _check_history(history, valid)
        future = np.asarray(future, dtype=np.float64)
        if future.ndim != 3 or future.shape[0] != history.shape[0] or future.shape[2] != 2 or future.shape[1] < 1:
            raise ValueError(f"FittedConstantVelocity.fit: future must be ({history.shape[0]}, t_f, 2), "
                             f"got {future.shape}")
        if not np.all(np.isfinite(future)):
            raise ValueError("FittedConstantVelocity.fit: future holds NaN or inf")
        t_f = future.shape[1]
        fde = np.concatenate([                                                     # N,C final-step errors
            np.linalg.norm(constant_velocity_multimodal(history[i:i + chunk], t_f, valid[i:i + chunk],
                                                        self.grid[:, 0], self.grid[:, 1])[0][:, :, -1]
                           - future[i:i + chunk, None, -1], axis=-1)
            for i in range(0, len(history), chunk)])
        chosen, best = [], np.full(len(fde), np.inf)
        for _ in range(self.k):
            score = np.minimum(best[:, None], fde).mean(axis=0)                    # C: mean minFDE with c added
            score[chosen] = np.inf
            chosen.append(int(np.argmin(score)))
            best = np.minimum(best, fde[:, chosen[-1]])
        wins = np.bincount(np.argmin(fde[:, chosen], axis=1), minlength=self.k) + 1.0
        self.speed_factors_, self.yaw_rates_ = self.grid[chosen, 0], self.grid[chosen, 1]
        self.prob_ = wins / wins.sum()
        return self

    def predict(self, history, t_f: int, valid=None):
        """(pred (N, K, t_f, 2), prob (N, K)) with the fitted modes and probabilities."""
        if not hasattr(self, "prob_"):
            raise ValueError("FittedConstantVelocity.predict: call fit first")
        pred, _ = constant_velocity_multimodal(history, t_f, valid, self.speed_factors_, self.yaw_rates_)
        return pred, np.tile(self.prob_, (len(pred), 1))


# ------------------------------------------------------------------------------------ lane routes

ROUTE_SPEED_FACTORS = (1.0, 0.75, 1.25, 0.5, 1.5, 0.25)   # in the order modes are handed out
STATIONARY_SPEED = 0.5     # m/s: below it every mode is the present position
MERGE_LENGTH = 10.0        # metres travelled over which the agent's offset from the centerline fades out
SAME_ROUTE = 1.0           # metres: routes whose speed-1.0 modes stay this close are one route


def _along(points, arclength, s):
    """Positions at arc lengths ``s`` (...,) on a polyline (P, 2), straight on along the last segment
    past its end: (..., 2)."""
    xy = np.stack([np.interp(s, arclength, points[:, 0]), np.interp(s, arclength, points[:, 1])], axis=-1)
    step = points[-1] - points[-2]
    unit = step / max(np.hypot(*step), 1e-9)
    return xy + np.maximum(np.asarray(s) - arclength[-1], 0.0)[..., None] * unit


def _project(points, arclength, xy):
    """(arc length, foot point (2,)) of the point of the polyline nearest to ``xy``."""
    i, t, _ = project_on_polyline(points, xy)
    return arclength[i] + t * (arclength[i + 1] - arclength[i]), points[i] + t * (points[i + 1] - points[i])


def _inside_any(polygons, points):
    inside = np.zeros(len(points), bool)
    for polygon in polygons:
        inside |= Path(polygon).contains_points(points)
    return inside


def _drivable(scenario, points):
    """(P,) bool: inside a drivable-area polygon of the map and inside no blocked region."""
    return _inside_any(scenario.map.drivable_areas, points) & ~_inside_any(scenario.blocked_regions, points)


def _route_modes(scenario, speed, t_f, k, speed_factors):
    """World-frame modes of one moving focal agent on its lane routes: (pred (K, t_f, 2), prob (K,)),
    or None when no lane is near it. The rule is ``lane_route_multimodal``'s docstring."""
    starts = start_lanes(scenario)
    if not starts:
        return None
    xy = scenario.positions[scenario.focal_index, scenario.n_observed - 1]
    reach = max(speed_factors) * speed * t_f * DT
    t = DT * np.arange(1, t_f + 1)
    tracks, drivable = [], []                                         # per route: speed-1.0 positions, ...
    # routes run 30 m past the reach, so the cut (at a vertex) lies beyond every mode
    for route in lane_routes(scenario, reach + 30.0, starts=starts):
        s0, foot = _project(route.points, route.arclength, xy)
        centre = _along(route.points, route.arclength, np.arange(s0, min(s0 + reach, route.arclength[-1]) + 1e-9, 0.5))
        drivable.append(bool(_drivable(scenario, centre).all()))
        tracks.append((route, s0, xy - foot))
    if any(drivable):                                                 # drop routes leaving the drivable area
        tracks = [r for r, ok in zip(tracks, drivable) if ok]

    def positions(track, factor):                                     # t_f,2
        route, s0, offset = track
        travelled = factor * speed * t
        fade = np.maximum(0.0, 1.0 - travelled / MERGE_LENGTH)[:, None]
        return _along(route.points, route.arclength, s0 + travelled) + fade * offset

    unique, mains = [], []                                            # distinct routes and their speed-1.0 modes
    for track in tracks:
        main = positions(track, 1.0)
        if all(np.max(np.hypot(*(main - m).T)) >= SAME_ROUTE for m in mains):
            unique.append(track)
            mains.append(main)
    order = [0]                                                       # farthest-point order of the endpoints
    while len(order) < len(unique):
        gap = np.min([np.hypot(*(np.array([m[-1] for m in mains]) - mains[j][-1]).T) for j in order], axis=0)
        gap[order] = -np.inf
        order.append(int(np.argmax(gap)))
    routes = [unique[j] for j in order[:k]]
    modes = [(r, f) for f in range(len(speed_factors)) for r in range(len(routes))][:k]
    pred = np.stack([positions(routes[r], speed_factors[f]) for r, f in modes])
    weight = np.array([2.0 if f == 0 else 1.0 for _, f in modes])
    route_of = np.array([r for r, _ in modes])
    per_route = np.bincount(route_of, weights=weight)
    return pred, weight / per_route[route_of] / len(routes)


def lane_route_multimodal(scenarios, scenes, t_f: int, k: int = 6, speed_factors=ROUTE_SPEED_FACTORS):
    """The map's own geometry as a predictor: K modes driven along the lane routes of the focal agent.

    Routes: ``scene.barricade.lane_routes`` from every lane the agent may be on
    (``scene.barricade.start_lanes``: aligned with its heading, centerline within about a lane
    half-width); routes whose centerline (sampled every 0.5 m, out to the reach of the fastest speed
    variant or the route's end) leaves the drivable area (outside every drivable-area polygon or
    inside a blocked region) are dropped when another route stays drivable; routes whose speed-1.0
    modes stay within ``SAME_ROUTE`` m of an earlier route's are merged into it. Order: the first
    route of the nearest start lane, then farthest-point order of the speed-1.0 endpoints.
    Motion: speed ``|last_velocity|`` of the observed history times a speed factor, at constant speed
    by arc length along the route's centerline from the agent's projection on it, straight on along
    the last segment past the route's end. The agent's offset from the centerline (present position
    minus its projection) is added and fades linearly to zero over the first ``MERGE_LENGTH`` m
    travelled, so every mode starts at the present position and then drives the centerline.
    Allocation of exactly K modes: with R >= K routes, the first K at factor 1.0; otherwise every
    route at ``speed_factors[0]`` (1.0), then every route at ``speed_factors[1]``, ... until K.
    Probabilities: uniform over the routes used; within a route, the factor-1.0 mode weighs 2 and
    each other speed 1. A stationary agent (speed < ``STATIONARY_SPEED``) gets K modes at its present
    position, probability 1/K each; an agent with no lane near it gets ``constant_velocity_multimodal``
    (its first K of 6 modes, renormalised; hence K <= 6).

    Inputs: ``scenarios`` the raw ``Scenario``s and ``scenes`` their ``SceneInputs`` (same order).
    Returns (pred (N, K, t_f, 2) in each scene's agent frame, prob (N, K))."""
    scenarios, scenes = list(scenarios), list(scenes)
    if len(scenarios) != len(scenes) or not scenes:
        raise ValueError(f"lane_route_multimodal: need one scenario per scene, got {len(scenarios)} and {len(scenes)}")
    if not (isinstance(t_f, (int, np.integer)) and t_f >= 1 and isinstance(k, (int, np.integer)) and 1 <= k <= 6):
        raise ValueError(f"lane_route_multimodal: t_f must be an int >= 1 and k an int in 1..6, got {t_f!r}, {k!r}")
    if len(speed_factors) < k or speed_factors[0] != 1.0 or min(speed_factors) <= 0:
        raise ValueError(f"lane_route_multimodal: speed_factors must be >= {k} positive factors starting "
                         f"with 1.0, got {speed_factors}")
    for scenario, scene in zip(scenarios, scenes):
        present = scenario.positions[scenario.focal_index, scenario.n_observed - 1]
        if scenario.scenario_id != scene.scenario_id or not np.allclose(present, scene.origin):
            raise ValueError(f"lane_route_multimodal: scenario {scenario.scenario_id} does not match scene "
                             f"{scene.scenario_id} (ids or focal positions differ)")
    history = np.stack([s.agent_history[0] for s in scenes])
    valid = np.stack([s.agent_history_valid[0] for s in scenes])
    speed = np.linalg.norm(last_velocity(history, valid), axis=1)
    pred, prob = np.zeros((len(scenes), k, t_f, 2)), np.full((len(scenes), k), 1.0 / k)
    for i, (scenario, scene) in enumerate(zip(scenarios, scenes)):
        if speed[i] < STATIONARY_SPEED:
            continue                                                  # the agent frame's origin is the agent
        modes = _route_modes(scenario, speed[i], t_f, k, speed_factors)
        if modes is None:
            cv, cv_prob = constant_velocity_multimodal(history[i:i + 1], t_f, valid[i:i + 1])
            pred[i], prob[i] = cv[0, :k], cv_prob[0, :k] / cv_prob[0, :k].sum()
        else:
            pred[i], prob[i] = scene.to_agent_frame(modes[0]), modes[1]
    return pred, prob



# ------------------------------------------------------------------------ GoIRL's modes on the lanes

SNAP_MAX_OFFSET = 3.0      # metres: a mode farther than this (mean distance) from every route is left as it is


def _project_many(points, arclength, xy):
    """Arc lengths (M,) and foot points (M, 2) of the points ``xy`` (M, 2) on a polyline (P, 2)."""
    a, ab = points[:-1], np.diff(points, axis=0)                                       # S,2
    rel = xy[:, None, :] - a[None]                                                      # M,S,2
    t = np.clip(np.einsum("msj,sj->ms", rel, ab) / np.maximum(np.einsum("sj,sj->s", ab, ab), 1e-12), 0.0, 1.0)
    foot = a[None] + t[..., None] * ab[None]                                            # M,S,2
    i = np.argmin(np.linalg.norm(foot - xy[:, None], axis=-1), axis=1)                  # M
    m = np.arange(len(xy))
    s = arclength[i] + t[m, i] * (arclength[i + 1] - arclength[i])
    return s, foot[m, i]


def snap_to_lane_routes(pred, scenarios, scenes, max_offset: float = SNAP_MAX_OFFSET):
    """Move each predicted mode onto the centerline of its nearest lane route, keeping its speed profile.

    For every mode (agent frame, (T, 2)) and every route of ``lane_route_multimodal``'s enumeration
    (``start_lanes`` + ``lane_routes``), the mode's points are projected on the route's centerline; the
    route with the smallest mean point-to-centerline distance is the mode's route. Each point is then
    replaced by the centerline point at its own arc length (so the mode keeps how far it travels at every
    step: only its lateral position changes), with the agent's present offset from that centerline fading
    out over the first ``MERGE_LENGTH`` m as in the lane-route rule. A mode whose nearest route is farther
    than ``max_offset`` m on average, and every mode of an agent with no lane near it, stays as it is.
    Probabilities are not touched.

    A diagnostic of where a predictor's error lies (along the road or across it), and the map prior the
    lane-route rule has built in. Inputs: ``pred`` (N, K, T, 2) in each scene's agent frame, the raw
    ``Scenario``s and their ``SceneInputs`` (same order). Returns a new (N, K, T, 2) array."""
    pred = np.asarray(pred, dtype=np.float64)
    scenarios, scenes = list(scenarios), list(scenes)
    if pred.ndim != 4 or pred.shape[-1] != 2 or len(pred) != len(scenes) or len(scenarios) != len(scenes):
        raise ValueError(f"snap_to_lane_routes: pred must be (N, K, T, 2) with one scenario and scene per row, got "
                         f"{pred.shape}, {len(scenarios)} scenarios, {len(scenes)} scenes")
    if not np.all(np.isfinite(pred)):
        raise ValueError("snap_to_lane_routes: pred holds NaN or inf")
    out = pred.copy()
    for i, (scenario, scene) in enumerate(zip(scenarios, scenes)):
        starts = start_lanes(scenario)
        if not starts:
            continue
        world = scene.to_world_frame(pred[i])                                           # K,T,2
        reach = float(np.max(np.linalg.norm(world - scene.origin, axis=-1)))
        xy0 = scenario.positions[scenario.focal_index, scenario.n_observed - 1]
        candidates = []
        for route in lane_routes(scenario, reach + 30.0, starts=starts):
            s0, foot0 = _project(route.points, route.arclength, xy0)
            s, foot = _project_many(route.points, route.arclength, world.reshape(-1, 2))
            dist = np.linalg.norm(world.reshape(-1, 2) - foot, axis=1).reshape(world.shape[:2]).mean(axis=1)
            candidates.append((dist, route, s.reshape(world.shape[:2]), s0, xy0 - foot0))
        if not candidates:
            continue
        dists = np.stack([c[0] for c in candidates])                                    # R,K
        for k, r in enumerate(np.argmin(dists, axis=0)):
            if dists[r, k] > max_offset:
                continue
            _, route, s, s0, offset = candidates[r]
            fade = np.maximum(0.0, 1.0 - np.maximum(s[k] - s0, 0.0) / MERGE_LENGTH)[:, None]
            out[i, k] = scene.to_agent_frame(_along(route.points, route.arclength, s[k]) + fade * offset)
    return out
