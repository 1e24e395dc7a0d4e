"""Demonstrations: future trajectories quantized into grid plans (Sec. 3.4, "uniform quantization").

MaxEnt IRL needs each ground-truth future as a state sequence ``tau = [s_1, ..., s_M]`` of the MDP,
i.e. a path of 8-connected cells. ``quantize_trajectory`` turns metres into such a path:

1. every point -> its cell (``Grid.cell_of``: floor of ``(xy - origin) / resolution``);
2. consecutive cells that skip cells are joined by the straight 8-connected line between them
   (``n = max(|d_row|, |d_col|)`` steps, step ``k`` at ``round(k d / n)``: every step moves each
   coordinate by at most 1 and the dominant one by exactly 1, so the path is 8-connected);
3. the path is cut at the first cell outside the grid (the plan cannot leave it);
4. repeated cells are removed by chronological loop erasure: when the path returns to a cell it has
   visited, the loop in between is dropped (a car standing still with tracking noise gives one cell,
   a car that jitters between two cells gives the two cells). Loop erasure equals the "last exit"
   construction (Lawler): keep position ``i_0 = 0``, then ``i_{k+1} = 1 + (last position holding the
   cell of i_k)``; consecutive kept cells are still 8-connected neighbours and no cell repeats.
   The chain ``i_k`` is found without a loop over cells by pointer doubling.

``pad_plans`` turns a list of such paths into the fixed-size ``(B, horizon, 2)`` demo arrays of
``maxent_nll`` (the first ``horizon`` states, padded by repeating the final cell).
"""
from __future__ import annotations

import numpy as np

from .grid import Grid


def _line_cells(cells: np.ndarray) -> np.ndarray:
    """(M, 2) cells -> (M', 2) with every consecutive pair joined by an 8-connected straight line.

    Pairs in the same cell contribute nothing, so consecutive duplicates disappear.
    """
    delta = np.diff(cells, axis=0)                                # M-1, 2
    n_steps = np.abs(delta).max(axis=1)                           # M-1, 0 for a repeated cell
    segment = np.repeat(np.arange(len(delta)), n_steps)           # S, which segment each step is on
    step = np.arange(len(segment)) - np.repeat(np.cumsum(n_steps) - n_steps, n_steps) + 1   # 1..n
    frac = (step / np.maximum(n_steps[segment], 1))[:, None]      # S, 1 in (0, 1]
    filled = cells[segment] + np.floor(frac * delta[segment] + 0.5).astype(np.int64)
    return np.concatenate([cells[:1], filled])


def _erase_loops(keys: np.ndarray) -> np.ndarray:
    """Bool mask of the positions kept by chronological loop erasure of the sequence ``keys`` (n,)."""
    n = len(keys)
    position = np.arange(n)
    _, inverse = np.unique(keys, return_inverse=True)
    last = np.full(inverse.max() + 1, -1)
    np.maximum.at(last, inverse, position)                        # last position of every cell
    jump = np.append(last[inverse] + 1, n)                        # f(i) = 1 + last visit; f(n) = n
    reached = np.zeros(n + 1, dtype=bool)
    reached[0] = True
    for _ in range(int(np.ceil(np.log2(n + 1))) + 1):             # doubling rounds, not cells
        reached[jump[reached]] = True                             # {f^k(0): k < 2^j} -> k < 2^(j+1)
        jump = jump[jump]
    return reached[:n]


def quantize_trajectory(xy, grid: Grid) -> np.ndarray:
    """Metres -> a plan of 8-connected grid cells (module docstring, steps 1-4).

    Inputs:
        xy:   (M, 2) float (x, y) metres in the grid's frame, M >= 1. ``xy[0]`` is the agent's
              current position (the plan's first state), ``xy[1:]`` the future points in time order.
        grid: the ``Grid`` of the MDP (e.g. the 25 x 25 coarse grid).
    Returns:
        (M', 2) int64 cells (row, col): starts at the agent's cell, consecutive cells are
        8-connected neighbours, all inside the grid, no cell twice; cut where the path leaves the grid.
    Raises ValueError if ``xy`` is not (M, 2) finite, ``grid`` is not a Grid, or the agent's current
    position is outside the grid.
    """
    if not isinstance(grid, Grid):
        raise ValueError(f"quantize_trajectory: grid must be a goirl_ref.irl.Grid, got {type(grid).__name__}")
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 1:
        raise ValueError(f"quantize_trajectory: xy must have shape (M, 2) with M >= 1, got {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise ValueError("quantize_trajectory: xy holds NaN or inf (drop invalid time steps first)")
    cells = grid.cell_of(xy)
    if not grid.inside(cells[:1])[0]:
        raise ValueError(f"quantize_trajectory: the agent's current position {tuple(xy[0])} (cell "
                         f"{tuple(int(c) for c in cells[0])}) is outside the {grid.height} x {grid.width} grid")
    path = _line_cells(cells)
    outside = ~grid.inside(path)
    if outside.any():
        path = path[:np.argmax(outside)]
    return path[_erase_loops(path[:, 0] * grid.width + path[:, 1])]


def pad_plans(plans, horizon: int):
    """A list of B plans ((M_b, 2) int cells) -> demo arrays for ``maxent_nll`` / like ``sample_plans``.

    Plans longer than ``horizon`` keep their first ``horizon`` states (the plan is full there).
    Returns cells (B, horizon, 2) int64 (entries after the end repeat the final cell) and
    lengths (B,) int64 in [1, horizon].
    """
    if isinstance(horizon, (bool, np.bool_)) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ValueError(f"pad_plans: horizon must be an int >= 1, got {horizon!r}")
    plans = [np.asarray(p) for p in plans]
    if not plans:
        raise ValueError("pad_plans: plans is empty (expected a list of B >= 1 (M, 2) int arrays)")
    for b, p in enumerate(plans):
        if p.ndim != 2 or p.shape[1] != 2 or len(p) < 1 or p.dtype.kind not in "iu":
            raise ValueError(f"pad_plans: plans[{b}] must be an (M, 2) int array with M >= 1, "
                             f"got shape {p.shape} dtype {p.dtype}")
    sizes = np.array([len(p) for p in plans])
    lengths = np.minimum(sizes, horizon)
    offsets = np.cumsum(sizes) - sizes                                          # B
    index = offsets[:, None] + np.minimum(np.arange(horizon)[None], lengths[:, None] - 1)   # B, horizon
    return np.concatenate(plans).astype(np.int64)[index], lengths.astype(np.int64)
