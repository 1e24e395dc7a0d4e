"""Soft (MaxEnt) value iteration: the paper's Alg. 1 and its exact finite-horizon variant.

Paper, Alg. 1 (approximate value iteration) and Eq. (4):

    V(s) <- -inf
    repeat N times:
        Q(s, END) = R_goal(s)                        (the goal reward is the value of stopping)
        Q(s, a)   = R(s) + V(T(s, a))                a one of the 8 moves, -inf if it leaves the grid
        V(s)      = log sum_a exp Q(s, a)
    pi(a | s) = exp(Q(s, a) - V(s))                  Eq. (4)

After ``i`` sweeps ``V_i(s)`` is the log partition function of all plans from ``s`` with at most ``i``
states, ``V_i(s) = log sum_{tau: s_1 = s, M <= i} exp(sum_{t<M} R(s_t) + R_goal(s_M))``; this is the
MaxEnt plan distribution of Eq. (2), ``P(tau) = exp(R(tau)) / Z``, with ``Z = exp V``. (By induction:
``V_1 = R_goal`` and ``exp V_i(s) = exp R_goal(s) + exp R(s) * sum_a exp V_{i-1}(T(s, a))``.)

Stationary (default, the paper): one policy ``pi = exp(Q_N - V_N)`` is used for every decision of a
plan. It is exact for the first decision and approximate for the later ones (a plan with ``t``
decisions behind it has fewer than ``N`` states left, but the policy still plans for ``N``).

Time-dependent (``time_dependent=True``): the exact policy of the finite horizon ``T = n_iters``.
Decision ``t`` (0-based; the plan is at its state ``s_{t+1}``) has ``T - t`` states left, so it uses
``V_{T-t}``: ``policy[t] = exp(Q_{T-t} - V_{T-t})``. ``policy[T-1]`` is END with probability 1 and
``policy[0]`` equals the stationary policy of the same ``n_iters``. With it the product of the
policy entries along a plan telescopes to Eq. (2) exactly:

    log P(s_1..s_M) = sum_{t<M} R(s_t) + R_goal(s_M) - V_T(s_1).

Everything stays in log space: invalid moves are ``-inf`` in ``Q`` and exactly 0 in ``pi``; ``END`` is
always finite, so the max-shift of the log-sum-exp is finite and ``-inf - -inf`` never occurs.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .mdp import END, N_ACTIONS, check_count, check_reward_maps, flat_shift, shift_maps


class SoftValueIteration(NamedTuple):
    """Result of ``soft_value_iteration``.

    Stationary:     q (B, 9, H, W), v (B, H, W) = V_N, policy (B, 9, H, W).
    Time-dependent: q (T, B, 9, H, W), v (T, B, H, W), policy (T, B, 9, H, W); index t is the
                    t-th decision of a plan (t = 0 first), ``v[t] = V_{T-t}``.
    ``policy = exp(q - v)`` with ``v`` broadcast over the action axis.
    """
    q: np.ndarray
    v: np.ndarray
    policy: np.ndarray


def _move_slabs(maps, batch, height, width):
    """Per move: (source, target) flat slices over all B*H*W cells, and the edge row / column to reset."""
    size = batch * height * width
    return [flat_shift(offset, size) + (row, col)
            for offset, row, col in zip(maps.offset, maps.edge_row, maps.edge_col)]


def _bellman_backup(reward, v_next, q_out, slabs, grid_shape) -> None:
    """Write ``Q(s, a) = R(s) + V(T(s, a))`` for the 8 moves into ``q_out``, in place.

    Action-major flat layout (``mdp`` docstring): reward, v_next (B*H*W,); q_out (9, B*H*W). One
    contiguous slab add per move, then the move's edge row / column (where it leaves the grid and the
    flat index wraps) is reset to ``-inf``.
    """
    for a, (src, dst, row, col) in enumerate(slabs):                 # 8 moves
        np.add(reward[src], v_next[dst], out=q_out[a, src])
        plane = q_out[a].reshape(grid_shape)                          # B, H, W view
        if row is not None:
            plane[:, row, :] = -np.inf
        if col is not None:
            plane[:, :, col] = -np.inf


def _soft_max_over_actions(q, exp_out, normalise=True):
    """``V = logsumexp_a Q`` (max-shifted); ``exp_out`` receives ``pi = exp(Q - V)``.

    q: (9, N) with a finite END row. Returns V (N,). With ``normalise=False`` ``exp_out`` holds the
    unnormalised ``exp(Q - max_a Q)`` (the stationary sweeps before the last need only V).
    """
    q_max = q.max(axis=0)                                             # N (finite: END is finite)
    np.subtract(q, q_max, out=exp_out)
    np.exp(exp_out, out=exp_out)                                      # exp(Q - max) in (0, 1], 0 for -inf
    total = exp_out.sum(axis=0)                                       # N, >= 1
    if normalise:
        exp_out /= total
    return q_max + np.log(total)


def soft_value_iteration(reward, goal_reward, n_iters, *, time_dependent=False) -> SoftValueIteration:
    """Alg. 1 of the paper (stationary) or its exact finite-horizon form; Eq. (4) ``pi = exp(Q - V)``.

    ``Q(s, END) = R_goal(s)``, ``Q(s, a) = R(s) + V(T(s, a))``, ``V = logsumexp_a Q`` (module docstring).
    There is no backward pass here: the MaxEnt gradient of the plan likelihood needs only the
    forward visitation (``expected_svf``, ``maxent_nll``).

    Inputs:
        reward:      (B, H, W) float, R(s), finite (rewards <= 0 keep V bounded; any finite value works).
        goal_reward: (B, H, W) float, R_goal(s), the reward of ending the plan at s.
        n_iters:     int >= 1, N sweeps (stationary) or the horizon T (time-dependent).
        time_dependent: False -> the paper's stationary policy; True -> exact per-step policies.
    Returns:
        SoftValueIteration(q, v, policy): stationary (B, 9, H, W), (B, H, W), (B, 9, H, W);
        time-dependent (T, B, 9, H, W), (T, B, H, W), (T, B, 9, H, W). ``q`` and ``policy`` are views
        of action-major memory (``mdp`` docstring); ``np.ascontiguousarray`` gives a (B, 9, H, W) copy.
    Raises ValueError on wrong shapes, NaN / inf rewards or a non-positive ``n_iters``.
    """
    where = "soft_value_iteration"
    reward, goal_reward = check_reward_maps(reward, goal_reward, where)
    n_iters = check_count(n_iters, "n_iters", where)
    batch, height, width = reward.shape
    slabs = _move_slabs(shift_maps(height, width), batch, height, width)
    reward = reward.reshape(-1)                                       # B*H*W, the flat layout
    goal_reward = goal_reward.reshape(-1)
    size = reward.size

    if time_dependent:
        q = np.full((n_iters, N_ACTIONS, size), -np.inf)
        v = np.empty((n_iters, size))
        policy = np.empty_like(q)
        q[:, END] = goal_reward
        v[-1] = goal_reward                        # last decision: only END is possible
        policy[-1] = 0.0
        policy[-1, END] = 1.0
        for t in range(n_iters - 2, -1, -1):       # backwards in time: Q_t from V_{t+1}
            _bellman_backup(reward, v[t + 1], q[t], slabs, (batch, height, width))
            v[t] = _soft_max_over_actions(q[t], policy[t])
        grids = (n_iters, N_ACTIONS, batch, height, width)
        return SoftValueIteration(np.moveaxis(q.reshape(grids), 1, 2), v.reshape(n_iters, batch, height, width),
                                  np.moveaxis(policy.reshape(grids), 1, 2))

    q = np.full((N_ACTIONS, size), -np.inf)
    q[END] = goal_reward
    policy = np.empty_like(q)
    v = None                                       # V = -inf: the first sweep leaves every move at -inf
    for i in range(n_iters):
        if v is not None:
            _bellman_backup(reward, v, q, slabs, (batch, height, width))
        v = _soft_max_over_actions(q, policy, normalise=(i == n_iters - 1))
    grids = (N_ACTIONS, batch, height, width)
    return SoftValueIteration(np.moveaxis(q.reshape(grids), 0, 1), v.reshape(batch, height, width),
                              np.moveaxis(policy.reshape(grids), 0, 1))
