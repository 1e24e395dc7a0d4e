"""Barricades for the drivable-area-change experiment (paper Fig. 1 and 5, App. C.1).

The paper turns a previously free region of a scene into an undrivable one at test time and asks
whether the predictor adapts. Here the region is chosen from the scene itself: the junction *arm*
that the focal agent's ground truth drives into. ``arm_barricade`` finds where the ground-truth
future leaves the junction (its points stop being nearest to intersection lanes) and returns a
rectangle across the road just beyond that exit; ``scenario.block(scene, polygon)`` then marks it
undrivable, and preprocessing drops the drivable-area nodes inside it.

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


def arm_barricade(scenario: Scenario, length: float = 10.0, half_width: float = 7.0,
                  min_after_exit: float = 5.0):
    """The (4, 2) rectangle blocking the junction arm the focal's ground truth enters, or None.

    Inputs: ``length`` along the arm (metres, starting 1 m before the exit point), ``half_width``
    across it (covers up to two lanes per direction), ``min_after_exit``: the ground truth must go
    on for at least this far past the exit, otherwise the scene has no arm to block (None).
    Returns the polygon in the scenario's world frame, or None when the ground truth never passes
    from an intersection lane onto a non-intersection lane.
    """
    points, flags = _lane_points(scenario)
    if points is None:
        return None
    f, t0 = scenario.focal_index, scenario.n_observed
    valid = scenario.valid[f, t0:]
    future = scenario.positions[f, t0:][valid]
    if len(future) < 3:
        return None
    _, nearest = cKDTree(points).query(future)
    on_junction = flags[nearest]
    entered = np.flatnonzero(on_junction)
    if entered.size == 0:
        return None
    after = np.flatnonzero(~on_junction[entered[0]:]) + entered[0]
    if after.size == 0:
        return None
    exit_idx = after[0]
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(future[exit_idx:], axis=0), axis=1))])
    if travelled[-1] < min_after_exit:
        return None
    ahead = exit_idx + int(np.searchsorted(travelled, min(3.0, travelled[-1])))
    direction = future[min(ahead, len(future) - 1)] - future[max(exit_idx - 1, 0)]
    norm = np.hypot(*direction)
    if norm < 1e-6:
        return None
    d = direction / norm
    n = np.array([-d[1], d[0]])
    start = future[exit_idx] - 1.0 * d
    end = start + length * d
    return np.array([start + half_width * n, end + half_width * n, end - half_width * n,
                     start - half_width * n], dtype=np.float64)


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
