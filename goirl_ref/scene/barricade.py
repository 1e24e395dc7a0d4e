"""Barricades for the drivable-area-change experiment (paper Fig. 1 and 5, App. C.1).

The paper turns a previously free region of a scene into an undrivable one at test time and asks
whether the predictor adapts. Here the region is chosen from the scene itself: the junction *arm*
that the focal agent's ground truth drives into. ``arm_barricade`` returns a corridor over the
later part of the ground-truth path through the junction; ``scenario.block(scene, polygon)`` then
marks it undrivable, and preprocessing drops the drivable-area nodes inside it.

``mass_entering(pred, prob, polygon)`` is the experiment's measure: the probability mass of the
predicted trajectories that have at least one point inside the region.
"""
from __future__ import annotations

import numpy as np
from matplotlib.path import Path
from scipy.spatial import cKDTree

from goirl_ref.scene.scenario import Scenario


def _lane_points(scenario: Scenario):
    lanes = list(scenario.map.lanes.values())
    if not lanes:
        return None, None
    points = np.concatenate([lane.centerline for lane in lanes])
    flags = np.concatenate([np.full(len(lane.centerline), bool(lane.is_intersection)) for lane in lanes])
    return points, flags


def arm_barricade(scenario: Scenario, half_width: float = 3.0, start_fraction: float = 0.5,
                  extend: float = 4.0):
    """A corridor polygon over the junction arm the focal's ground truth drives into, or None.

    The ground-truth future must touch the junction (some of its points are nearest to intersection
    lanes), otherwise the scene has no arm to block and the answer is None. The corridor follows the
    ground truth from the later of (where it enters the junction, ``start_fraction`` of its length)
    to its end, extended ``extend`` metres straight on, ``half_width`` metres to each side (about
    one lane): it blocks the manoeuvre that was taken while leaving the alternatives (which have
    diverged from it by then) drivable. With a 3-s horizon the future often ends inside a large
    junction, so the corridor, not the road beyond the junction exit, is what is blocked.

    Returns a (P, 2) polygon in the scenario's world frame, or None.
    """
    points, flags = _lane_points(scenario)
    if points is None:
        return None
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
    inside = Path(np.asarray(polygon, dtype=np.float64)).contains_points(pred.reshape(-1, 2))
    enters = inside.reshape(pred.shape[:3]).any(axis=2)                    # N,K
    mass = (prob * enters).sum(axis=1) / prob.sum(axis=1)
    return float(mass[0]) if single else mass
