"""The grid MDP of Sec. 3.1: states, the nine actions, the deterministic transition T(s, a).

States are the cells ``(row, col)`` of an ``H x W`` grid (``goirl_ref.irl.grid.Grid``: rows follow +y,
columns +x). Actions are the eight moves to the adjacent and diagonal cells plus ``END``, the early
termination of a plan. A move that would leave the grid is invalid: its Q-value is ``-inf`` and its
policy entry is exactly 0.

The transition is a shift of the whole grid, so everything here is expressed as precomputed slices:
for move ``a = (dr, dc)`` the cells ``s`` in ``source_slice[a]`` land on ``s + (dr, dc)``, which is
``target_slice[a]`` of the same array. ``Q(s, a) = R(s) + V(T(s, a))`` becomes
``q[:, a][source] = reward[source] + v[target]`` (no index arrays, no copies) and pushing
visitation forward becomes ``d_next[target] += flow[source]``.

This module also holds the input checks shared by the MaxEnt core (one message style everywhere).
"""
from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

# (d_row, d_col) of the eight moves; the order is part of the API (policy[:, a] is move a).
MOVES = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)], dtype=np.int64)
MOVES.setflags(write=False)
END = 8            # the terminating action: Q(s, END) = R_goal(s)
N_ACTIONS = 9      # A: 8 moves + END

# action -> (d_row, d_col) including END as a zero step (a plan that ended stays where it is)
ACTION_STEPS = np.concatenate([MOVES, np.zeros((1, 2), dtype=np.int64)])
ACTION_STEPS.setflags(write=False)


class ShiftMaps(NamedTuple):
    """Precomputed transition of an ``H x W`` grid (see the module docstring).

    source: 8 tuples of two slices (rows, cols) -- the cells from which move ``a`` stays on the grid.
    target: 8 tuples of two slices -- where those cells land, ``T(s, a)``.
    valid:  (9, H, W) bool, ``valid[a, r, c]`` True where action ``a`` is allowed at ``(r, c)``
            (END always).
    next_index: (H * W, 9) int64, flat index ``r * W + c`` of ``T(s, a)`` (END -> s itself;
            invalid moves -> s itself too, they have probability 0 and are never taken).
    """
    source: tuple
    target: tuple
    valid: np.ndarray
    next_index: np.ndarray


def _axis_slices(delta: int, size: int) -> tuple:
    """(source, target) slices along one axis for a step of ``delta`` in {-1, 0, 1}."""
    return slice(max(0, -delta), size - max(0, delta)), slice(max(0, delta), size - max(0, -delta))


@lru_cache(maxsize=64)
def shift_maps(height: int, width: int) -> ShiftMaps:
    """The transition of an ``height x width`` grid as slices, validity mask and flat next-index table."""
    source, target = [], []
    valid = np.zeros((N_ACTIONS, height, width), dtype=bool)
    valid[END] = True
    flat = np.arange(height * width).reshape(height, width)
    next_index = np.repeat(flat.reshape(-1, 1), N_ACTIONS, axis=1)      # H*W, 9 (default: stay)
    for a, (dr, dc) in enumerate(MOVES):   # the 8 moves, not cells
        rows_src, rows_dst = _axis_slices(int(dr), height)
        cols_src, cols_dst = _axis_slices(int(dc), width)
        source.append((rows_src, cols_src))
        target.append((rows_dst, cols_dst))
        valid[a, rows_src, cols_src] = True
        next_index[flat[rows_src, cols_src].ravel(), a] = flat[rows_dst, cols_dst].ravel()
    valid.setflags(write=False)
    next_index.setflags(write=False)
    return ShiftMaps(tuple(source), tuple(target), valid, next_index)


def action_of_step(delta) -> np.ndarray:
    """(..., 2) int (d_row, d_col) steps -> (...,) int action index into ``MOVES`` (no checks).

    ``(d_row + 1) * 3 + (d_col + 1)`` enumerates the 3 x 3 block row by row; dropping its centre
    (code 4, "stay", which is not an action) gives the order of ``MOVES``.
    """
    delta = np.asarray(delta, dtype=np.int64)
    code = (delta[..., 0] + 1) * 3 + (delta[..., 1] + 1)
    return np.where(code > 4, code - 1, code)


# ---------------------------------------------------------------------------------------------
# input checks (shared by value_iteration, svf, sampling, maxent)
# ---------------------------------------------------------------------------------------------

def check_reward_maps(reward, goal_reward, where: str):
    """float64 (B, H, W) copies-or-views of the two reward maps; ValueError on bad shape / NaN / inf."""
    out = []
    for name, array in (("reward", reward), ("goal_reward", goal_reward)):
        array = np.asarray(array, dtype=np.float64)
        if array.ndim != 3 or min(array.shape) < 1:
            raise ValueError(f"{where}: {name} must have shape (B, H, W) with B, H, W >= 1, got {array.shape}")
        if not np.all(np.isfinite(array)):
            raise ValueError(f"{where}: {name} holds NaN or inf (rewards must be finite; "
                             f"reward heads end in logsigmoid, so rewards are <= 0)")
        out.append(array)
    if out[0].shape != out[1].shape:
        raise ValueError(f"{where}: reward {out[0].shape} and goal_reward {out[1].shape} must have the same shape")
    return out[0], out[1]


def check_count(value, name: str, where: str, minimum: int = 1) -> int:
    """A positive Python int (``n_iters``, ``horizon``, ``n_samples``)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{where}: {name} must be an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{where}: {name} must be >= {minimum}, got {value}")
    return int(value)


def check_policy(policy, where: str, horizon: int):
    """Validate a policy from ``soft_value_iteration``; return (policy, time_dependent).

    Stationary: (B, 9, H, W). Time-dependent: (T, B, 9, H, W) with ``T >= horizon``. Entries must be
    finite, non-negative and sum to 1 over the 9 actions.
    """
    policy = np.asarray(policy, dtype=np.float64)
    if policy.ndim not in (4, 5) or policy.shape[-3] != N_ACTIONS:
        raise ValueError(f"{where}: policy must have shape (B, 9, H, W) (stationary) or (T, B, 9, H, W) "
                         f"(time-dependent), got {policy.shape}")
    time_dependent = policy.ndim == 5
    if time_dependent and policy.shape[0] < horizon:
        raise ValueError(f"{where}: the time-dependent policy covers T = {policy.shape[0]} decisions, "
                         f"fewer than horizon = {horizon}")
    used = policy[:horizon] if time_dependent else policy
    total = used.sum(axis=-3)
    if not np.all(np.abs(total - 1.0) < 1e-8):      # also catches NaN / inf
        raise ValueError(f"{where}: policy must be finite and sum to 1 over the 9 actions "
                         f"(max deviation {np.nanmax(np.abs(total - 1.0)) if np.isfinite(total).any() else 'NaN'})")
    if used.min() < 0:
        raise ValueError(f"{where}: policy has negative entries (min {used.min():.3g})")
    return policy, time_dependent


def check_start(start, batch: int, shape: tuple, where: str) -> np.ndarray:
    """(B, 2) int64 start cells, each on the grid."""
    start = np.asarray(start)
    if start.shape != (batch, 2):
        raise ValueError(f"{where}: start must have shape (B, 2) = ({batch}, 2), got {start.shape}")
    if start.dtype.kind not in "iu":
        if start.dtype.kind != "f" or not np.all(np.isfinite(start)) or np.any(start != np.round(start)):
            raise ValueError(f"{where}: start must hold integer (row, col) cells, got dtype {start.dtype}")
    start = start.astype(np.int64)
    outside = ~((start[:, 0] >= 0) & (start[:, 0] < shape[0]) & (start[:, 1] >= 0) & (start[:, 1] < shape[1]))
    if np.any(outside):
        b = int(np.argmax(outside))
        raise ValueError(f"{where}: start[{b}] = {tuple(int(x) for x in start[b])} is outside the "
                         f"{shape[0]} x {shape[1]} grid")
    return start
