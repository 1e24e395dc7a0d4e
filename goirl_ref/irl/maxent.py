"""The MaxEnt IRL objective: demonstration NLL and its gradient (Sec. 3.4, Eq. (2) and Eq. (3)).

Eq. (2): ``P(tau) = exp(R(tau)) / Z``. For a plan ``s_1..s_M`` (M <= horizon) on our MDP the score is
``R(tau) = sum_{t<M} R(s_t) + R_goal(s_M)`` and, with the exact (time-dependent) policy and
``T = n_iters = horizon``, ``log Z = V_T(s_1)``. The negative log-likelihood is written for both
policies as a sum over the plan's decisions,

    nll = - sum_{t < M} log pi_t(a_t | s_t)       a_t = the move s_t -> s_{t+1}, a_M = END,

where the END at a full plan (``M = horizon``) is forced and contributes 0. With the time-dependent
policy the sum telescopes (``log pi_t(a|s) = R(s) + V_{T-t-1}(s') - V_{T-t}(s)``) to
``nll = V_T(s_1) - sum_{t<M} R(s_t) - R_goal(s_M)``.

Eq. (3), the MaxEnt gradient (``nabla L_D = (mu_D - E[mu]) nabla R``): differentiating the telescoped
nll, ``d nll / d R(s) = dV_T(s_1)/dR(s) - mu_D(s)`` with ``mu_D(s)`` = number of moves the demo takes
from ``s``; ``V_T(s_1) = log sum_tau exp R(tau)`` gives ``dV_T(s_1)/dR(s) = sum_tau P(tau) #moves from
s in tau = svf(s)``, the expected SVF of the forward pass. Likewise ``d nll / d R_goal(s) =
goal_svf(s) - [s_M = s]``. So

    d_reward = E[mu] - mu_D,      d_goal = E[mu_goal] - mu_D_goal          (sign for descent)

is the exact gradient of ``nll`` in the time-dependent variant (tests check it against autograd at
rtol 1e-10). In the stationary variant (the paper's Alg. 1) ``pi`` is the first-step policy used at
every step; the same expression, with the SVF of that policy, is the paper's approximation and not the
exact derivative of its nll (the tutorial measures the gap). Gradients are per scenario: row ``b`` is
the gradient of ``nll[b]``.
"""
from __future__ import annotations

import numpy as np

from .mdp import END, action_major, action_of_step, check_count, check_reward_maps
from .svf import expected_svf_flat
from .value_iteration import SoftValueIteration, soft_value_iteration


def check_plans(cells, lengths, horizon, grid_shape, where, name="demo_cells"):
    """Validate plans padded like ``sample_plans``: cells (B, *S, horizon, 2) int, lengths (B, *S).

    Every state ``t < length`` must lie on the grid and consecutive states must be 8-connected
    neighbours; entries after the end are ignored. Returns (cells int64, lengths int64, actions) with
    ``actions`` (B, *S, horizon) int: the move from state t to t+1 for ``t < length - 1``, END after.
    """
    cells = np.asarray(cells)
    lengths = np.asarray(lengths)
    if cells.ndim < 3 or cells.shape[-2:] != (horizon, 2):
        raise ValueError(f"{where}: {name} must have shape (B, horizon, 2) = (B, {horizon}, 2), got {cells.shape}")
    if cells.dtype.kind not in "iu":
        raise ValueError(f"{where}: {name} must hold integer (row, col) cells, got dtype {cells.dtype}")
    if lengths.shape != cells.shape[:-2]:
        raise ValueError(f"{where}: lengths must have shape {cells.shape[:-2]} (one per plan), got {lengths.shape}")
    if lengths.dtype.kind not in "iu":
        raise ValueError(f"{where}: lengths must be integers, got dtype {lengths.dtype}")
    if lengths.size and (lengths.min() < 1 or lengths.max() > horizon):
        raise ValueError(f"{where}: lengths must lie in [1, horizon = {horizon}], got range "
                         f"[{lengths.min()}, {lengths.max()}]")
    cells = cells.astype(np.int64)
    lengths = lengths.astype(np.int64)
    step = np.arange(horizon)
    # read every state t >= length as the final state, so padding can hold anything
    index = np.minimum(step, lengths[..., None] - 1)                            # ..., horizon
    cells = np.take_along_axis(cells, index[..., None], axis=-2)
    height, width = grid_shape
    inside = ((cells[..., 0] >= 0) & (cells[..., 0] < height) & (cells[..., 1] >= 0) & (cells[..., 1] < width))
    if not inside.all():
        first = tuple(int(i) for i in np.argwhere(~inside)[0])
        raise ValueError(f"{where}: {name}{list(first)} = {tuple(int(x) for x in cells[first])} is outside "
                         f"the {height} x {width} grid")
    moving = step[:-1] < lengths[..., None] - 1                                 # ..., horizon-1
    delta = np.diff(cells, axis=-2)                                             # ..., horizon-1, 2
    jump = moving & (np.abs(delta).max(axis=-1) != 1)
    if jump.any():
        first = tuple(int(i) for i in np.argwhere(jump)[0])
        raise ValueError(f"{where}: {name}: states {first[-1]} and {first[-1] + 1} of plan {list(first[:-1])} "
                         f"are not 8-connected neighbours (step {tuple(int(x) for x in delta[first])}; "
                         f"each plan step must move to one of the 8 adjacent cells)")
    actions = np.full(cells.shape[:-1], END, dtype=np.int64)
    actions[..., :-1] = np.where(moving, action_of_step(delta), END)
    return cells, lengths, actions


def _plan_log_prob(vi, cells, lengths, actions, horizon):
    """Unchecked core of ``plan_log_prob`` (plans already checked by ``check_plans``)."""
    batch = cells.shape[0]
    b = np.arange(batch).reshape((batch,) + (1,) * (cells.ndim - 2))            # B, 1, .., 1
    rows, cols = cells[..., 0], cells[..., 1]                                   # B, *S, horizon
    if vi.policy.ndim == 5:                                                     # time-dependent
        t = np.arange(horizon)
        log_pi = vi.q[t, b, actions, rows, cols] - vi.v[t, b, rows, cols]
    else:
        log_pi = vi.q[b, actions, rows, cols] - vi.v[b, rows, cols]
    decided = np.arange(horizon) < np.minimum(lengths, horizon - 1)[..., None]   # drops a forced END
    return np.where(decided, log_pi, 0.0).sum(axis=-1)


def plan_log_prob(vi: SoftValueIteration, cells, lengths, horizon):
    """``log P(plan) = sum_{t<M} log pi_t(a_t | s_t)`` under a ``soft_value_iteration`` result.

    ``a_t`` is the move ``s_t -> s_{t+1}`` and ``a_M = END``; the END of a full plan (``M = horizon``)
    is forced and contributes 0, so over all plans of at most ``horizon`` states the probabilities sum
    to 1 (stationary and time-dependent alike). With the time-dependent policy and ``T = horizon`` this
    is Eq. (2) exactly, ``R(tau) - V_T(s_1)``. ``log pi = Q - V`` is read from ``vi`` (no log of a
    rounded probability).

    Inputs:
        vi:      ``soft_value_iteration`` result for (B, H, W) rewards.
        cells:   (B, *S, horizon, 2) int, plans padded like ``sample_plans`` output (any extra axes S).
        lengths: (B, *S) int in [1, horizon].
        horizon: int, <= T for a time-dependent ``vi``.
    Returns:
        (B, *S) float log-probabilities.
    """
    where = "plan_log_prob"
    horizon = check_count(horizon, "horizon", where)
    if vi.policy.ndim == 5 and vi.q.shape[0] < horizon:
        raise ValueError(f"{where}: the time-dependent policy covers T = {vi.q.shape[0]} decisions, "
                         f"fewer than horizon = {horizon}")
    batch, height, width = vi.v.shape[-3:]
    cells, lengths, actions = check_plans(cells, lengths, horizon, (height, width), where, "cells")
    if cells.shape[0] != batch:
        raise ValueError(f"{where}: cells holds {cells.shape[0]} scenarios, the value iteration {batch}")
    return _plan_log_prob(vi, cells, lengths, actions, horizon)


def demo_visitation(cells, lengths, grid_shape):
    """Demonstration visitation, the ``mu_D`` of Eq. (3).

    Inputs: cells (B, horizon, 2) int and lengths (B,) int, checked by ``check_plans``; grid_shape (H, W).
    Returns: mu_D (B, H, W) = number of moves the demo takes from each cell;
             mu_D_goal (B, H, W) = one-hot of the demo's final state.
    """
    batch, horizon = cells.shape[:2]
    height, width = grid_shape
    flat = (np.arange(batch)[:, None] * height + cells[..., 0]) * width + cells[..., 1]   # B, horizon
    moving = np.arange(horizon) < lengths[:, None] - 1
    size = batch * height * width
    mu = np.bincount(flat[moving], minlength=size).astype(np.float64)
    mu_goal = np.bincount(flat[np.arange(batch), lengths - 1], minlength=size).astype(np.float64)
    return mu.reshape(batch, height, width), mu_goal.reshape(batch, height, width)


def maxent_nll(reward, goal_reward, demo_cells, demo_lengths, n_iters, horizon, *, time_dependent=False):
    """MaxEnt demonstration NLL and its gradient, Eq. (2) / Eq. (3): ``d_reward = E[mu] - mu_D``.

    Runs ``soft_value_iteration`` (Alg. 1, or the exact time-dependent form), reads the demo's
    ``-sum log pi`` (module docstring) and the forward SVF of the same policy with the forcing rule.

    Inputs:
        reward, goal_reward: (B, H, W) float, finite.
        demo_cells:   (B, horizon, 2) int, padded like ``sample_plans``; ``demo_cells[:, 0]`` is the start.
        demo_lengths: (B,) int in [1, horizon], states in the demo including the final one.
        n_iters:      int, value-iteration sweeps N (time-dependent: must equal ``horizon``, the exact T).
        horizon:      int, the maximum number of states of a plan.
        time_dependent: False -> the paper's stationary policy; True -> the exact finite-horizon one.
    Returns:
        nll (B,), d_reward (B, H, W) = E[mu] - mu_D, d_goal (B, H, W) = E[mu_goal] - mu_D_goal.
    Raises ValueError on bad shapes, NaN / inf rewards, demo cells off the grid or not 8-connected,
    lengths outside [1, horizon], or ``n_iters != horizon`` in the time-dependent variant.
    """
    where = "maxent_nll"
    n_iters = check_count(n_iters, "n_iters", where)
    horizon = check_count(horizon, "horizon", where)
    if time_dependent and n_iters != horizon:
        raise ValueError(f"{where}: the exact time-dependent objective needs n_iters == horizon "
                         f"(the finite horizon T), got n_iters = {n_iters}, horizon = {horizon}")
    reward, goal_reward = check_reward_maps(reward, goal_reward, where)
    batch, height, width = reward.shape
    demo_cells = np.asarray(demo_cells)
    if demo_cells.shape[:1] != (batch,) or np.asarray(demo_lengths).shape != (batch,):
        raise ValueError(f"{where}: demo_cells must have shape (B, horizon, 2) = ({batch}, {horizon}, 2) and "
                         f"demo_lengths (B,) = ({batch},), got {demo_cells.shape} and "
                         f"{np.asarray(demo_lengths).shape}")
    cells, lengths, actions = check_plans(demo_cells, demo_lengths, horizon, (height, width), where)

    vi = soft_value_iteration(reward, goal_reward, n_iters, time_dependent=time_dependent)
    nll = -_plan_log_prob(vi, cells, lengths, actions, horizon)
    svf, goal_svf = expected_svf_flat(action_major(vi.policy), time_dependent, cells[:, 0], horizon, reward.shape)
    mu_demo, mu_demo_goal = demo_visitation(cells, lengths, (height, width))
    return nll, svf - mu_demo, goal_svf - mu_demo_goal
