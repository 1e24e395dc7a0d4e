"""Bezier-curve trajectory parameterisation (Sec. 3.5, Eq. 8-9).

A proposal is not regressed point by point: the decoder emits ``n + 1`` control points
``p_0 .. p_n`` and the trajectory is the degree-``n`` Bezier curve through them, sampled at the
``t_f`` future time stamps ``t = t_s / t_f``, ``t_s = 1 .. t_f`` (DESIGN.md section 5). The curve
is linear in the control points, so forward and backward are one matrix product each with the
fixed Bernstein matrix ``M (t_f, n+1)``:

    forward   y[..., s, :]  = sum_i M[s, i] p[..., i, :]        (y = M p)
    backward  dp[..., i, :] = sum_s M[s, i] dy[..., s, :]       (dp = M^T dy)

``t = 0`` (the present) is not sampled, so ``p_0`` is a free control point like the others.
"""
from __future__ import annotations

from math import comb
from typing import NamedTuple

import numpy as np

DTYPE = np.float64


def bernstein_basis(n, t) -> np.ndarray:
    """Eq. (8): ``b_{i,n}(t) = \\binom{n}{i} t^i (1 - t)^{n-i}``, ``i = 0 .. n``.

    Properties (tested): the rows sum to 1 (partition of unity), ``b(0) = e_0`` and ``b(1) = e_n``
    (the curve starts at ``p_0`` and ends at ``p_n``), every entry lies in ``[0, 1]``.

    Inputs:
        n: int >= 1, the degree (the paper uses n = 5).
        t: (T,) floats in [0, 1].
    Returns:
        (T, n+1) float64 matrix ``M[s, i] = b_{i,n}(t_s)``.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"bernstein_basis: degree n must be an int >= 1, got {n!r}")
    n = int(n)
    t = np.asarray(t, dtype=DTYPE)
    if t.ndim != 1:
        raise ValueError(f"bernstein_basis: t must be 1-D, got shape {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(t < 0.0) or np.any(t > 1.0):
        raise ValueError("bernstein_basis: t must hold finite values in [0, 1]")
    i = np.arange(n + 1)                                           # n+1
    binom = np.array([comb(n, k) for k in range(n + 1)], dtype=DTYPE)
    # t**0 = 1 and (1-t)**0 = 1 also at t = 0 / t = 1 (numpy: 0.0**0 == 1.0)
    return binom * t[:, None] ** i * (1.0 - t[:, None]) ** (n - i)  # T, n+1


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
    control_points = np.asarray(control_points)
    if control_points.ndim < 2 or control_points.shape[-1] != 2 or control_points.shape[-2] < 2:
        raise ValueError("bezier_forward: control_points must have shape (..., n+1, 2) with n >= 1, "
                         f"got {control_points.shape}")
    n = control_points.shape[-2] - 1
    basis = bernstein_basis(n, bezier_times(t_f))                           # t_f, n+1
    trajectory = np.einsum("si,...ic->...sc", basis, control_points)        # ..., t_f, 2
    return trajectory, BezierCache(basis)


def bezier_backward(dtrajectory, cache: BezierCache):
    """``dp = M^T dy``: (..., t_f, 2) -> (..., n+1, 2)."""
    dtrajectory = np.asarray(dtrajectory, dtype=DTYPE)
    if dtrajectory.shape[-2:] != (cache.basis.shape[0], 2):
        raise ValueError(f"bezier_backward: dtrajectory must end in ({cache.basis.shape[0]}, 2), "
                         f"got {dtrajectory.shape}")
    return np.einsum("si,...sc->...ic", cache.basis, dtrajectory)
