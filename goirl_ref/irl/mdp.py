"""The grid MDP of Sec. 3.1: states, the nine actions, the deterministic transition T(s, a).

States are the cells ``(row, col)`` of an ``H x W`` grid (``goirl_ref.irl.grid.Grid``: rows follow +y,
columns +x). Actions are the eight moves to the adjacent and diagonal cells plus ``END``, the early
termination of a plan. A move that would leave the grid is invalid: its Q-value is ``-inf`` and its
policy entry is exactly 0.

Memory layout. The hot loops (value iteration, visitation, sampling) work on *action-major, flat*
arrays: ``q`` as (9, B*H*W) (time-dependent: (T, 9, B*H*W)), one contiguous row per action over all
cells of all scenarios; cell ``(b, r, c)`` is the flat index ``(b * H + r) * W + c``. The arrays handed
to the user are views of that memory with the documented shapes ((B, 9, H, W), (T, B, 9, H, W)). On
the flat index, move ``a = (dr, dc)`` is the offset ``o_a = dr * W + dc``, so
``Q(s, a) = R(s) + V(T(s, a))`` is one contiguous slab add per move,
``q[a, source] = reward[source] + v[source + o_a]``, and pushing visitation forward is
``d_next[source + o_a] += flow[a, source]`` (``flat_shift``). A slab also touches cells whose move
leaves the grid -- the flat index then wraps into the next row (a sideways move from the edge column)
or into the next scenario (a vertical move from the edge row). Those are exactly the cells in
``ShiftMaps.edge_row`` / ``edge_col``: value iteration resets them to ``-inf`` after the slab add, and
the visitation needs nothing, because the policy there is exactly 0 and the slab adds exact zeros.
(Short, strided inner loops cost NumPy several times more per element than long contiguous ones; this
layout is what keeps the inner loop of training fast.)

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


class ShiftMaps(NamedTuple):
    """Precomputed transition of an ``H x W`` grid (see the module docstring).

    offset:   (8,) int, ``o_a = d_row * W + d_col`` on the flat cell index.
    edge_row: 8 entries, the grid row whose move ``a`` leaves through the bottom / top (``H - 1`` for
              ``d_row = +1``, ``0`` for ``d_row = -1``) or None.
    edge_col: 8 entries, the same for columns (``W - 1`` for ``d_col = +1``, ``0`` for ``-1``) or None.
    valid:    (9, H, W) bool, True where action ``a`` is allowed at ``(r, c)`` (END always); a move is
              invalid exactly on its edge row and edge column.
    next_index: (H * W, 9) int64, flat index of ``T(s, a)`` within one grid (END -> s itself; invalid
              moves -> s itself too, they have probability 0 and are never taken).
    """
    offset: tuple
    edge_row: tuple
    edge_col: tuple
    valid: np.ndarray
    next_index: np.ndarray


def _edge(delta: int, size: int):
    return None if delta == 0 else (size - 1 if delta > 0 else 0)


@lru_cache(maxsize=64)
def shift_maps(height: int, width: int) -> ShiftMaps:
    """The transition of an ``height x width`` grid: flat offsets, edges, validity, next-index table."""
    size = height * width
    rows, cols = np.divmod(np.arange(size), width)
    offset, edge_row, edge_col = [], [], []
    valid = np.zeros((N_ACTIONS, height, width), dtype=bool)
    valid[END] = True
    next_index = np.repeat(np.arange(size).reshape(-1, 1), N_ACTIONS, axis=1)   # H*W, 9 (default: stay)
    for a, (dr, dc) in enumerate(MOVES):   # the 8 moves, not cells
        offset.append(int(dr) * width + int(dc))
        edge_row.append(_edge(int(dr), height))
        edge_col.append(_edge(int(dc), width))
        inside = (rows + dr >= 0) & (rows + dr < height) & (cols + dc >= 0) & (cols + dc < width)
        valid[a] = inside.reshape(height, width)
        next_index[inside, a] = np.flatnonzero(inside) + offset[-1]
    valid.setflags(write=False)
    next_index.setflags(write=False)
    return ShiftMaps(tuple(offset), tuple(edge_row), tuple(edge_col), valid, next_index)


def flat_shift(offset: int, size: int) -> tuple:
    """(source, target) slices of a flat range of ``size`` cells for a shift by ``offset``:
    ``target = source + offset``, both inside ``[0, size)``."""
    lo = max(0, -offset)
    hi = max(lo, size - max(0, offset))
    return slice(lo, hi), slice(lo + offset, hi + offset)


def action_major(policy) -> np.ndarray:
    """A policy (B, 9, H, W) or (T, B, 9, H, W) -> its action-major flat form (9, B*H*W) or
    (T, 9, B*H*W). No copy for the views ``soft_value_iteration`` returns; a copy otherwise."""
    policy = np.asarray(policy, dtype=np.float64)
    moved = np.ascontiguousarray(np.moveaxis(policy, -3, -4))            # [T,] 9, B, H, W
    return moved.reshape(moved.shape[:-3] + (-1,))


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
    """Validate a policy from ``soft_value_iteration``; return (action-major flat policy, time_dependent).

    Stationary: (B, 9, H, W). Time-dependent: (T, B, 9, H, W) with ``T >= horizon``. Entries must be
    finite, non-negative, sum to 1 over the 9 actions, and be exactly 0 for moves that leave the grid.
    Returns ``action_major(policy)``: (9, B*H*W) or (T, 9, B*H*W).
    """
    policy = np.asarray(policy, dtype=np.float64)
    if policy.ndim not in (4, 5) or policy.shape[-3] != N_ACTIONS or min(policy.shape) < 1:
        raise ValueError(f"{where}: policy must have shape (B, 9, H, W) (stationary) or (T, B, 9, H, W) "
                         f"(time-dependent), got {policy.shape}")
    time_dependent = policy.ndim == 5
    if time_dependent and policy.shape[0] < horizon:
        raise ValueError(f"{where}: the time-dependent policy covers T = {policy.shape[0]} decisions, "
                         f"fewer than horizon = {horizon}")
    batch, _, height, width = policy.shape[-4:]
    flat = action_major(policy)
    used = flat[:horizon] if time_dependent else flat                    # [T,] 9, B*H*W
    total = used.sum(axis=-2)
    low, high = total.min(), total.max()                                 # NaN / inf propagate here
    if not (abs(low - 1.0) < 1e-8 and abs(high - 1.0) < 1e-8):
        raise ValueError(f"{where}: policy must be finite and sum to 1 over the 9 actions "
                         f"(sums range over [{low}, {high}])")
    if used.min() < 0:
        raise ValueError(f"{where}: policy has negative entries (min {used.min():.3g})")
    maps = shift_maps(height, width)
    grids = used.reshape(used.shape[:-1] + (batch, height, width))       # [T,] 9, B, H, W
    for a in range(END):                                                 # the 8 moves
        plane = grids[..., a, :, :, :]
        leaving = [] if maps.edge_row[a] is None else [plane[..., maps.edge_row[a], :]]
        leaving += [] if maps.edge_col[a] is None else [plane[..., maps.edge_col[a]]]
        if any(edge.max() != 0 for edge in leaving):                    # entries are >= 0 here
            raise ValueError(f"{where}: policy gives probability to move {a} {tuple(MOVES[a].tolist())} where it leaves "
                             f"the grid (such entries must be exactly 0, as soft_value_iteration returns them)")
    return flat, time_dependent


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
