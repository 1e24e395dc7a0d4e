"""Expected state visitation frequencies (SVF): the forward pass of MaxEnt IRL.

Ziebart et al. 2008, Alg. 1 forward pass, in the paper's notation (Sec. 3.4, the ``E[mu]`` of Eq. (3)).
Let ``D_t(s)`` be the probability that the plan is at ``s`` after ``t`` moves and has not ended yet:

    D_0 = onehot(start)
    goal_svf(s) += D_t(s) pi_t(END | s)                         the plan ends at s
    svf(s)      += D_t(s) (1 - pi_t(END | s))                  a move is taken from s
    D_{t+1}(s') = sum_{s, a: T(s, a) = s'} D_t(s) pi_t(a | s)

``pi_t`` is ``policy[t]`` for a time-dependent policy and the same ``policy`` at every step for the
stationary one. A plan holds at most ``horizon`` states: at the last state (``t = horizon - 1``) the
mass still moving is forced to END, ``goal_svf += D_{horizon-1}``. Hence ``goal_svf`` sums to 1 and
``svf`` sums to the expected number of moves, ``E[M] - 1``.

Why these are the MaxEnt gradients: with the time-dependent policy and ``horizon = T``,
``log P(tau) = sum_{t<M} R(s_t) + R_goal(s_M) - V_T(s_1)``. Differentiating
``V_T(s_1) = log sum_tau exp(R(tau))`` gives ``dV_T(s_1)/dR(s) = E[# moves from s] = svf(s)`` and
``dV_T(s_1)/dR_goal(s) = P(plan ends at s) = goal_svf(s)``, so ``-d log P(demo)/dR = svf - mu_D``
(Eq. (3), sign for descent). ``maxent_nll`` uses exactly this. The recursion above *is* reverse-mode
differentiation of the value iteration: ``dV_t(s)/dQ_t(s, a) = pi_t(a|s)`` and ``Q_t(s, a) = R(s) +
V_{t+1}(T(s, a))`` passes the adjoint on unchanged, so the adjoint of ``V`` after ``t`` decisions is
``D_t`` and ``R(s)`` collects ``sum_t D_t(s) (1 - pi_t(END|s))``.

Shifting the moving mass is one contiguous slab add per move on the action-major flat layout,
``d_next[source + o_a] += flow[a, source]`` (``mdp`` docstring); the cells of a slab whose move leaves
the grid add exact zeros because the policy there is exactly 0 (``expected_svf`` checks this).
"""
from __future__ import annotations

import numpy as np

from .mdp import END, N_ACTIONS, check_count, check_policy, check_start, flat_shift, shift_maps


def expected_svf_flat(flat_policy, time_dependent, start, horizon, grid_shape):
    """Unchecked core of ``expected_svf`` on the action-major flat layout (``mdp`` docstring); public
    for ``maxent_nll``, which already holds the policy in this layout.

    flat_policy: (9, B*H*W) or (T, 9, B*H*W) (``mdp.action_major``); grid_shape (B, H, W).
    Stationary shortcut: ``pi`` does not depend on t, so ``svf = (sum_{t<horizon-1} D_t) (1 - pi(END))``
    and ``goal_svf = (sum_{t<horizon-1} D_t) pi(END) + D_{horizon-1}``: the loop only pushes mass.
    """
    batch, height, width = grid_shape
    size = batch * height * width
    maps = shift_maps(height, width)
    slabs = [flat_shift(offset, size) for offset in maps.offset]
    svf = np.zeros(size)
    goal_svf = np.zeros(size)
    moving_total = np.zeros(size)                                       # sum_t D_t (stationary)
    mass = np.zeros(size)                                               # D_t over all B grids
    mass[(np.arange(batch) * height + start[:, 0]) * width + start[:, 1]] = 1.0
    flow = np.empty((N_ACTIONS, size))                                  # D_t(s) pi_t(a | s)
    for t in range(horizon - 1):
        pi = flat_policy[t] if time_dependent else flat_policy          # 9, B*H*W
        np.multiply(pi, mass, out=flow)
        if time_dependent:
            goal_svf += flow[END]
            svf += mass - flow[END]
        else:
            moving_total += mass
        mass.fill(0.0)
        for a, (src, dst) in enumerate(slabs):                          # 8 moves; cells where a move
            np.add(mass[dst], flow[a, src], out=mass[dst])              # leaves the grid add exact 0
    if not time_dependent:
        svf = moving_total * flat_policy[:END].sum(axis=0)
        goal_svf = moving_total * flat_policy[END]
    goal_svf += mass                                                    # the plan is full: forced END
    return svf.reshape(grid_shape), goal_svf.reshape(grid_shape)


def expected_svf(policy, start, horizon):
    """Expected state visitation of the MaxEnt policy (Eq. (3)'s ``E[mu]``), with the forcing rule.

    ``svf[s]`` = expected number of MOVES taken from ``s``; ``goal_svf[s]`` = probability that the plan
    ends at ``s``. A plan holds at most ``horizon`` states; mass still moving at the last state is
    forced to END (module docstring), so ``goal_svf.sum((1, 2)) == 1``. No backward pass: ``svf`` and
    ``goal_svf`` are themselves the gradient of ``V(start)`` with respect to ``R`` and ``R_goal``.

    Inputs:
        policy:  (B, 9, H, W) stationary or (T, B, 9, H, W) time-dependent (``T >= horizon``), as
                 returned by ``soft_value_iteration``.
        start:   (B, 2) int cells (row, col) on the grid, the plan's first state.
        horizon: int >= 1, the maximum number of states of a plan.
    Returns:
        svf (B, H, W), goal_svf (B, H, W).
    Raises ValueError on a malformed policy, a start outside the grid, or a bad horizon.
    """
    where = "expected_svf"
    horizon = check_count(horizon, "horizon", where)
    flat_policy, time_dependent = check_policy(policy, where, horizon)
    grid_shape = np.shape(policy)[-4:-3] + np.shape(policy)[-2:]                 # B, H, W
    start = check_start(start, grid_shape[0], grid_shape[1:], where)
    return expected_svf_flat(flat_policy, time_dependent, start, horizon, grid_shape)
