"""The grid MDP of Sec. 3.1: states, the nine actions, the deterministic transition T(s, a).

States are the cells ``(row, col)`` of an ``H x W`` grid (``goirl_ref.irl.grid.Grid``: rows follow +y,
columns +x). Actions are the eight moves to the adjacent and diagonal cells plus ``END``, the early
termination of a plan. A move that would leave the grid is invalid: its Q-value is ``-inf`` and its
policy entry is exactly 0.

The transition is a shift of the whole grid, so everything here is expressed as precomputed slices.
On the flat cell index ``r * W + c`` move ``a = (dr, dc)`` adds the offset ``o_a = dr * W + dc``;
``Q(s, a) = R(s) + V(T(s, a))`` becomes one contiguous slab add per move,
``q[:, a, source] = reward[:, source] + v[:, target]`` (no index arrays, no copies, long inner loops),
and pushing visitation forward becomes ``d_next[:, target] += flow[:, a, source]``. The only cells of
a slab whose move is invalid but whose flat target is on the grid are one column (the move wraps
sideways onto the next row): ``ShiftMaps.wrap``.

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

    On the flat layout (cell ``r * W + c``, arrays reshaped to (B, H*W)), move ``a`` is the offset
    ``o_a = d_row * W + d_col``, and the hot loops use one contiguous slab per move:

    source: 8 slices of flat cells ``s`` with ``s + o_a`` on the flat range (``[max(0, -o), HW - max(0, o))``).
    target: 8 slices, ``source[a]`` shifted by ``o_a``: ``T(s, a)`` for the valid cells among them.
    wrap:   8 slices (or None): the grid column whose move leaves the grid sideways but whose flat
            index ``s + o_a`` wraps onto the next / previous row. Those entries are invalid moves;
            value iteration resets them to ``-inf`` after the slab add, and the SVF needs nothing
            because the policy there is exactly 0 (so the slab adds exact zeros).
    valid:  (9, H, W) bool, ``valid[a, r, c]`` True where action ``a`` is allowed at ``(r, c)`` (END always).
    next_index: (H * W, 9) int64, flat index of ``T(s, a)`` (END -> s itself; invalid moves -> s
            itself too, they have probability 0 and are never taken).
    """
    source: tuple
    target: tuple
    wrap: tuple
    valid: np.ndarray
    next_index: np.ndarray


@lru_cache(maxsize=64)
def shift_maps(height: int, width: int) -> ShiftMaps:
    """The transition of an ``height x width`` grid as flat slabs, validity mask and next-index table."""
    size = height * width
    rows, cols = np.divmod(np.arange(size), width)
    source, target, wrap = [], [], []
    valid = np.zeros((N_ACTIONS, height, width), dtype=bool)
    valid[END] = True
    next_index = np.repeat(np.arange(size).reshape(-1, 1), N_ACTIONS, axis=1)   # H*W, 9 (default: stay)
    for a, (dr, dc) in enumerate(MOVES):   # the 8 moves, not cells
        offset = int(dr) * width + int(dc)
        lo = max(0, -offset)
        hi = max(lo, size - max(0, offset))             # empty on a grid too small for the move
        source.append(slice(lo, hi))
        target.append(slice(lo + offset, hi + offset))
        wrap.append(None if dc == 0 else slice(width - 1 if dc > 0 else 0, size, width))
        inside = (rows + dr >= 0) & (rows + dr < height) & (cols + dc >= 0) & (cols + dc < width)
        valid[a] = inside.reshape(height, width)
        next_index[inside, a] = np.flatnonzero(inside) + offset
    valid.setflags(write=False)
    next_index.setflags(write=False)
    return ShiftMaps(tuple(source), tuple(target), tuple(wrap), valid, next_index)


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
    invalid = ~shift_maps(policy.shape[-2], policy.shape[-1]).valid
    if np.any(used[..., invalid] != 0):
        raise ValueError(f"{where}: policy gives probability to moves that leave the grid "
                         f"(they must be exactly 0, as soft_value_iteration returns them)")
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
