"""goirl_ref.irl.value_iteration: Alg. 1 and the exact time-dependent form, checked by brute force."""
import numpy as np
import pytest

from goirl_ref.irl import END, soft_value_iteration
from irl_oracles import enumerate_plans, plan_scores, policy_product


def random_rewards(rng, batch, height, width, scale=1.0):
    return -scale * rng.random((batch, height, width)), -scale * rng.random((batch, height, width)) - 0.5


CASES = [((3, 3), 1), ((3, 3), 3), ((4, 4), 2), ((4, 4), 4), ((3, 4), 4)]


@pytest.mark.parametrize("shape,horizon", CASES)
def test_time_dependent_plan_probability_is_exp_score_over_z(rng, shape, horizon):
    """Eq. (2): with the exact policy, the product of policy entries along any plan is exp(R(tau)) / Z."""
    reward, goal = random_rewards(rng, 2, *shape, scale=1.5)
    vi = soft_value_iteration(reward, goal, horizon, time_dependent=True)
    for b, start in enumerate([(1, 1), (0, shape[1] - 1)]):
        cells, lengths = enumerate_plans(shape, start, horizon)
        scores = plan_scores(reward[b], goal[b], cells, lengths)
        log_z = np.logaddexp.reduce(scores)
        probs = policy_product(vi.policy[:, b], cells, lengths, horizon)
        np.testing.assert_allclose(probs, np.exp(scores - log_z), rtol=1e-12, atol=0)
        np.testing.assert_allclose(vi.v[0, b][start], log_z, rtol=1e-13)   # V_T(s_1) = log Z


@pytest.mark.parametrize("shape,horizon", CASES)
@pytest.mark.parametrize("n_iters_extra", [0, 2])
def test_stationary_plan_probabilities_sum_to_one(rng, shape, horizon, n_iters_extra):
    """Stationary policy: product of entries (forced END at a full plan) is a distribution over plans."""
    reward, goal = random_rewards(rng, 1, *shape)
    vi = soft_value_iteration(reward, goal, horizon + n_iters_extra)
    cells, lengths = enumerate_plans(shape, (1, 1), horizon)
    probs = policy_product(vi.policy[0], cells, lengths, horizon)
    assert probs.min() > 0
    np.testing.assert_allclose(probs.sum(), 1.0, rtol=1e-13)


def test_v_after_i_sweeps_is_log_partition_of_plans_with_at_most_i_states(rng):
    reward, goal = random_rewards(rng, 1, 3, 4)
    for n_iters in (1, 2, 3):
        vi = soft_value_iteration(reward, goal, n_iters)
        for start in [(0, 0), (1, 2), (2, 3)]:
            cells, lengths = enumerate_plans((3, 4), start, n_iters)
            log_z = np.logaddexp.reduce(plan_scores(reward[0], goal[0], cells, lengths))
            np.testing.assert_allclose(vi.v[0][start], log_z, rtol=1e-13)


def test_policy_is_exp_q_minus_v_and_invalid_moves_are_exactly_zero(rng):
    reward, goal = random_rewards(rng, 3, 5, 4)
    for time_dependent in (False, True):
        vi = soft_value_iteration(reward, goal, 6, time_dependent=time_dependent)
        axis = -3
        np.testing.assert_allclose(vi.policy, np.exp(vi.q - np.expand_dims(vi.v, axis)), rtol=1e-13, atol=1e-300)
        np.testing.assert_allclose(vi.policy.sum(axis=axis), 1.0, rtol=1e-14)
        pi = vi.policy[0] if time_dependent else vi.policy
        # corner (0, 0): the moves with d_row = -1 or d_col = -1 leave the grid (actions 0, 1, 2, 3, 5)
        assert np.all(pi[:, [0, 1, 2, 3, 5], 0, 0] == 0.0)
        assert np.all(pi[:, [4, 6, 7, END], 0, 0] > 0.0)
        # last row: moves with d_row = +1 leave the grid
        assert np.all(pi[:, [5, 6, 7], -1, :] == 0.0)
        assert np.all(np.isneginf(vi.q[..., [5, 6, 7], -1, :]))


def test_time_dependent_first_step_equals_stationary_and_last_step_is_end(rng):
    reward, goal = random_rewards(rng, 2, 6, 7)
    for n_iters in (1, 2, 5, 9):
        stationary = soft_value_iteration(reward, goal, n_iters)
        exact = soft_value_iteration(reward, goal, n_iters, time_dependent=True)
        assert exact.policy.shape == (n_iters, 2, 9, 6, 7)
        np.testing.assert_array_equal(exact.policy[0], stationary.policy)
        np.testing.assert_array_equal(exact.v[0], stationary.v)
        np.testing.assert_array_equal(exact.policy[-1, :, END], 1.0)
        np.testing.assert_array_equal(exact.v[-1], goal)
        if n_iters > 2:   # the later decisions differ: the stationary policy is an approximation
            assert np.abs(exact.policy[1] - stationary.policy).max() > 1e-3


@pytest.mark.parametrize("time_dependent", [False, True])
def test_rewards_down_to_minus_1e4_stay_finite(rng, time_dependent):
    reward = np.concatenate([-1e4 * rng.random((1, 6, 6)), np.full((1, 6, 6), -1e4), np.zeros((1, 6, 6))])
    goal = np.concatenate([-1e4 * rng.random((1, 6, 6)), np.zeros((1, 6, 6)), np.full((1, 6, 6), -1e4)])
    with np.errstate(invalid="raise", over="raise", divide="raise"):   # no NaN, no overflow, no log(0)
        vi = soft_value_iteration(reward, goal, 12, time_dependent=time_dependent)
    assert np.all(np.isfinite(vi.policy)) and np.all(np.isfinite(vi.v))
    np.testing.assert_allclose(vi.policy.sum(axis=-3), 1.0, rtol=1e-14)


def test_bad_input_raises_value_error():
    good = np.zeros((2, 3, 3))
    with pytest.raises(ValueError, match=r"reward must have shape \(B, H, W\)"):
        soft_value_iteration(np.zeros((3, 3)), np.zeros((3, 3)), 3)
    with pytest.raises(ValueError, match="reward holds NaN"):
        soft_value_iteration(np.full((2, 3, 3), np.nan), good, 3)
    with pytest.raises(ValueError, match="goal_reward holds NaN or inf"):
        soft_value_iteration(good, np.full((2, 3, 3), -np.inf), 3)
    with pytest.raises(ValueError, match="same shape"):
        soft_value_iteration(good, np.zeros((1, 3, 3)), 3)
    with pytest.raises(ValueError, match="n_iters must be >= 1"):
        soft_value_iteration(good, good, 0)
    with pytest.raises(ValueError, match="n_iters must be an int"):
        soft_value_iteration(good, good, 2.5)
