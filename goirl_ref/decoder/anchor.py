"""Plan anchors: points along a sampled plan that the proposal decoder starts from (a miniature choice).

The paper's decoder (Sec. 3.5, Eq. 6-7) regresses the ``n + 1`` Bezier control points from the GRU
state alone; the plan reaches them only through the attention over ``E(tau)``. With little training
that decoder regresses from the agent feature and ignores its plan (docs/studies.md, "The decoder
levers": on validation, handed the *demonstration* plan, it ends several times farther from the truth
than that plan's last cell).
``Stage2Config.plan_anchor`` therefore adds a fixed anchor to every emitted point,

    p_i = a_i + phi(h_{i+1}),        a_i = tau(u_i)      (u_i = i / n for control points)

where ``tau(u)`` is the plan's polyline at the fraction ``u`` of its arc length: the agent's present
position (the origin of the agent frame) followed by the cell centres of the plan's later states.
Control points equally spaced along a straight polyline give the straight curve traversed at constant
speed (the Bernstein basis reproduces linear functions: ``sum_i (i/n) b_{i,n}(t) = t``), so an
anchored decoder with a zero residual drives each plan from the agent to the plan's last cell in
``t_f`` steps, and training learns only the correction (speed profile, lane position). Without the
Bezier curve (``bezier=False``) the anchors are the ``t_f`` points ``u = t_s / t_f`` themselves.

The anchor depends on the plan only (data, not parameters): it has no backward, and ``dphi = dp``.
"""
from __future__ import annotations

import numpy as np

from goirl_ref.nn import DTYPE


def anchor_fractions(n_points: int, bezier: bool) -> np.ndarray:
    """Arc-length fractions of the emitted points: ``i / n`` (n + 1 control points) or
    ``t_s / t_f`` (t_f trajectory points, ``bezier=False``). Returns (n_points,)."""
    if bezier:
        return np.linspace(0.0, 1.0, n_points, dtype=DTYPE)
    return np.arange(1, n_points + 1, dtype=DTYPE) / n_points


def polyline_at_fractions(polylines, fractions) -> np.ndarray:
    """Points at arc-length fractions of padded polylines (linear interpolation, vectorised).

    Inputs:
        polylines: (N, P, 2); repeated trailing points (zero-length segments) are allowed, so the
                   ``sample_plans`` padding needs no mask.
        fractions: (F,) in [0, 1].
    Returns: (N, F, 2). A polyline of zero length gives its first point for every fraction.
    """
    polylines = np.asarray(polylines, dtype=DTYPE)
    fractions = np.asarray(fractions, dtype=DTYPE)
    if polylines.ndim != 3 or polylines.shape[-1] != 2 or polylines.shape[1] < 1:
        raise ValueError(f"polyline_at_fractions: polylines must be (N, P >= 1, 2), got {polylines.shape}")
    if fractions.ndim != 1 or np.any(fractions < 0.0) or np.any(fractions > 1.0):
        raise ValueError("polyline_at_fractions: fractions must be a 1-D array in [0, 1]")
    n_lines, n_pts, _ = polylines.shape
    if n_pts == 1:
        return np.repeat(polylines, len(fractions), axis=1)
    seg = np.linalg.norm(np.diff(polylines, axis=1), axis=-1)                     # N, P-1
    cum = np.concatenate([np.zeros((n_lines, 1), DTYPE), np.cumsum(seg, axis=1)], axis=1)   # N, P
    target = fractions[None, :] * cum[:, -1:]                                      # N, F
    # segment j holds the target when cum[j] <= target < cum[j+1]; the last segment takes target = total
    j = np.clip((cum[:, None, 1:] <= target[:, :, None]).sum(axis=2), 0, n_pts - 2)   # N, F
    rows = np.arange(n_lines)[:, None]
    start, length = cum[rows, j], seg[rows, j]
    w = np.where(length > 0, (target - start) / np.where(length > 0, length, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0)[..., None]                                            # N, F, 1
    return (1.0 - w) * polylines[rows, j] + w * polylines[rows, j + 1]


def plan_anchors(plan_cells, plan_lengths, coarse_grid, n_points: int, bezier: bool) -> np.ndarray:
    """Anchors ``a_i`` of every plan (module docstring).

    Inputs:
        plan_cells: (B, L, H, 2) int coarse cells (``irl.sample_plans``; entries after a plan's end
                    repeat its last cell); plan_lengths: (B, L) int; coarse_grid: the ``Grid``.
        n_points: emitted points per plan (``proposal.n_points_of``); bezier: see ``anchor_fractions``.
    Returns: (B, L, n_points, 2) metres, agent frame. The polyline starts at the origin (the agent's
        present position), not at the centre of its cell.
    """
    plan_cells = np.asarray(plan_cells)
    b_, l_, h_, _ = plan_cells.shape
    centres = coarse_grid.center_of(plan_cells).astype(DTYPE).reshape(b_ * l_, h_, 2)
    steps = np.arange(h_) < np.asarray(plan_lengths).reshape(-1, 1)               # N, H valid states
    last = np.maximum(np.asarray(plan_lengths).reshape(-1) - 1, 0)
    centres = np.where(steps[..., None], centres, centres[np.arange(b_ * l_), last][:, None])
    centres[:, 0] = 0.0                                                            # the present position
    anchors = polyline_at_fractions(centres, anchor_fractions(n_points, bezier))
    return anchors.reshape(b_, l_, n_points, 2)
