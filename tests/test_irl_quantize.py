"""goirl_ref.irl.quantize: trajectories -> 8-connected plans (hypothesis properties + hand cases)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from goirl_ref.irl import Grid, pad_plans, quantize_trajectory


def centres(grid, cells):
    return grid.center_of(np.array(cells))


GRID = Grid(6, 8, 2.0, (-8.0, -6.0))      # 6 rows (y in [-6, 6)), 8 columns (x in [-8, 8)), 2 m cells


def test_straight_skip_is_filled():
    path = quantize_trajectory(centres(GRID, [(1, 0), (1, 3)]), GRID)
    np.testing.assert_array_equal(path, [(1, 0), (1, 1), (1, 2), (1, 3)])


def test_oblique_skip_is_an_8_connected_line():
    path = quantize_trajectory(centres(GRID, [(0, 0), (1, 2), (4, 3)]), GRID)
    np.testing.assert_array_equal(path, [(0, 0), (1, 1), (1, 2), (2, 2), (3, 3), (4, 3)])


def test_standing_still_and_jitter_collapse():
    still = centres(GRID, [(2, 2)] * 5) + np.linspace(-0.4, 0.4, 10).reshape(5, 2)
    np.testing.assert_array_equal(quantize_trajectory(still, GRID), [(2, 2)])
    jitter = centres(GRID, [(2, 2), (2, 3), (2, 2), (2, 3), (2, 2), (2, 3)])
    np.testing.assert_array_equal(quantize_trajectory(jitter, GRID), [(2, 2), (2, 3)])


def test_loops_are_erased():
    # A B C B D: the loop B C B is erased
    path = quantize_trajectory(centres(GRID, [(0, 0), (0, 1), (1, 2), (0, 1), (0, 2)]), GRID)
    np.testing.assert_array_equal(path, [(0, 0), (0, 1), (0, 2)])
    # returning to the start erases everything before the return
    path = quantize_trajectory(centres(GRID, [(3, 3), (3, 4), (4, 4), (3, 3), (2, 3)]), GRID)
    np.testing.assert_array_equal(path, [(3, 3), (2, 3)])


def test_path_is_cut_where_it_leaves_the_grid():
    xy = np.array([[1.0, 1.0], [5.0, 1.0], [11.0, 1.0], [3.0, 1.0]])   # out through x = 8, then back in
    path = quantize_trajectory(xy, GRID)
    np.testing.assert_array_equal(path, [(3, 4), (3, 5), (3, 6), (3, 7)])


def test_single_point_and_invalid_input():
    np.testing.assert_array_equal(quantize_trajectory(np.array([[0.5, 0.5]]), GRID), [(3, 4)])
    with pytest.raises(ValueError, match="current position .* outside the 6 x 8 grid"):
        quantize_trajectory(np.array([[9.0, 0.0], [0.0, 0.0]]), GRID)
    with pytest.raises(ValueError, match="NaN or inf"):
        quantize_trajectory(np.array([[0.0, 0.0], [np.nan, 0.0]]), GRID)
    with pytest.raises(ValueError, match=r"shape \(M, 2\)"):
        quantize_trajectory(np.zeros((3, 3)), GRID)
    with pytest.raises(ValueError, match=r"shape \(M, 2\)"):
        quantize_trajectory(np.zeros((0, 2)), GRID)
    with pytest.raises(ValueError, match="must be a goirl_ref.irl.Grid"):
        quantize_trajectory(np.zeros((2, 2)), (6, 8))


coordinate = st.floats(-30.0, 30.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(height=st.integers(1, 9), width=st.integers(1, 9), resolution=st.sampled_from([0.5, 1.0, 4.0]),
       start=st.tuples(st.floats(0.0, 0.999), st.floats(0.0, 0.999)),
       future=st.lists(st.tuples(coordinate, coordinate), min_size=0, max_size=12))
def test_quantized_path_properties(height, width, resolution, start, future):
    grid = Grid(height, width, resolution, (-0.5 * width * resolution, -0.5 * height * resolution))
    x0, y0 = grid.origin
    start_xy = (x0 + start[0] * width * resolution, y0 + start[1] * height * resolution)
    xy = np.array([start_xy] + [(x0 + width * resolution * (0.5 + fx / 30), y0 + height * resolution * (0.5 + fy / 30))
                                for fx, fy in future])
    path = quantize_trajectory(xy, grid)
    cells = grid.cell_of(xy)
    assert path.ndim == 2 and path.shape[1] == 2 and path.dtype == np.int64 and len(path) >= 1
    np.testing.assert_array_equal(path[0], cells[0])                          # starts at the agent's cell
    assert grid.inside(path).all()                                            # inside the grid
    assert np.all(np.abs(np.diff(path, axis=0)).max(axis=1) == 1)            # 8-connected, no stay
    assert len(np.unique(path, axis=0)) == len(path)                         # no cell twice
    outside = ~grid.inside(cells)
    if outside.any():                                                         # cut at the border
        r, c = path[-1]
        assert r in (0, height - 1) or c in (0, width - 1)
        # the cut happens at the first exit: every point before it is within the path's reach
        first_out = np.argmax(outside)
        assert len(path) <= 1 + np.abs(np.diff(cells[:first_out + 1], axis=0)).max(axis=1, initial=0).sum()
    else:
        np.testing.assert_array_equal(path[-1], cells[-1])                   # ends at the last point


def test_pad_plans():
    cells, lengths = pad_plans([np.array([[0, 0], [0, 1], [1, 2]]), np.array([[3, 3]]),
                                np.array([[0, 0], [1, 1], [2, 2], [3, 3], [4, 4]])], horizon=4)
    np.testing.assert_array_equal(lengths, [3, 1, 4])
    np.testing.assert_array_equal(cells[0], [[0, 0], [0, 1], [1, 2], [1, 2]])
    np.testing.assert_array_equal(cells[1], [[3, 3]] * 4)
    np.testing.assert_array_equal(cells[2], [[0, 0], [1, 1], [2, 2], [3, 3]])
    with pytest.raises(ValueError, match="horizon must be an int >= 1"):
        pad_plans([np.array([[0, 0]])], 0)
    with pytest.raises(ValueError, match=r"plans\[1\] must be an \(M, 2\) int array"):
        pad_plans([np.array([[0, 0]]), np.zeros((2, 2))], 3)
    with pytest.raises(ValueError, match="plans is empty"):
        pad_plans([], 3)
