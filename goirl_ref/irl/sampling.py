"""Plan sampling from the MaxEnt policy (the paper's "MCMC" sampling of L plans, Sec. 3.5 / 4.1).

A plan is a rollout of the policy from the agent's cell: at its state ``s_{t+1}`` the plan draws
``a_t ~ pi_t(. | s_{t+1})`` (Eq. (4); ``pi_t = policy[t]`` for a time-dependent policy, the same
``policy`` otherwise); a move goes to ``T(s, a)``, END stops. At the ``horizon``-th state the plan is
full and stops (forced END): the same rule as ``expected_svf``, so the visitation frequencies of many
samples converge to ``svf`` and ``goal_svf``.

Vectorised over all ``B * L`` plans: one ``rng.random`` call per step gives a uniform ``u`` per plan,
and inverse-CDF sampling picks ``a = #{k < 8 : F_k <= u}`` with ``F_k = sum_{j <= k} pi(j | s)``, the
cumulative probabilities of the 8 moves (END takes the rest, ``u >= F_7``). A zero-probability action
has ``F_k = F_{k-1}`` and can never be picked; an invalid move is never taken. States are kept as flat
indices ``r * W + c`` and advanced with ``mdp.shift_maps(H, W).next_index``.
"""
from __future__ import annotations

import numpy as np

from .mdp import END, N_ACTIONS, check_count, check_policy, check_start, shift_maps


def _move_cdf(flat_policy_t) -> np.ndarray:
    """(9, B*H*W) action-major policy -> (B*H*W, 8) cumulative probabilities of the 8 moves, one row
    per cell (the layout the per-step gather reads).

    Accumulated move by move on contiguous rows (``F_k = F_{k-1} + pi(k | s)``, exact: a
    zero-probability move gives ``F_k == F_{k-1}``), then transposed once.
    """
    cdf = np.empty((END, flat_policy_t.shape[1]))
    cdf[0] = flat_policy_t[0]
    for k in range(1, END):                                                 # the 8 moves, not cells
        np.add(cdf[k - 1], flat_policy_t[k], out=cdf[k])
    return np.ascontiguousarray(cdf.T)


def _count_true_per_row(flags) -> np.ndarray:
    """(N, 8) bool -> (N,) int64 number of True per row, by viewing each row as one 64-bit word.

    Every byte is 0 or 1; multiplying by 0x0101010101010101 adds all eight bytes into the top byte
    (no carries: the sum is <= 8). ~50x faster than ``flags.sum(axis=1)`` on short rows.
    """
    words = np.ascontiguousarray(flags).view(np.uint64).reshape(-1)
    return ((words * np.uint64(0x0101010101010101)) >> np.uint64(56)).astype(np.int64)


def sample_plans(policy, start, horizon, n_samples, rng):
    """Plans ``tau ~ pi`` (rollouts of the Eq. (4) policy, the paper's L sampled plans), forcing rule
    of ``expected_svf``. No backward pass (sampling is not differentiated).

    Inputs:
        policy:    (B, 9, H, W) stationary or (T, B, 9, H, W) time-dependent (``T >= horizon``).
        start:     (B, 2) int cells (row, col), the first state of every plan.
        horizon:   int >= 1, maximum number of states of a plan.
        n_samples: int >= 1, L plans per scenario.
        rng:       np.random.Generator (``horizon - 1`` calls of ``rng.random((B, L))``).
    Returns:
        cells:   (B, L, horizon, 2) int64 (row, col); ``cells[b, l, :lengths[b, l]]`` is the plan,
                 later entries repeat its final cell.
        lengths: (B, L) int64 in [1, horizon], the number of states including the final one.
    Raises ValueError on a malformed policy, a start outside the grid, bad counts or a non-Generator rng.
    """
    where = "sample_plans"
    horizon = check_count(horizon, "horizon", where)
    n_samples = check_count(n_samples, "n_samples", where)
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"{where}: rng must be a np.random.Generator (np.random.default_rng(seed)), "
                         f"got {type(rng).__name__}")
    flat_policy, time_dependent = check_policy(policy, where, horizon)   # [T,] 9, B*H*W
    batch, height, width = np.shape(policy)[-4], np.shape(policy)[-2], np.shape(policy)[-1]
    start = check_start(start, batch, (height, width), where)
    next_index = shift_maps(height, width).next_index.ravel()              # HW*9: [s * 9 + a] -> T(s, a)
    cell_table = np.stack(np.divmod(np.arange(height * width), width), axis=1)   # HW, 2: flat -> (row, col)

    n_plans = batch * n_samples
    row_offset = np.repeat(np.arange(batch) * (height * width), n_samples)  # N: first cdf row of b
    state = np.repeat(start[:, 0] * width + start[:, 1], n_samples)          # N flat cells
    plan = np.empty((n_plans, horizon), dtype=np.int64)
    plan[:, 0] = state
    lengths = np.ones(n_plans, dtype=np.int64)
    ended = np.zeros(n_plans, dtype=bool)
    cdf = None if time_dependent else _move_cdf(flat_policy)
    for t in range(horizon - 1):                                            # the last state: forced END
        if time_dependent:
            cdf = _move_cdf(flat_policy[t])
        u = rng.random((batch, n_samples)).reshape(n_plans)
        rows = np.take(cdf, row_offset + state, axis=0)                     # N, 8: F_k at each plan's state
        action = _count_true_per_row(rows <= u[:, None])                    # N in [0, 8]; 8 = END
        action = np.where(ended, END, action)                               # an ended plan stays ended
        ended |= action == END
        state = np.take(next_index, state * N_ACTIONS + action)             # END -> same cell
        lengths += ~ended
        plan[:, t + 1] = state

    cells = np.take(cell_table, plan, axis=0)                               # N, horizon, 2
    return cells.reshape(batch, n_samples, horizon, 2), lengths.reshape(batch, n_samples)
