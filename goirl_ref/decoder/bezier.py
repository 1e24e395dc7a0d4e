"""Bezier-curve trajectory parameterisation (Sec. 3.5, Eq. 8-9).

A proposal is not regressed point by point: the decoder emits ``n + 1`` control points
``p_0 .. p_n`` and the trajectory is the degree-``n`` Bezier curve through them, sampled at the
``t_f`` future time stamps ``t = t_s / t_f``, ``t_s = 1 .. t_f`` (docs/design.md "Decoder conventions"). The curve
is linear in the control points, so forward and backward are one matrix product each with the
fixed Bernstein matrix ``M (t_f, n+1)``:

    forward   y[..., s, :]  = sum_i M[s, i] p[..., i, :]        (y = M p)
    backward  dp[..., i, :] = sum_s M[s, i] dy[..., s, :]       (dp = M^T dy)

``t = 0`` (the present) is not sampled, so ``p_0`` is a free control point like the others.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from goirl_ref.nn import DTYPE, as_float
from goirl_ref.scene.geometry import bernstein_basis  # Eq. (8), shared with the synthetic layouts


def bezier_times(t_f) -> np.ndarray:
    """Eq. (9) sampling times ``t_s / t_f`` for ``t_s = 1 .. t_f`` -> (t_f,)."""
    if isinstance(t_f, bool) or not isinstance(t_f, (int, np.integer)) or t_f < 1:
        raise ValueError(f"bezier_times: t_f must be an int >= 1, got {t_f!r}")
    return np.arange(1, int(t_f) + 1, dtype=DTYPE) / float(t_f)


class BezierCache(NamedTuple):
    basis: np.ndarray   # (t_f, n+1) Bernstein matrix M


def bezier_forward(control_points, t_f):
    """Eq. (9): ``\\hat{\\bar y}_{t_s} = \\sum_{i=0}^n b_{i,n}(t_s / t_f) p_i``.

    Backward: ``dp_i = \\sum_{t_s} b_{i,n}(t_s / t_f) dy_{t_s}`` (the transpose of the same matrix).

    Inputs:
        control_points: (..., n+1, 2) float, ``p_0 .. p_n`` (any leading shape, e.g. (B*L,)).
        t_f: int, number of future steps.
    Returns:
        trajectory (..., t_f, 2), cache.
    """
    control_points = as_float(control_points)              # float32 stays float32 (Stage2Config.dtype)
    if control_points.ndim < 2 or control_points.shape[-1] != 2 or control_points.shape[-2] < 2:
        raise ValueError("bezier_forward: control_points must have shape (..., n+1, 2) with n >= 1, "
                         f"got {control_points.shape}")
    n = control_points.shape[-2] - 1
    basis = bernstein_basis(n, bezier_times(t_f)).astype(control_points.dtype, copy=False)   # t_f, n+1
    trajectory = np.einsum("si,...ic->...sc", basis, control_points)        # ..., t_f, 2
    return trajectory, BezierCache(basis)


def bezier_backward(dtrajectory, cache: BezierCache):
    """``dp = M^T dy``: (..., t_f, 2) -> (..., n+1, 2)."""
    dtrajectory = as_float(dtrajectory)
    if dtrajectory.shape[-2:] != (cache.basis.shape[0], 2):
        raise ValueError(f"bezier_backward: dtrajectory must end in ({cache.basis.shape[0]}, 2), "
                         f"got {dtrajectory.shape}")
    return np.einsum("si,...sc->...ic", cache.basis, dtrajectory)
