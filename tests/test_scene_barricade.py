"""Barricade placement on the junction arm the ground truth enters, and the mass-entering measure."""
import numpy as np
import pytest

from goirl_ref.scene.barricade import arm_barricade, mass_entering
from goirl_ref.scene.scenario import LaneSegment, MapData, Scenario

SQUARE = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])


def test_mass_entering_counts_modes_with_any_point_inside():
    inside = np.array([[-1.0, 1.0], [1.0, 1.0], [3.0, 1.0]])          # passes through the square
    outside = np.array([[-1.0, 5.0], [1.0, 5.0], [3.0, 5.0]])
    pred = np.stack([inside, outside, inside])[None]                   # 1,3,3,2
    prob = np.array([[0.2, 0.5, 0.3]])
    np.testing.assert_allclose(mass_entering(pred, prob, SQUARE), [0.5])
    assert mass_entering(pred[0], prob[0] * 10, SQUARE) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="pred"):
        mass_entering(pred, prob[:, :2], SQUARE)


def _lane(i, pts, junction=False, pre=(), suc=()):
    pts = np.asarray(pts, dtype=np.float64)
    n = np.array([0.0, 1.0])
    return LaneSegment(i, pts, pts + 1.75 * n, pts - 1.75 * n, list(pre), list(suc), None, None, junction)


def _left_turn_scene(future_turns=True):
    """Approach along +x to a junction box at x in [0, 10], then a left arm going +y from (10, 10)."""
    xs = np.linspace(-40, 0, 41)
    approach = np.stack([xs, np.zeros_like(xs)], 1)
    arc_t = np.linspace(0, np.pi / 2, 16)
    turn = np.stack([10 * np.sin(arc_t), 10 - 10 * np.cos(arc_t)], 1)
    ys = np.linspace(10, 50, 41)
    arm = np.stack([np.full_like(ys, 10.0), ys], 1)
    lanes = {1: _lane(1, approach, suc=[2]), 2: _lane(2, turn, True, [1], [3]), 3: _lane(3, arm, pre=[2])}
    # focal: 20 steps of history on the approach, 30 future steps along the turn and the arm
    path = np.concatenate([approach, turn[1:], arm[1:]])
    arclen = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    s = 20.0 + 1.0 * np.arange(50) if future_turns else 20.0 + 0.4 * np.arange(50)
    pos = np.stack([np.interp(s, arclen, path[:, 0]), np.interp(s, arclen, path[:, 1])], 1)
    t = 0.1 * np.arange(50)
    return Scenario("toy", pos[None], np.ones((1, 50), bool), np.zeros((1, 50)), np.zeros((1, 50, 2)),
                    ["f"], ["vehicle"], np.array([3]), 0, 20, t, MapData(lanes, [SQUARE]))


def test_arm_barricade_covers_the_later_ground_truth_and_spares_the_approach():
    from matplotlib.path import Path
    scene = _left_turn_scene()
    poly = arm_barricade(scene)
    assert poly.ndim == 2 and poly.shape[1] == 2 and len(poly) >= 6
    fut = scene.positions[0, 20:]
    inside = Path(poly).contains_points(fut)
    # future arc length 29 m from s = 40 (junction entry at s = 40): the corridor starts at half of it
    np.testing.assert_array_equal(inside, np.arange(30) >= 15)
    assert not Path(poly).contains_points(scene.positions[0, :20]).any()     # history stays free
    # about one lane wide: a point 2.5 m to the side of the arm is inside, one 3.5 m away is not
    end = fut[-1]
    assert Path(poly).contains_points([end + [2.5, 0.0]])[0]
    assert not Path(poly).contains_points([end + [3.5, 0.0]])[0]


def test_no_barricade_when_the_truth_never_leaves_the_approach():
    assert arm_barricade(_left_turn_scene(future_turns=False)) is None
