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

``Stage2Config.anchor_speed`` changes where along the plan the anchors sit: at the arc length the
agent covers at its present speed, ``a_i = tau*(v u_i t_f)``, instead of at a fraction of the plan's
own length. ``v`` is the mean step length of the last ``SPEED_WINDOW`` history steps (metres per
step; history and future share the step), ``tau*`` the polyline continued straight on past its last
point (along its last segment; a plan that never leaves the agent's cell continues along the
history's displacement, the agent's +x axis when that is zero). The plan then says *where* to drive
and the history *how fast*: a plan that ends early no longer slows the agent down, and a stationary
agent's anchors all sit at its present position. An unobserved history step is 0 in the agent
frame, like the present position, so a window starting at one gives speed 0 (the agent then stands).

The anchor depends on the plan and the history only (data, not parameters): it has no backward, and
``dphi = dp``.
"""
from __future__ import annotations

import numpy as np

from goirl_ref.nn import DTYPE

SPEED_WINDOW = 5     # history steps behind the present speed of ``anchor_speed`` (0.5 s at 10 Hz)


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
    if polylines.shape[1] == 1:
        return np.repeat(polylines, len(fractions), axis=1)
    seg, cum = _arclength(polylines)
    return _at_arclength(polylines, seg, cum, fractions[None, :] * cum[:, -1:])


def polyline_at_lengths(polylines, lengths, directions) -> np.ndarray:
    """Points at arc lengths along padded polylines, continued straight on past their end.

    Inputs:
        polylines: (N, P, 2), as in ``polyline_at_fractions``.
        lengths: (N, F) arc lengths >= 0 (metres).
        directions: (N, 2) unit vectors: the way on for a polyline of zero length.
    Returns: (N, F, 2). Past a polyline's length ``S`` a point is its last point plus ``s - S`` times
        the unit vector of its last segment of nonzero length (``directions`` when it has none).
    """
    polylines = np.asarray(polylines, dtype=DTYPE)
    lengths = np.asarray(lengths, dtype=DTYPE)
    if polylines.ndim != 3 or polylines.shape[-1] != 2 or polylines.shape[1] < 1:
        raise ValueError(f"polyline_at_lengths: polylines must be (N, P >= 1, 2), got {polylines.shape}")
    if polylines.shape[1] == 1:                                                    # a point: one empty segment
        polylines = np.repeat(polylines, 2, axis=1)
    if lengths.ndim != 2 or lengths.shape[0] != polylines.shape[0] or not np.all(lengths >= 0.0):
        raise ValueError(f"polyline_at_lengths: lengths must be (N={polylines.shape[0]}, F), finite and >= 0, "
                         f"got shape {lengths.shape}")
    seg, cum = _arclength(polylines)
    total = cum[:, -1:]                                                            # N, 1
    points = _at_arclength(polylines, seg, cum, np.minimum(lengths, total))
    rows = np.arange(len(polylines))
    moved = seg > 0
    last = seg.shape[1] - 1 - np.argmax(moved[:, ::-1], axis=1)                   # last nonzero segment
    step = polylines[rows, last + 1] - polylines[rows, last]
    way = np.where(moved.any(axis=1)[:, None], step / np.where(seg[rows, last] > 0, seg[rows, last], 1.0)[:, None],
                   np.asarray(directions, dtype=DTYPE))
    return points + np.maximum(lengths - total, 0.0)[..., None] * way[:, None, :]


def _arclength(polylines):
    """(N, P >= 2, 2) -> segment lengths (N, P-1) and cumulative arc length at every point (N, P)."""
    seg = np.linalg.norm(np.diff(polylines, axis=1), axis=-1)
    return seg, np.concatenate([np.zeros((len(polylines), 1), DTYPE), np.cumsum(seg, axis=1)], axis=1)


def _at_arclength(polylines, seg, cum, target) -> np.ndarray:
    """Points at arc lengths ``target`` (N, F), each in [0, the polyline's length]: (N, F, 2)."""
    n_pts = polylines.shape[1]
    # segment j holds the target when cum[j] <= target < cum[j+1]; the last segment takes target = total
    j = np.clip((cum[:, None, 1:] <= target[:, :, None]).sum(axis=2), 0, n_pts - 2)   # N, F
    rows = np.arange(len(polylines))[:, None]
    start, length = cum[rows, j], seg[rows, j]
    w = np.where(length > 0, (target - start) / np.where(length > 0, length, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0)[..., None]                                            # N, F, 1
    return (1.0 - w) * polylines[rows, j] + w * polylines[rows, j + 1]


def present_motion(history, window: int = SPEED_WINDOW):
    """(B, T_obs, 2) agent-frame history -> (speed (B,) metres per step, direction (B, 2) unit vector):
    the mean displacement per step over the last ``window`` steps (module docstring); direction +x
    where the displacement is zero."""
    history = np.asarray(history, dtype=DTYPE)
    window = min(window, history.shape[1] - 1)
    if window < 1:
        raise ValueError(f"present_motion: need at least 2 history steps, got {history.shape}")
    disp = history[:, -1] - history[:, -1 - window]
    norm = np.linalg.norm(disp, axis=-1)
    direction = np.where(norm[:, None] > 0, disp / np.where(norm > 0, norm, 1.0)[:, None], np.array([1.0, 0.0]))
    return norm / window, direction


def plan_anchors(plan_cells, plan_lengths, coarse_grid, n_points: int, bezier: bool, history=None,
                 t_f: int | None = None) -> np.ndarray:
    """Anchors ``a_i`` of every plan (module docstring).

    Inputs:
        plan_cells: (B, L, H, 2) int coarse cells (``irl.sample_plans``; entries after a plan's end
                    repeat its last cell); plan_lengths: (B, L) int; coarse_grid: the ``Grid``.
        n_points: emitted points per plan (``proposal.n_points_of``); bezier: see ``anchor_fractions``.
        history, t_f: None (anchors at fractions of the plan's length) or the (B, T_obs, 2) focal
                    history and the future length t_f (``anchor_speed``: anchors at the present speed).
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
    fractions = anchor_fractions(n_points, bezier)
    if history is None:
        return polyline_at_fractions(centres, fractions).reshape(b_, l_, n_points, 2)
    if t_f is None or np.shape(history)[0] != b_:
        raise ValueError(f"plan_anchors: anchor_speed needs t_f and a (B={b_}, T_obs, 2) history, got "
                         f"t_f={t_f!r}, {np.shape(history)}")
    speed, direction = present_motion(history)
    lengths = np.repeat(speed, l_)[:, None] * (fractions * t_f)[None, :]          # N, n_points
    anchors = polyline_at_lengths(centres, lengths, np.repeat(direction, l_, axis=0))
    return anchors.reshape(b_, l_, n_points, 2)
