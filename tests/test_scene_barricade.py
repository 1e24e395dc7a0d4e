"""Barricades: lane routes, the exit-arm block and its qualification on a hand-built T junction, the
measures and the junction test set."""
import numpy as np
import pytest
from matplotlib.path import Path

from goirl_ref.irl.grid import Grid
from goirl_ref.scene.barricade import (
    arm_barricade, barricade_case, barricade_measures, block, divergence, follows, lane_routes, mass_entering,
)
from goirl_ref.scene.barricade_data import junction_barricade_set
from goirl_ref.scene.preprocess import preprocess
from goirl_ref.scene.scenario import LaneSegment, MapData, Scenario

SQUARE = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])


def distance_to_polygon(points, polygon) -> np.ndarray:
    """(M,) distance of each point to the polygon's boundary, 0 inside: an oracle independent of the
    vertex distance ``barricade_case`` keeps its clearance with."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    a, b = polygon, np.roll(polygon, -1, axis=0)                               # edges a -> b
    ab = b - a
    t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab ** 2).sum(-1), 1e-12), 0, 1)
    d = np.hypot(*(points[:, None] - a[None] - t[..., None] * ab[None]).transpose(2, 0, 1)).min(axis=1)
    return np.where(Path(polygon).contains_points(points), 0.0, d)


def test_distance_to_polygon_by_hand():
    d = distance_to_polygon([[1.0, 1.0], [3.0, 1.0], [5.0, 6.0]], SQUARE)
    np.testing.assert_allclose(d, [0.0, 1.0, 5.0])                    # inside, beside an edge, off a corner


def test_mass_entering_counts_modes_with_any_point_inside():
    inside = np.array([[-1.0, 1.0], [1.0, 1.0], [3.0, 1.0]])          # passes through the square
    outside = np.array([[-1.0, 5.0], [1.0, 5.0], [3.0, 5.0]])
    pred = np.stack([inside, outside, inside])[None]                   # 1,3,3,2
    prob = np.array([[0.2, 0.5, 0.3]])
    np.testing.assert_allclose(mass_entering(pred, prob, SQUARE), [0.5])
    assert mass_entering(pred[0], prob[0] * 10, SQUARE) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="pred"):
        mass_entering(pred, prob[:, :2], SQUARE)


# ------------------------------------------------------------------------------ a hand-built T

def _line(a, b, n=None):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = n or int(np.ceil(np.hypot(*(b - a)))) + 1
    return a + (b - a) * np.linspace(0, 1, n)[:, None]


def _lane(i, c, junction=False, suc=()):
    t = np.gradient(c, axis=0)
    n = np.stack([-t[:, 1], t[:, 0]], 1) / np.hypot(*t.T)[:, None]
    return LaneSegment(i, c, c + 1.75 * n, c - 1.75 * n, [], list(suc), None, None, junction)


def _t_map():
    """Through road along x (median y = 0), a side arm going +y (median x = 10) from y = 8.

    Eastbound: approach 1 (x -60..0) -> straight connector 2 (0..20) -> exit 4 (20..80); left connector
    3 from (0, -1.75) to (11.75, 8) -> northbound 5 (y 8..60). Westbound 6 (80..20) and 7 (0..-60),
    southbound 8 on the arm (60..8), not linked. Drivable: both road strips and the junction box.
    """
    tt = np.linspace(0, 1, 25)[:, None]
    p0, p1, p2, p3 = map(np.array, ([0, -1.75], [7, -1.75], [11.75, 2], [11.75, 8]))
    left = (1 - tt) ** 3 * p0 + 3 * (1 - tt) ** 2 * tt * p1 + 3 * (1 - tt) * tt ** 2 * p2 + tt ** 3 * p3
    lanes = {1: _lane(1, _line([-60, -1.75], [0, -1.75]), suc=[2, 3]),
             2: _lane(2, _line([0, -1.75], [20, -1.75]), True, [4]),
             3: _lane(3, left, True, [5]),
             4: _lane(4, _line([20, -1.75], [80, -1.75])),
             5: _lane(5, _line([11.75, 8], [11.75, 60])),
             6: _lane(6, _line([80, 1.75], [20, 1.75])),
             7: _lane(7, _line([0, 1.75], [-60, 1.75])),
             8: _lane(8, _line([8.25, 60], [8.25, 8]))}
    box = lambda x0, x1, y0, y1: np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)   # noqa: E731
    return MapData(lanes, [box(-60, 80, -4, 4), box(5.5, 14.5, 4, 60), box(0, 20, -4, 9)])


def _t_scene(turn=True, speed=10.0, x_now=-10.0):
    """The focal drives east on lane 1 (present at ``x_now``), then left (``turn``) or straight."""
    route = [_t_map().lanes[i].centerline for i in ((1, 3, 5) if turn else (1, 2, 4))]
    path = np.concatenate([route[0], route[1][1:], route[2][1:]])
    arc = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    s = (x_now + 60.0) + speed * 0.1 * (np.arange(50) - 19)
    pos = np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], 1)
    vel = np.gradient(pos, axis=0) / 0.1
    return Scenario("T", pos[None], np.ones((1, 50), bool), np.zeros((1, 50)), vel[None], ["f"], ["vehicle"],
                    np.array([3]), 0, 20, 0.1 * np.arange(50), _t_map())


def test_lane_routes_and_the_divergence_point():
    routes = lane_routes(_t_scene(), 60.0)
    assert sorted(r.lanes for r in routes) == [(1, 2, 4), (1, 3, 5)]
    for r in routes:
        assert r.arclength[-1] == pytest.approx(60.0, abs=1.0)        # cut at max_length
        np.testing.assert_allclose(r.points[0], [-10.0, -1.75], atol=0.6)   # starts at the agent
    m, s_div = divergence(routes)
    assert m == 1 and s_div == pytest.approx(10.0, abs=0.6)           # the end of lane 1, 10 m ahead
    assert divergence(lane_routes(_t_scene(), 5.0)) == (1, np.inf)   # one route: no split yet


def test_the_block_covers_the_left_arm_and_spares_the_agent_and_the_other_exit():
    scene = _t_scene(turn=True)
    case, why = barricade_case(scene)
    assert why == "ok" and case.exit_lane == 5
    lanes = [r.lanes for r in case.routes]
    assert case.blocked[lanes.index((1, 3, 5))] and not case.blocked[lanes.index((1, 2, 4))]
    inside = Path(case.polygon).contains_points
    # the whole arm: both lanes (north- and southbound) and the drivable strip over them, 1 m..12 m in
    for y in (9.0, 14.0, 19.0):
        assert inside([[8.25, y], [11.75, y], [6.0, y], [14.0, y]]).all()
    assert not inside([[10.0, 21.0], [10.0, 30.0]]).any()             # depth 12 m from the arm start
    assert not inside(np.concatenate([_t_map().lanes[i].centerline for i in (1, 2, 4, 6, 7)])).any()
    assert not inside(scene.positions[0, :20]).any()
    assert inside(scene.positions[0, 20:]).any()                      # the ground truth enters
    assert case.decision_time == pytest.approx(1.0, abs=0.15)          # 10 m to the split at 10 m/s


def test_preprocessing_drops_exactly_the_drivable_area_nodes_under_the_block():
    scene = _t_scene(turn=True)
    case, _ = barricade_case(scene)
    before, after = preprocess(scene), preprocess(block(scene, case.polygon))
    region = before.to_agent_frame(case.polygon)
    under = Path(region).contains_points(before.da_nodes)
    assert under.sum() >= 8 * 10                                       # the arm's width x about 11 m
    np.testing.assert_allclose(after.da_nodes, before.da_nodes[~under])
    assert len(after.lane_nodes) == len(before.lane_nodes)            # lanes are not erased


def test_straight_ahead_blocks_the_through_arm_only():
    case, why = barricade_case(_t_scene(turn=False))
    assert why == "ok" and case.exit_lane == 4
    inside = Path(case.polygon).contains_points
    assert inside([[24.0, -1.75], [24.0, 1.75], [24.0, -3.8], [24.0, 3.8]]).all()   # both directions
    assert not inside(np.concatenate([_t_map().lanes[i].centerline for i in (3, 5, 8)])).any()


def test_scenes_that_do_not_qualify():
    assert barricade_case(_t_scene(x_now=30.0))[1] == "one route"    # past the junction
    assert barricade_case(_t_scene(speed=0.0))[1] == "standing"
    # slow: the ground truth (3 s at 2 m/s) stops before the block
    assert barricade_case(_t_scene(speed=2.0, x_now=-3.0))[1] == "truth does not enter"


def test_synthetic_junction_cases_never_cover_the_agent_or_every_route():
    scenarios, cases, counts = junction_barricade_set(4, seed=3, layouts=("crossing", "t_junction"))
    assert len(cases) == 4 and counts["ok"] >= 4 and counts["generated"] >= 4
    for s, c in zip(scenarios, cases):
        here = s.positions[s.focal_index, s.n_observed - 1]
        assert distance_to_polygon(here[None], c.polygon)[0] >= 1.0
        assert not c.blocked.all() and c.blocked[c.truth_route] and c.decision_time <= 2.0
        free = [r for r, b in zip(c.routes, c.blocked) if not b]
        assert not any(Path(c.polygon).contains_points(r.points).any() for r in free)
    again, _, _ = junction_barricade_set(4, seed=3, layouts=("crossing", "t_junction"))
    assert [s.scenario_id for s in again] == [s.scenario_id for s in scenarios]      # deterministic
    assert np.array_equal(again[0].positions, scenarios[0].positions)


# ---------------------------------------------------------------------------------- measures

def test_follows_needs_the_nearest_route_within_the_lateral_distance_past_the_split():
    left = np.concatenate([_line([-10, 0], [0, 0])[:-1], _line([0, 0], [0, 20])])
    straight = np.concatenate([_line([-10, 0], [0, 0])[:-1], _line([0, 0], [20, 0])])
    ends = np.array([[0.5, 12.0], [15.0, 1.5], [15.0, 3.0], [-5.0, 0.0]])
    np.testing.assert_array_equal(follows(ends, [left, straight], 10.0), [0, 1, -1, -1])
    np.testing.assert_array_equal(follows(ends, [left, straight], 10.0, lateral=3.5), [0, 1, 1, -1])


def test_barricade_measures_by_hand():
    trunk = _line([-10, 0], [0, 0])[:-1]
    free, blocked = np.concatenate([trunk, _line([0, 0], [0, 20])]), np.concatenate([trunk, _line([0, 0], [20, 0])])
    polygon = np.array([[8.0, -4.0], [14.0, -4.0], [14.0, 4.0], [8.0, 4.0]])
    t = np.linspace(0, 1, 10)[:, None]
    pred = np.stack([t * [0.0, 15.0], t * [18.0, 0.0], t * [-4.0, 0.0]])      # left, through the block, stop
    prob = np.array([0.5, 0.3, 0.2])
    grid = Grid.centered(10, 4.0, (0.0, 0.0))                                  # 4 m cells, x and y in [-20, 20]
    plans = np.stack([np.stack([grid.cell_of(np.array([[x, 0.0]]))[0] for x in (1.0, 5.0, 10.0)]),
                      np.stack([grid.cell_of(np.array([[x, y]]))[0] for x, y in ((1, 1), (1, 5), (1, 9))])])
    m = barricade_measures(pred, prob, polygon, [free], [blocked], 10.0, plans, np.array([3, 3]), grid)
    assert m["mass_entering"] == pytest.approx(0.3)
    assert m["mass_remaining"] == pytest.approx(0.5)
    assert m["plan_share"] == pytest.approx(0.5)                      # (10, 0) is the centre of a blocked cell
    short = barricade_measures(pred, prob, polygon, [free], [blocked], 10.0, plans, np.array([2, 3]), grid)
    assert short["plan_share"] == pytest.approx(0.0)                  # cells past a plan's length do not count
    with pytest.raises(ValueError, match="pred"):
        barricade_measures(pred[0], prob, polygon, [free])


# ------------------------------------------------- the older corridor (tutorial 03)

def _old_lane(i, pts, junction=False, pre=(), suc=()):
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
    lanes = {1: _old_lane(1, approach, suc=[2]), 2: _old_lane(2, turn, True, [1], [3]), 3: _old_lane(3, arm, pre=[2])}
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


def test_barricade_experiment_tops_up_from_one_set_whatever_the_training_seed(monkeypatch, tmp_path):
    """Every training seed is scored on the same generated top-up scenes (spread = training alone)."""
    from goirl_ref import barricade_experiment as be
    from goirl_ref.experiments import RunSettings
    from goirl_ref.model import GoIRLConfig
    seen = []

    def fake_set(n, seed):
        seen.append((n, seed))
        return [], [], {}
    monkeypatch.setattr(be, "junction_barricade_set", fake_set)
    for seed in (0, 3):
        summary, examples = be.barricade_experiment(tmp_path, GoIRLConfig.named("small"), [], [],
                                                    RunSettings(seed=seed), limit=5)
        assert summary["n_scenes"] == 0 and examples == []
    assert seen == [(5, be.TOP_UP_SEED), (5, be.TOP_UP_SEED)]
