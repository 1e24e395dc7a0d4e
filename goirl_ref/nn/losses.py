"""Stage-2 training losses of App. A.2: Huber on the per-step Euclidean distance, and the hinge loss.

    L_reg^T  = 1/t_f sum_i Huber(||y_hat_i^{k*} - y_i^GT||_2)          regression loss (L^P, L^G alike)
    Huber(d) = 0.5 d^2 if d < 1 else d - 0.5                            smooth L1
    L_cls    = 1/(K-1) sum_{k != k*} max(P_cls(k) - P_cls(k*) + eps, 0),  eps = 0.2    hinge

Huber is applied to the distance ``d``, as the appendix writes it, not per coordinate as torch's
``smooth_l1_loss`` does (docs/design.md "Decoder conventions"). The winner ``k*`` (min final displacement) is chosen by
the caller; these ops take it as an index.
"""
from typing import NamedTuple

import numpy as np

from .dtypes import DTYPE, as_float


class HuberCache(NamedTuple):
    diff: np.ndarray      # (..., T, D) pred - target, 0 at masked steps
    coef: np.ndarray      # (..., T) Huber'(d) / d, 0 at masked steps
    weight: np.ndarray    # (..., T) 1/T, or mask / count for a masked mean


def huber_distance_forward(pred, target, mask=None):
    """App. A.2, L_reg with Huber: ``loss = sum_t w_t Huber(d_t)``, ``d_t = ||pred_t - target_t||_2``,
    ``w_t = 1/T`` (or ``mask_t / sum_t mask_t``).

    Backward: ``Huber'(d) = d`` if ``d < 1`` else 1 and ``dd/dpred_t = (pred_t - target_t) / d_t``, so
        dpred_t = dloss * w_t * c_t * (pred_t - target_t),   c_t = 1 if d_t < 1 else 1 / d_t.
    On the quadratic branch ``c_t = 1`` needs no division: at ``d = 0`` the gradient is exactly 0.

    Masked steps are ignored (their values may be anything, even NaN) and get zero gradient; a row whose
    steps are all masked has loss 0 and gradient 0 (nothing to regress). NaN at a valid step gives a NaN
    loss for that row (model code catches it with ``check_finite``).

    Inputs: pred, target (..., T, D) (D = 2 for positions; any D works), mask (..., T) bool or None.
    Returns: loss (...), cache.
    """
    pred = as_float(pred)
    target = as_float(target)
    if pred.shape != target.shape or pred.ndim < 2:
        raise ValueError(f"huber_distance_forward: pred and target must both be (..., T, 2), "
                         f"got {pred.shape} and {target.shape}")
    steps = pred.shape[:-1]                                              # (..., T)
    if mask is None:
        mask = np.ones(steps, dtype=bool)
    mask = np.asarray(mask)
    if mask.shape != steps or mask.dtype != np.bool_:
        raise ValueError(f"huber_distance_forward: mask must be a bool array of shape {steps} (..., T), "
                         f"got {mask.dtype} {mask.shape}")
    diff = np.where(mask[..., None], pred - target, 0.0)                 # ..., T, D
    d = np.sqrt(np.sum(diff * diff, axis=-1))                            # ..., T
    huber = np.where(d < 1.0, 0.5 * d * d, d - 0.5)
    coef = np.where(d < 1.0, 1.0, 1.0 / np.maximum(d, 1.0))              # Huber'(d) / d; NaN stays NaN
    count = mask.sum(axis=-1, keepdims=True)
    weight = np.where(mask, 1.0 / np.maximum(count, 1), 0.0)             # masked mean; empty row -> 0
    loss = np.sum(weight * huber, axis=-1)
    return loss, HuberCache(diff, coef * mask, weight)


def huber_distance_backward(dloss, cache):
    """dloss (...) -> dpred (..., T, D)."""
    dloss = as_float(dloss)
    return (dloss[..., None] * cache.weight * cache.coef)[..., None] * cache.diff


class HingeCache(NamedTuple):
    active: np.ndarray    # (B, K) 1 where k != k* and the margin is violated, NaN on a NaN row
    winner: np.ndarray    # (B,) int
    n_modes: int          # K


def hinge_forward(p_cls, winner, margin=0.2):
    """App. A.2, L_cls: ``loss_b = 1/(K-1) sum_{k != k*} max(p_k - p_k* + margin, 0)``, ``k* = winner_b``.

    Backward: with ``a_k = [k != k*] [p_k - p_k* + margin > 0]`` (0 at the kink itself, as ReLU),
        dp_k = dloss a_k / (K-1) for k != k*,   dp_k* = -dloss sum_k a_k / (K-1).

    K = 1 (a single mode has no rival): the sum is empty, so loss = 0 and gradient = 0 (no 0/0).
    NaN in a row of ``p_cls`` gives that row NaN loss and NaN gradient. ``p_cls`` is usually the softmax
    output, but any scores work.

    Inputs: p_cls (B, K), winner (B,) int in [0, K), margin float.
    Returns: loss (B,), cache.
    """
    p_cls = as_float(p_cls)
    if p_cls.ndim != 2 or p_cls.shape[1] < 1:
        raise ValueError(f"hinge_forward: p_cls must be (B, K) with K >= 1, got {p_cls.shape}")
    n_rows, n_modes = p_cls.shape
    winner = np.asarray(winner)
    if winner.shape != (n_rows,) or (winner.size and winner.dtype.kind not in "iu"):
        raise ValueError(f"hinge_forward: winner must be an int array of shape ({n_rows},), "
                         f"got {winner.dtype} {winner.shape}")
    if winner.size and (winner.min() < 0 or winner.max() >= n_modes):
        raise ValueError(f"hinge_forward: winner values must lie in [0, {n_modes}), "
                         f"got range [{winner.min()}, {winner.max()}]")
    rows = np.arange(n_rows)
    violation = p_cls - p_cls[rows, winner][:, None] + margin             # B, K
    rival = np.ones_like(p_cls, dtype=bool)
    rival[rows, winner] = False
    terms = np.where(rival, np.maximum(violation, 0.0), 0.0)
    scale = 1.0 / max(n_modes - 1, 1)                                     # K = 1: empty sum, loss 0
    loss = terms.sum(axis=1) * scale
    nan_row = np.isnan(p_cls).any(axis=1, keepdims=True)
    active = np.where(nan_row, np.nan, (rival & (violation > 0)).astype(p_cls.dtype))
    return loss, HingeCache(active, winner.astype(np.int64), n_modes)


def hinge_backward(dloss, cache):
    """dloss (B,) -> dp_cls (B, K)."""
    dloss = as_float(dloss)
    scale = 1.0 / max(cache.n_modes - 1, 1)
    dp = dloss[:, None] * scale * cache.active                           # rivals
    rows = np.arange(dp.shape[0])
    dp[rows, cache.winner] = -dloss * scale * cache.active.sum(axis=1)   # the winner (its a_k is 0)
    return dp
