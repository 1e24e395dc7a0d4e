"""goirl_ref.irl.mdp: the action set, the transition as shifts, and the shared input checks."""
import numpy as np
import pytest

from goirl_ref.irl import END, MOVES, N_ACTIONS, action_of_step, shift_maps
from goirl_ref.irl.mdp import action_major, check_policy, check_reward_maps, check_start, flat_shift


def test_action_set_is_the_documented_one():
    assert MOVES.tolist() == [[-1, -1], [-1, 0], [-1, 1], [0, -1], [0, 1], [1, -1], [1, 0], [1, 1]]
    assert MOVES.dtype.kind == "i" and END == 8 and N_ACTIONS == 9
    assert not MOVES.flags.writeable


def test_action_of_step_inverts_moves():
    assert action_of_step(MOVES).tolist() == list(range(8))


@pytest.mark.parametrize("shape", [(1, 1), (1, 4), (4, 1), (2, 2), (3, 3), (4, 6)])
def test_shift_maps_match_moves(shape):
    height, width = shape
    maps = shift_maps(height, width)
    rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    batch = 3
    size = batch * height * width
    for a, (dr, dc) in enumerate(MOVES):
        nr, nc = rows + dr, cols + dc
        inside = (nr >= 0) & (nr < height) & (nc >= 0) & (nc < width)
        np.testing.assert_array_equal(maps.valid[a], inside)
        assert maps.offset[a] == dr * width + dc
        # a move is invalid exactly on its edge row / edge column
        on_edge = np.zeros(shape, dtype=bool)
        if maps.edge_row[a] is not None:
            on_edge[maps.edge_row[a], :] = True
        if maps.edge_col[a] is not None:
            on_edge[:, maps.edge_col[a]] = True
        np.testing.assert_array_equal(on_edge, ~inside)
        # on the batch-flat index, every valid move of every grid lies in the slab, shifted by the offset
        src, dst = flat_shift(maps.offset[a], size)
        flat = np.arange(size)
        assert len(flat[src]) == len(flat[dst])
        np.testing.assert_array_equal(flat[dst] - flat[src], maps.offset[a])
        b, r, c = np.nonzero(np.broadcast_to(inside, (batch,) + shape))
        source_cells = (b * height + r) * width + c
        target_cells = (b * height + r + dr) * width + c + dc
        in_slab = np.zeros(size, dtype=bool)
        in_slab[src] = True
        assert in_slab[source_cells].all()
        np.testing.assert_array_equal(source_cells + maps.offset[a], target_cells)
        flat_next = (nr * width + nc)[inside]
        np.testing.assert_array_equal(maps.next_index[:, a].reshape(height, width)[inside], flat_next)
    assert maps.valid[END].all()
    np.testing.assert_array_equal(maps.next_index[:, END], np.arange(height * width))


def test_action_major_layout(rng):
    from goirl_ref.irl import soft_value_iteration

    vi = soft_value_iteration(-rng.random((2, 3, 4)), -rng.random((2, 3, 4)), 3)
    flat = action_major(vi.policy)
    assert flat.shape == (9, 24) and np.shares_memory(flat, vi.policy)      # no copy
    np.testing.assert_array_equal(flat.reshape(9, 2, 3, 4), vi.policy.transpose(1, 0, 2, 3))
    contiguous = np.ascontiguousarray(vi.policy)
    np.testing.assert_array_equal(action_major(contiguous), flat)
    td = soft_value_iteration(-rng.random((2, 3, 4)), -rng.random((2, 3, 4)), 3, time_dependent=True)
    assert action_major(td.policy).shape == (3, 9, 24) and np.shares_memory(action_major(td.policy), td.policy)


def test_checks_raise_clear_errors():
    good = np.zeros((2, 3, 4))
    with pytest.raises(ValueError, match="reward must have shape"):
        check_reward_maps(np.zeros((3, 4)), np.zeros((3, 4)), "f")
    with pytest.raises(ValueError, match="same shape"):
        check_reward_maps(good, np.zeros((2, 3, 5)), "f")
    with pytest.raises(ValueError, match="goal_reward holds NaN"):
        check_reward_maps(good, np.full((2, 3, 4), np.nan), "f")
    with pytest.raises(ValueError, match="outside the 3 x 4 grid"):
        check_start(np.array([[0, 0], [3, 0]]), 2, (3, 4), "f")
    with pytest.raises(ValueError, match="start must have shape"):
        check_start(np.array([0, 0]), 2, (3, 4), "f")
    with pytest.raises(ValueError, match="integer"):
        check_start(np.array([[0.5, 0.0], [1.0, 1.0]]), 2, (3, 4), "f")
    policy = np.zeros((2, 9, 3, 4))
    policy[:, END] = 1.0
    check_policy(policy, "f", 5)
    with pytest.raises(ValueError, match="sum to 1"):
        check_policy(policy * 0.5, "f", 5)
    bad = policy.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        check_policy(bad, "f", 5)
    with pytest.raises(ValueError, match="fewer than horizon"):
        check_policy(policy[None].repeat(3, axis=0), "f", 5)
    with pytest.raises(ValueError, match=r"\(B, 9, H, W\)"):
        check_policy(np.ones((2, 8, 3, 4)), "f", 5)
    leaving = policy.copy()
    leaving[1, END, 0, 3], leaving[1, 4, 0, 3] = 0.5, 0.5          # move right from the last column
    with pytest.raises(ValueError, match=r"move 4 \(0, 1\) where it leaves the grid"):
        check_policy(leaving, "f", 5)
