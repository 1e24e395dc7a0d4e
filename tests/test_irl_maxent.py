"""goirl_ref.irl.maxent: the NLL by brute force, the MaxEnt gradient by torch autograd."""
import numpy as np
import pytest

from goirl_ref.irl import (END, maxent_nll, pad_plans, plan_log_prob, sample_plans,
                           soft_value_iteration)
from gradcheck import assert_close, numerical_grad, rel_error
from irl_oracles import (enumerate_plans, plan_scores, policy_product, torch_plan_nll,
                         torch_value_iteration, visitation_of_plans)

# Relative difference ||paper gradient - autograd|| / ||autograd|| of the stationary variant on the
# setting of test_stationary_gradient_is_an_approximation: 0.426 at the rng fixture's seed (0.36-0.51
# over seeds 0-4 on 5x6 / 8x8 grids); the asserted range:
STATIONARY_GAP_RANGE = (0.25, 0.65)


@pytest.mark.parametrize("shape,horizon", [((3, 3), 1), ((3, 3), 3), ((3, 3), 4), ((4, 4), 2), ((4, 4), 4)])
@pytest.mark.parametrize("time_dependent", [False, True])
def test_nll_and_gradient_equal_brute_force(rng, shape, horizon, time_dependent):
    """Every plan from the start as a demo: nll == -log P(plan), d_reward == E[mu] - mu_D."""
    reward1, goal1 = -1.5 * rng.random(shape), -1.5 * rng.random(shape)
    start = (1, 2) if shape[1] > 3 else (1, 1)
    cells, lengths = enumerate_plans(shape, start, horizon)
    n_plans = len(cells)
    reward = np.broadcast_to(reward1, (n_plans,) + shape)
    goal = np.broadcast_to(goal1, (n_plans,) + shape)
    nll, d_reward, d_goal = maxent_nll(reward, goal, cells, lengths, horizon, horizon,
                                       time_dependent=time_dependent)
    scores = plan_scores(reward1, goal1, cells, lengths)
    if time_dependent:       # Eq. (2): P = exp(R(tau)) / Z
        log_p = scores - np.logaddexp.reduce(scores)
    else:                    # product of the stationary policy entries
        log_p = np.log(policy_product(soft_value_iteration(reward1[None], goal1[None], horizon).policy[0],
                                      cells, lengths, horizon))
    np.testing.assert_allclose(nll, -log_p, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(np.exp(-nll).sum(), 1.0, rtol=1e-12)
    moves, final = visitation_of_plans(cells, lengths, shape)
    p = np.exp(log_p)
    np.testing.assert_allclose(d_reward, np.tensordot(p, moves, 1)[None] - moves, rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(d_goal, np.tensordot(p, final, 1)[None] - final, rtol=1e-11, atol=1e-13)


def demo_batch(rng, batch, shape, horizon):
    """Random rewards and demos sampled from a different (random) reward, so mu_D != E[mu]."""
    reward = -3.0 * rng.random((batch,) + shape)
    goal = -1.0 * rng.random((batch,) + shape)
    other = soft_value_iteration(-4.0 * rng.random((batch,) + shape), -rng.random((batch,) + shape),
                                 horizon).policy
    start = np.stack([rng.integers(0, shape[0], batch), rng.integers(0, shape[1], batch)], axis=1)
    cells, lengths = sample_plans(other, start, horizon, 50, rng)
    # demos of mixed lengths: the shortest sampled plan for even b, the longest for odd b
    pick = np.where(np.arange(batch) % 2 == 0, lengths.argmin(axis=1), lengths.argmax(axis=1))
    return reward, goal, cells[np.arange(batch), pick], lengths[np.arange(batch), pick]


def torch_nll(torch, reward, goal_reward, cells, lengths, horizon, time_dependent):
    qs, vs = torch_value_iteration(torch, reward, goal_reward, horizon, time_dependent)
    return torch_plan_nll(torch, qs, vs, cells, lengths, horizon)


def autograd(torch, reward, goal, cells, lengths, horizon, time_dependent, dout):
    """nll and dout-weighted gradients by torch autograd through the unrolled value iteration."""
    r = torch.tensor(reward, requires_grad=True)
    g = torch.tensor(goal, requires_grad=True)
    nll = torch_nll(torch, r, g, cells, lengths, horizon, time_dependent)
    nll.backward(torch.tensor(dout))
    return nll.detach().numpy(), r.grad.numpy(), g.grad.numpy()


def test_time_dependent_gradient_equals_autograd(torch, rng):
    """Eq. (3): E[mu] - mu_D is the exact gradient of the time-dependent NLL (rtol 1e-10)."""
    batch, shape, horizon = 4, (5, 6), 7
    reward, goal, cells, lengths = demo_batch(rng, batch, shape, horizon)
    assert lengths.min() < horizon and lengths.max() == horizon     # ended and forced demos both
    dout = rng.standard_normal(batch)
    nll, d_reward, d_goal = maxent_nll(reward, goal, cells, lengths, horizon, horizon, time_dependent=True)
    t_nll, t_reward, t_goal = autograd(torch, reward, goal, cells, lengths, horizon, True, dout)
    assert_close(nll, t_nll, name="nll")
    assert_close(dout[:, None, None] * d_reward, t_reward, name="d_reward")
    assert_close(dout[:, None, None] * d_goal, t_goal, name="d_goal")


def test_time_dependent_gradient_equals_finite_differences(rng):
    shape, horizon = (3, 4), 4
    reward, goal, cells, lengths = demo_batch(rng, 2, shape, horizon)
    dout = rng.uniform(0.5, 1.5, 2) * np.array([1.0, -1.0])      # random, not tiny
    _, d_reward, d_goal = maxent_nll(reward, goal, cells, lengths, horizon, horizon, time_dependent=True)
    nll_of_reward = lambda r: maxent_nll(r, goal, cells, lengths, horizon, horizon, time_dependent=True)[0]
    nll_of_goal = lambda g: maxent_nll(reward, g, cells, lengths, horizon, horizon, time_dependent=True)[0]
    assert rel_error(dout[:, None, None] * d_reward, numerical_grad(nll_of_reward, reward, dout, h=1e-5)) < 1e-7
    assert rel_error(dout[:, None, None] * d_goal, numerical_grad(nll_of_goal, goal, dout, h=1e-5)) < 1e-7


def test_stationary_gradient_is_an_approximation(torch, rng):
    """The paper's gradient (stationary SVF) vs autograd of the stationary NLL: measured, not equal."""
    batch, shape, horizon = 4, (5, 6), 7
    reward, goal, cells, lengths = demo_batch(rng, batch, shape, horizon)
    dout = np.ones(batch)
    nll, d_reward, d_goal = maxent_nll(reward, goal, cells, lengths, horizon, horizon)
    t_nll, t_reward, t_goal = autograd(torch, reward, goal, cells, lengths, horizon, False, dout)
    assert_close(nll, t_nll, name="stationary nll")               # same objective ...
    paper = np.concatenate([d_reward.ravel(), d_goal.ravel()])
    exact = np.concatenate([t_reward.ravel(), t_goal.ravel()])
    gap = np.linalg.norm(paper - exact) / np.linalg.norm(exact)   # ... but not its exact gradient
    cosine = paper @ exact / (np.linalg.norm(paper) * np.linalg.norm(exact))
    print(f"stationary: relative gradient difference {gap:.4f}, cosine {cosine:.4f}")
    assert STATIONARY_GAP_RANGE[0] < gap < STATIONARY_GAP_RANGE[1]
    assert cosine > 0.8                                           # still a descent direction


def test_plan_log_prob_matches_nll_and_handles_extra_axes(rng):
    reward, goal = -rng.random((2, 4, 5)), -rng.random((2, 4, 5))
    vi = soft_value_iteration(reward, goal, 5, time_dependent=True)
    cells, lengths = sample_plans(vi.policy, np.array([[0, 0], [3, 4]]), 5, 6, rng)
    log_p = plan_log_prob(vi, cells, lengths, 5)                  # (B, L)
    assert log_p.shape == (2, 6) and np.all(log_p <= 0)
    nll, _, _ = maxent_nll(reward, goal, cells[:, 2], lengths[:, 2], 5, 5, time_dependent=True)
    np.testing.assert_allclose(-nll, log_p[:, 2], rtol=1e-13)
    # telescoped form: log P = sum_{t<M} R(s_t) + R_goal(s_M) - V_T(s_1)
    b, m = 1, lengths[1, 0]
    plan = cells[1, 0]
    expected = sum(reward[b][tuple(s)] for s in plan[:m - 1]) + goal[b][tuple(plan[m - 1])] - vi.v[0, b][tuple(plan[0])]
    np.testing.assert_allclose(log_p[1, 0], expected, rtol=1e-12)


def test_padding_is_ignored(rng):
    reward, goal = -rng.random((1, 4, 4)), -rng.random((1, 4, 4))
    cells, lengths = pad_plans([np.array([[0, 0], [1, 1]])], 4)
    garbage = cells.copy()
    garbage[0, 2:] = [[9, -3], [0, 3]]
    for time_dependent in (False, True):
        a = maxent_nll(reward, goal, cells, lengths, 4, 4, time_dependent=time_dependent)
        b = maxent_nll(reward, goal, garbage, lengths, 4, 4, time_dependent=time_dependent)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("time_dependent", [False, True])
def test_rewards_down_to_minus_1e4(rng, time_dependent):
    shape, horizon = (6, 6), 8
    reward = np.stack([-1e4 * rng.random(shape), np.full(shape, -1e4), np.zeros(shape)])
    goal = np.stack([-1e4 * rng.random(shape), np.zeros(shape), np.full(shape, -1e4)])
    cells, lengths = pad_plans([np.array([[0, 0], [1, 1], [2, 2]]), np.array([[3, 3], [3, 4]]),
                                np.array([[5, 5], [4, 4], [3, 3]])], horizon)
    with np.errstate(invalid="raise", over="raise", divide="raise"):
        nll, d_reward, d_goal = maxent_nll(reward, goal, cells, lengths, horizon, horizon,
                                           time_dependent=time_dependent)
    assert np.all(np.isfinite(nll)) and np.all(np.isfinite(d_reward)) and np.all(np.isfinite(d_goal))
    assert np.all(nll >= 0)
    np.testing.assert_allclose(d_goal.sum(axis=(1, 2)), 0.0, atol=1e-12)   # sum E[mu_goal] = sum mu_D_goal = 1


def test_bad_input_raises_value_error(rng):
    reward, goal = -rng.random((2, 4, 4)), -rng.random((2, 4, 4))
    cells, lengths = pad_plans([np.array([[0, 0], [1, 1]]), np.array([[2, 2]])], 4)
    with pytest.raises(ValueError, match="not 8-connected"):
        jump = cells.copy()
        jump[0, 1] = [2, 2]
        maxent_nll(reward, goal, jump, lengths, 4, 4)
    with pytest.raises(ValueError, match="not 8-connected"):
        stay = cells.copy()
        stay[0, 1] = [0, 0]
        maxent_nll(reward, goal, stay, lengths, 4, 4)
    with pytest.raises(ValueError, match=r"lengths must lie in \[1, horizon = 4\]"):
        maxent_nll(reward, goal, cells, np.array([0, 1]), 4, 4)
    with pytest.raises(ValueError, match=r"lengths must lie in \[1, horizon = 4\]"):
        maxent_nll(reward, goal, cells, np.array([5, 1]), 4, 4)
    with pytest.raises(ValueError, match="outside the 4 x 4 grid"):
        off = cells.copy()
        off[1, 0] = [4, 0]
        maxent_nll(reward, goal, off, lengths, 4, 4)
    with pytest.raises(ValueError, match="reward holds NaN"):
        maxent_nll(np.full((2, 4, 4), np.nan), goal, cells, lengths, 4, 4)
    with pytest.raises(ValueError, match="n_iters == horizon"):
        maxent_nll(reward, goal, cells, lengths, 6, 4, time_dependent=True)
    with pytest.raises(ValueError, match=r"demo_cells must have shape \(B, horizon, 2\)"):
        maxent_nll(reward, goal, cells[:1], lengths[:1], 4, 4)
    with pytest.raises(ValueError, match=r"\(B, horizon, 2\) = \(B, 5, 2\)"):
        maxent_nll(reward, goal, cells, lengths, 5, 5)
    with pytest.raises(ValueError, match="integer"):
        maxent_nll(reward, goal, cells.astype(float), lengths, 4, 4)
