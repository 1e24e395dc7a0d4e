"""goirl_ref.irl.svf: expected visitation == the expectation over every enumerated plan."""
import numpy as np
import pytest

from goirl_ref.irl import END, expected_svf, soft_value_iteration
from irl_oracles import enumerate_plans, policy_product, visitation_of_plans


@pytest.mark.parametrize("shape,horizon,n_iters", [((3, 3), 1, 1), ((3, 3), 3, 3), ((4, 4), 4, 4),
                                                   ((4, 4), 3, 5), ((3, 4), 4, 2)])
@pytest.mark.parametrize("time_dependent", [False, True])
def test_svf_equals_enumerated_expectation(rng, shape, horizon, n_iters, time_dependent):
    if time_dependent and n_iters < horizon:
        n_iters = horizon                          # a time-dependent policy must cover the horizon
    reward = -1.5 * rng.random((2,) + shape)
    goal = -1.5 * rng.random((2,) + shape)
    vi = soft_value_iteration(reward, goal, n_iters, time_dependent=time_dependent)
    start = np.array([[1, 1], [0, shape[1] - 1]])
    svf, goal_svf = expected_svf(vi.policy, start, horizon)
    for b in range(2):
        cells, lengths = enumerate_plans(shape, start[b], horizon)
        pi = vi.policy[:, b] if time_dependent else vi.policy[b]
        probs = policy_product(pi, cells, lengths, horizon)
        np.testing.assert_allclose(probs.sum(), 1.0, rtol=1e-13)
        moves, final = visitation_of_plans(cells, lengths, shape)
        np.testing.assert_allclose(svf[b], np.tensordot(probs, moves, 1), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(goal_svf[b], np.tensordot(probs, final, 1), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(goal_svf.sum(axis=(1, 2)), 1.0, rtol=1e-13)


def test_forcing_rule_puts_the_moving_mass_at_the_horizon_into_goal_svf():
    # a policy that never ends: every plan is forced to END at its horizon-th state
    policy = np.zeros((1, 9, 1, 5))
    policy[0, 4, 0, :4] = 1.0          # move right (0, +1) ...
    policy[0, 3, 0, 4] = 1.0           # ... and left at the right edge
    svf, goal_svf = expected_svf(policy, np.array([[0, 0]]), 3)
    np.testing.assert_array_equal(goal_svf[0, 0], [0, 0, 1, 0, 0])
    np.testing.assert_array_equal(svf[0, 0], [1, 1, 0, 0, 0])
    svf, goal_svf = expected_svf(policy, np.array([[0, 0]]), 1)
    np.testing.assert_array_equal(goal_svf[0, 0], [1, 0, 0, 0, 0])
    np.testing.assert_array_equal(svf, 0.0)
    svf, goal_svf = expected_svf(policy, np.array([[0, 3]]), 4)   # 3 -> 4 -> 3 -> 4 (revisits count)
    np.testing.assert_array_equal(svf[0, 0], [0, 0, 0, 2, 1])
    np.testing.assert_array_equal(goal_svf[0, 0], [0, 0, 0, 0, 1])


def test_svf_total_is_expected_number_of_moves(rng):
    reward, goal = -rng.random((3, 5, 6)), -rng.random((3, 5, 6))
    vi = soft_value_iteration(reward, goal, 7, time_dependent=True)
    start = np.array([[0, 0], [2, 3], [4, 5]])
    svf, goal_svf = expected_svf(vi.policy, start, 7)
    assert np.all(svf >= 0) and np.all(goal_svf >= 0)
    assert np.all(svf.sum(axis=(1, 2)) <= 6 + 1e-12)
    np.testing.assert_allclose(goal_svf.sum(axis=(1, 2)), 1.0, rtol=1e-13)


@pytest.mark.parametrize("time_dependent", [False, True])
def test_rewards_down_to_minus_1e4_give_finite_svf(rng, time_dependent):
    reward = np.stack([-1e4 * rng.random((7, 7)), np.full((7, 7), -1e4), np.zeros((7, 7))])
    goal = np.stack([-1e4 * rng.random((7, 7)), np.zeros((7, 7)), np.full((7, 7), -1e4)])
    vi = soft_value_iteration(reward, goal, 10, time_dependent=time_dependent)
    with np.errstate(invalid="raise", over="raise", divide="raise"):
        svf, goal_svf = expected_svf(vi.policy, np.array([[3, 3], [0, 0], [6, 2]]), 10)
    assert np.all(np.isfinite(svf)) and np.all(np.isfinite(goal_svf))
    np.testing.assert_allclose(goal_svf.sum(axis=(1, 2)), 1.0, rtol=1e-12)
    assert goal_svf[1, 0, 0] == 1.0            # R = -1e4 everywhere, R_goal = 0: stop at once
    # R = 0, R_goal = -1e4: every plan scores -1e4 alike, so the plans with 10 states, which outnumber
    # the shorter ones several times over, carry most of the mass
    assert 8.5 < svf[2].sum() <= 9.0


def test_bad_input_raises_value_error(rng):
    vi = soft_value_iteration(-rng.random((2, 4, 4)), -rng.random((2, 4, 4)), 4, time_dependent=True)
    start = np.array([[0, 0], [1, 1]])
    with pytest.raises(ValueError, match=r"start\[1\] = \(1, 4\) is outside the 4 x 4 grid"):
        expected_svf(vi.policy, np.array([[0, 0], [1, 4]]), 4)
    with pytest.raises(ValueError, match="start must have shape"):
        expected_svf(vi.policy, start[:1], 4)
    with pytest.raises(ValueError, match="fewer than horizon = 5"):
        expected_svf(vi.policy, start, 5)
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        expected_svf(vi.policy, start, 0)
    bad = vi.policy[0].copy()
    bad[1, END, 2, 2] = np.nan
    with pytest.raises(ValueError, match="policy must be finite and sum to 1"):
        expected_svf(bad, start, 3)
    with pytest.raises(ValueError, match="policy must have shape"):
        expected_svf(vi.policy[0, :, :8], start, 3)
