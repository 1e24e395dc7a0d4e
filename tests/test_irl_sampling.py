"""goirl_ref.irl.sampling: sampled plan frequencies converge to expected_svf; lengths and padding."""
import numpy as np
import pytest

from goirl_ref.irl import expected_svf, sample_plans, soft_value_iteration

N_SAMPLES = 20000
Z_MAX = 5.0         # tolerance: 5 standard errors per cell (se floored at one count, 1 / L)


def plan_counts(cells, lengths, shape):
    """(B, L, horizon, 2) plans -> per-plan moves from each cell (B, L, H*W) and final-cell one-hot."""
    batch, n, horizon, _ = cells.shape
    flat = cells[..., 0] * shape[1] + cells[..., 1]                              # B, L, horizon
    moving = np.arange(horizon) < (lengths[..., None] - 1)
    moves = np.zeros((batch, n, shape[0] * shape[1]))
    b, l, t = np.nonzero(moving)
    np.add.at(moves, (b, l, flat[b, l, t]), 1.0)
    final = np.zeros_like(moves)
    bb, ll = np.indices((batch, n))
    final[bb, ll, flat[bb, ll, lengths - 1]] = 1.0
    return moves, final


@pytest.mark.parametrize("time_dependent,n_iters,horizon", [(False, 6, 6), (False, 9, 5), (True, 6, 6),
                                                            (True, 8, 5)])
def test_sample_frequencies_match_expected_svf(time_dependent, n_iters, horizon):
    rng = np.random.default_rng(7)
    shape = (5, 6)
    reward = -4.0 * rng.random((2,) + shape)       # a step cost above log(branching): plans of all lengths
    goal = -1.0 * rng.random((2,) + shape)
    policy = soft_value_iteration(reward, goal, n_iters, time_dependent=time_dependent).policy
    start = np.array([[2, 2], [0, 5]])
    svf, goal_svf = expected_svf(policy, start, horizon)
    cells, lengths = sample_plans(policy, start, horizon, N_SAMPLES, rng)
    moves, final = plan_counts(cells, lengths, shape)

    emp_svf = moves.mean(axis=1)
    se_svf = np.sqrt(np.maximum(moves.var(axis=1), 1.0 / N_SAMPLES) / N_SAMPLES)
    z_svf = np.abs(emp_svf - svf.reshape(2, -1)) / se_svf
    p = goal_svf.reshape(2, -1)
    se_goal = np.sqrt(np.maximum(p * (1 - p), 1.0 / N_SAMPLES) / N_SAMPLES)
    z_goal = np.abs(final.mean(axis=1) - p) / se_goal
    print(f"max |z|: svf {z_svf.max():.2f}, goal_svf {z_goal.max():.2f} over {z_svf.size} cells")
    assert z_svf.max() < Z_MAX and z_goal.max() < Z_MAX
    # cells the policy cannot reach are never visited
    assert np.all(moves.sum(axis=1)[svf.reshape(2, -1) == 0] == 0)
    assert np.all(final.sum(axis=1)[p == 0] == 0)
    # mean plan length = 1 + expected number of moves
    np.testing.assert_allclose(lengths.mean(axis=1), 1 + svf.sum(axis=(1, 2)),
                               atol=Z_MAX * lengths.std(axis=1).max() / np.sqrt(N_SAMPLES))


def test_lengths_padding_and_connectivity(rng):
    shape, horizon, n = (4, 7), 9, 500
    policy = soft_value_iteration(-4 * rng.random((3,) + shape), -rng.random((3,) + shape), horizon).policy
    start = np.array([[0, 0], [3, 6], [1, 3]])
    cells, lengths = sample_plans(policy, start, horizon, n, rng)
    assert cells.shape == (3, n, horizon, 2) and cells.dtype == np.int64
    assert lengths.shape == (3, n) and lengths.dtype == np.int64
    assert lengths.min() >= 1 and lengths.max() == horizon and lengths.min() < horizon
    np.testing.assert_array_equal(cells[:, :, 0], np.broadcast_to(start[:, None], (3, n, 2)))
    assert np.all((cells >= 0) & (cells < np.array(shape)))
    step = np.abs(np.diff(cells, axis=2)).max(axis=-1)                      # B, L, horizon-1
    inside_plan = np.arange(horizon - 1) < (lengths[..., None] - 1)
    assert np.all(step[inside_plan] == 1)                                    # 8-connected moves
    final = np.take_along_axis(cells, (lengths - 1)[..., None, None].repeat(2, -1), axis=2)
    padding = np.arange(horizon)[None, None, :, None] >= lengths[..., None, None]
    np.testing.assert_array_equal(np.where(padding, cells, final), np.broadcast_to(final, cells.shape))


def test_one_rng_call_per_step_and_determinism():
    policy = soft_value_iteration(-np.ones((2, 3, 3)), -np.ones((2, 3, 3)), 4).policy
    start = np.array([[1, 1], [0, 0]])
    a = sample_plans(policy, start, 4, 10, np.random.default_rng(3))
    rng = np.random.default_rng(3)
    b = sample_plans(policy, start, 4, 10, rng)
    np.testing.assert_array_equal(a[0], b[0])
    reference = np.random.default_rng(3)
    for _ in range(3):                                 # horizon - 1 draws of shape (B, L)
        reference.random((2, 10))
    assert rng.random() == reference.random()


def test_deterministic_policies():
    policy = np.zeros((1, 9, 1, 4))
    policy[0, 4, 0, :3] = 1.0                          # always move right, END at the edge
    policy[0, 8, 0, 3] = 1.0
    cells, lengths = sample_plans(policy, np.array([[0, 1]]), 6, 3, np.random.default_rng(0))
    np.testing.assert_array_equal(lengths, [[3, 3, 3]])
    np.testing.assert_array_equal(cells[0, 0, :, 1], [1, 2, 3, 3, 3, 3])
    cells, lengths = sample_plans(policy, np.array([[0, 0]]), 2, 2, np.random.default_rng(0))
    np.testing.assert_array_equal(lengths, [[2, 2]])   # forced END at the horizon
    np.testing.assert_array_equal(cells[0, :, :, 1], [[0, 1], [0, 1]])


@pytest.mark.parametrize("time_dependent", [False, True])
def test_rewards_down_to_minus_1e4(rng, time_dependent):
    reward = np.stack([-1e4 * rng.random((6, 6)), np.zeros((6, 6))])
    goal = np.stack([-1e4 * rng.random((6, 6)), np.full((6, 6), -1e4)])
    policy = soft_value_iteration(reward, goal, 8, time_dependent=time_dependent).policy
    cells, lengths = sample_plans(policy, np.array([[2, 2], [5, 5]]), 8, 200, rng)
    assert np.all((cells >= 0) & (cells < 6)) and lengths.min() >= 1 and lengths.max() <= 8


def test_bad_input_raises_value_error(rng):
    policy = soft_value_iteration(-np.ones((2, 3, 3)), -np.ones((2, 3, 3)), 3).policy
    start = np.array([[1, 1], [0, 0]])
    with pytest.raises(ValueError, match="rng must be a np.random.Generator"):
        sample_plans(policy, start, 3, 5, 0)
    with pytest.raises(ValueError, match="n_samples must be >= 1"):
        sample_plans(policy, start, 3, 0, rng)
    with pytest.raises(ValueError, match=r"start\[0\] = \(-1, 1\) is outside"):
        sample_plans(policy, np.array([[-1, 1], [0, 0]]), 3, 5, rng)
    with pytest.raises(ValueError, match="sum to 1"):
        sample_plans(np.full_like(policy, np.nan), start, 3, 5, rng)
