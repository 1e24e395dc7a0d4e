"""Plan anchors (Stage2Config.plan_anchor): polyline points by arc length, and the anchored decoder."""
import numpy as np
import pytest

from goirl_ref.decoder.anchor import anchor_fractions, plan_anchors, polyline_at_fractions
from goirl_ref.decoder.bezier import bezier_forward
from goirl_ref.decoder.proposal import init_proposal, n_points_of, proposal_forward
from goirl_ref.irl.grid import Grid


def test_polyline_at_fractions_hand_computed():
    # an L-shaped polyline of length 4 + 2 = 6, padded by a repeated last point
    line = np.array([[[0.0, 0.0], [4.0, 0.0], [4.0, 2.0], [4.0, 2.0]]])
    got = polyline_at_fractions(line, np.array([0.0, 0.25, 0.5, 2 / 3, 5 / 6, 1.0]))
    want = [[0, 0], [1.5, 0], [3, 0], [4, 0], [4, 1], [4, 2]]
    np.testing.assert_allclose(got[0], want, atol=1e-12)
    # a zero-length polyline (a plan that ends where it starts) stays at its first point
    still = polyline_at_fractions(np.zeros((1, 3, 2)) + 7.0, np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(still, 7.0)
    with pytest.raises(ValueError, match="fractions"):
        polyline_at_fractions(line, np.array([1.5]))


def test_plan_anchors_start_at_the_agent_and_follow_the_cells():
    grid = Grid.centered(25, 4.0)                      # the agent (origin) sits at the centre of cell (12, 12)
    cells = np.array([[12, 12], [12, 13], [12, 14], [13, 15], [13, 15]])   # 4 valid states, one padded
    anchors = plan_anchors(cells[None, None], np.array([[4]]), grid, n_points=3, bezier=True)
    length = 8.0 + np.hypot(4.0, 4.0)
    # half-way (6.83 m) lies on the straight part; 3/4 of the way lies on the diagonal segment
    np.testing.assert_allclose(anchors[0, 0], [[0, 0], [length / 2, 0], [12, 4]], atol=1e-12)
    diag = 0.75 * length - 8.0
    three_quarters = plan_anchors(cells[None, None], np.array([[4]]), grid, n_points=5, bezier=True)[0, 0, 3]
    np.testing.assert_allclose(three_quarters, [8 + diag / np.sqrt(2), diag / np.sqrt(2)], atol=1e-12)
    # the padded states do not move the end: a length-2 plan ends at its second cell
    short = plan_anchors(cells[None, None], np.array([[2]]), grid, n_points=3, bezier=True)
    np.testing.assert_allclose(short[0, 0, -1], [4.0, 0.0])
    assert np.allclose(anchor_fractions(4, bezier=False), [0.25, 0.5, 0.75, 1.0])


@pytest.mark.parametrize("recurrent", [True, False])
def test_a_straight_plan_decodes_to_a_straight_trajectory_at_the_plan_speed(rng, recurrent):
    """Untrained anchored decoder (zero residual layer): the Bezier curve of equally spaced control
    points on a line is that line at constant speed, reaching the plan's last cell at t_f."""
    grid = Grid.centered(25, 4.0)
    t_f, n = 30, 5
    cells = np.array([[12, 12 + j] for j in range(7)])                     # 6 cells = 24 m along +x
    n_points = n_points_of(n, t_f, True)
    anchors = plan_anchors(cells[None, None], np.array([[7]]), grid, n_points, bezier=True)
    params = init_proposal(rng, 5, 6, 8, 8, 8, n_points, recurrent=recurrent, anchored=True)
    mask = np.ones((1, 7), bool)
    (proposals, points), _ = proposal_forward(rng.normal(size=(1, 7, 6)), mask, rng.normal(size=(1, 5)), params,
                                              n_points=n_points, t_f=t_f, bezier=True, recurrent=recurrent,
                                              position_scale=50.0, anchors=anchors.reshape(1, n_points, 2))
    np.testing.assert_allclose(points[0, 0], anchors[0, 0], atol=1e-12)
    speed = 24.0 / t_f                                                     # metres per step
    want = np.stack([speed * np.arange(1, t_f + 1), np.zeros(t_f)], axis=-1)
    np.testing.assert_allclose(proposals[0, 0], want, atol=1e-12)
    np.testing.assert_allclose(bezier_forward(points, t_f)[0], proposals, atol=1e-12)


def test_anchors_shape_is_checked(rng):
    params = init_proposal(rng, 5, 6, 8, 8, 8, 4, anchored=True)
    with pytest.raises(ValueError, match="anchors"):
        proposal_forward(rng.normal(size=(2, 3, 6)), np.ones((2, 3), bool), rng.normal(size=(1, 5)), params,
                         n_points=4, t_f=6, bezier=True, recurrent=True, position_scale=12.0,
                         anchors=np.zeros((2, 3, 2)))
