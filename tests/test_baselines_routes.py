"""The map-aware lane-route baseline on hand-built roads, and CV-6 with its grid fitted on training futures."""
from dataclasses import replace

import numpy as np
import pytest

from goirl_ref.baselines import (
    DT, FittedConstantVelocity, ROUTE_SPEED_FACTORS, constant_velocity_multimodal, lane_route_multimodal,
    snap_to_lane_routes,
)
from goirl_ref.scene.barricade import block, lane_routes, project_on_polyline, start_lanes
from goirl_ref.scene.preprocess import preprocess
from goirl_ref.scene.scenario import LaneSegment, MapData, Scenario

T_F = 30


def _line(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a + (b - a) * np.linspace(0, 1, int(np.ceil(np.hypot(*(b - a)))) + 1)[:, None]


def _lane(i, c, junction=False, suc=()):
    t = np.gradient(c, axis=0)
    n = np.stack([-t[:, 1], t[:, 0]], 1) / np.hypot(*t.T)[:, None]
    return LaneSegment(i, c, c + 1.75 * n, c - 1.75 * n, [], list(suc), None, None, junction)


def _box(x0, x1, y0, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def _t_map():
    """Eastbound approach 1 (x -60..0, y = -1.75) splits into a straight connector 2 -> exit 4 (to x = 80)
    and a left connector 3 -> northbound arm 5 (x = 11.75, y 8..60); westbound 6 is not linked."""
    tt = np.linspace(0, 1, 25)[:, None]
    p0, p1, p2, p3 = map(np.array, ([0, -1.75], [7, -1.75], [11.75, 2], [11.75, 8]))
    left = (1 - tt) ** 3 * p0 + 3 * (1 - tt) ** 2 * tt * p1 + 3 * (1 - tt) * tt ** 2 * p2 + tt ** 3 * p3
    lanes = {1: _lane(1, _line([-60, -1.75], [0, -1.75]), suc=[2, 3]),
             2: _lane(2, _line([0, -1.75], [20, -1.75]), True, [4]),
             3: _lane(3, left, True, [5]),
             4: _lane(4, _line([20, -1.75], [80, -1.75])),
             5: _lane(5, _line([11.75, 8], [11.75, 60])),
             6: _lane(6, _line([80, 1.75], [-60, 1.75]))}
    return MapData(lanes, [_box(-60, 80, -4, 4), _box(5.5, 14.5, 4, 60), _box(0, 20, -4, 9)])


def _straight_map():
    return MapData({1: _lane(1, _line([-60, -1.75], [80, -1.75]))}, [_box(-60, 80, -4, 4)])


def _scenario(map_data, speed=10.0, x_now=-10.0, y=-1.75, name="s"):
    """The focal drives east along y at ``speed`` m/s, present (step 19) at x = ``x_now``."""
    x = x_now + speed * DT * (np.arange(50) - 19)
    pos = np.stack([x, np.full(50, y)], 1)
    vel = np.tile([speed, 0.0], (50, 1))
    return Scenario(name, pos[None], np.ones((1, 50), bool), np.zeros((1, 50)), vel[None], ["f"], ["vehicle"],
                    np.array([3]), 0, 20, DT * np.arange(50), map_data)


def _predict(scenarios, k=6):
    scenes = [preprocess(s) for s in scenarios]
    pred, prob = lane_route_multimodal(scenarios, scenes, T_F, k=k)
    return scenes, pred, prob


def test_a_t_junction_gives_both_exits_at_three_speeds():
    scenario = _scenario(_t_map())
    scenes, pred, prob = _predict([scenario])
    assert pred.shape == (1, 6, T_F, 2) and prob.shape == (1, 6)
    world = scenes[0].to_world_frame(pred[0])                                 # K,t_f,2
    east = np.abs(world[:, -1, 1] + 1.75) < 1e-6                        # on the through road
    north = world[:, -1, 1] > 0.0                                       # on the left turn
    assert north.sum() == 3 and east.sum() == 3
    left_route = np.concatenate([_t_map().lanes[i].centerline for i in (3, 5)])
    assert np.hypot(*(world[north, -1][:, None] - left_route[None]).T).min(axis=0).max() < 0.6
    # arc length travelled: 3 s at 10 m/s times the factors 1.0, 0.75, 1.25 on each route
    np.testing.assert_allclose(np.sort(world[east, -1, 0]), -10.0 + 30.0 * np.array([0.75, 1.0, 1.25]), atol=1e-9)
    np.testing.assert_allclose(prob.sum(), 1.0, rtol=1e-12)
    np.testing.assert_allclose(prob[0, north].sum(), 0.5, rtol=1e-12)   # uniform over the two routes
    np.testing.assert_allclose(np.sort(prob[0]), [0.125] * 4 + [0.25] * 2, rtol=1e-12)   # factor 1.0 weighs 2
    fastest_east = np.flatnonzero(east)[np.argmax(world[east, -1, 0])]
    assert prob[0, fastest_east] == pytest.approx(0.125)


def test_a_straight_road_gives_one_route_at_six_speeds_and_the_path_is_the_centerline():
    scenario = _scenario(_straight_map(), speed=8.0, y=-1.0)           # 0.75 m left of the centerline
    scenes, pred, prob = _predict([scenario])
    world = scenes[0].to_world_frame(pred[0])
    travelled = 8.0 * 3.0 * np.array(ROUTE_SPEED_FACTORS)
    np.testing.assert_allclose(world[:, -1, 0], -10.0 + travelled, atol=1e-9)
    np.testing.assert_allclose(prob[0], np.array([2, 1, 1, 1, 1, 1]) / 7, rtol=1e-12)
    # the lateral offset fades over the first 10 m travelled: 0.75 m at the start, the centerline after
    step = 8.0 * DT * np.arange(1, T_F + 1)
    np.testing.assert_allclose(world[0, :, 1], -1.75 + 0.75 * np.maximum(0, 1 - step / 10.0), atol=1e-9)


def test_past_the_route_end_the_modes_go_straight_on():
    lanes = {1: _lane(1, _line([-60, -1.75], [0, -1.75]))}            # the lane ends 10 m ahead
    scenario = _scenario(MapData(lanes, [_box(-60, 80, -4, 4)]))
    scenes, pred, _ = _predict([scenario])
    world = scenes[0].to_world_frame(pred[0])
    np.testing.assert_allclose(world[0, -1], [20.0, -1.75], atol=1e-9)


def test_a_stationary_agent_stays_put_and_an_agent_off_the_lanes_gets_constant_velocity():
    parked = _scenario(_t_map(), speed=0.0, name="parked")
    off = _scenario(_t_map(), y=-20.0, name="off")                     # 18 m south of every lane
    off.map.drivable_areas.append(_box(-60, 80, -25, -15))
    scenes, pred, prob = _predict([parked, off])
    np.testing.assert_array_equal(pred[0], 0.0)
    np.testing.assert_allclose(prob[0], 1 / 6, rtol=1e-12)
    history = np.stack([s.agent_history[0] for s in scenes[1:]])
    cv_pred, cv_prob = constant_velocity_multimodal(history, T_F)
    np.testing.assert_allclose(pred[1:], cv_pred, atol=1e-12)
    np.testing.assert_allclose(prob[1:], cv_prob, rtol=1e-12)
    np.testing.assert_allclose(prob.sum(axis=1), 1.0, rtol=1e-12)


def test_a_blocked_exit_is_dropped_while_the_other_stays_drivable():
    scenario = _scenario(_t_map())
    blocked = block(scenario, _box(8.0, 16.0, 12.0, 22.0))             # across the left arm
    scenes, pred, prob = _predict([blocked])
    world = scenes[0].to_world_frame(pred[0])
    np.testing.assert_allclose(world[:, -1, 1], -1.75, atol=1e-6)       # every mode goes straight on
    np.testing.assert_allclose(prob[0], np.array([2, 1, 1, 1, 1, 1]) / 7, rtol=1e-12)
    everything = block(scenario, _box(-5.0, 30.0, -4.0, 30.0))          # both exits: keep both routes
    _, pred2, _ = _predict([everything])
    assert (scenes[0].to_world_frame(pred2[0])[:, -1, 1] > 0.0).sum() == 3


def test_start_lanes_near_a_lane_boundary_and_the_default_routes():
    i, t, dist = project_on_polyline(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), np.array([13.0, 4.0]))
    assert (i, dist) == (1, 3.0) and t == pytest.approx(0.4, rel=1e-12)
    scenario = _scenario(_straight_map())
    two = MapData({1: _lane(1, _line([-60, -1.75], [80, -1.75])), 2: _lane(2, _line([-60, 1.75], [80, 1.75]))},
                  [_box(-60, 80, -4, 4)])
    assert [k for k, _ in start_lanes(_scenario(two, y=0.0))] == [1, 2]  # on the line between them
    assert [k for k, _ in start_lanes(_scenario(two, y=-1.0))] == [1]
    assert [k for k, _ in start_lanes(_scenario(two, y=3.5))] == [2]
    westbound = MapData({1: _lane(1, _line([80, -1.75], [-60, -1.75]))}, [])
    assert start_lanes(_scenario(westbound)) == []                      # against the heading
    # at the split: the routes come from the approach only, not again from the connectors it leads to
    at_split = _scenario(_t_map(), x_now=0.2)
    assert [k for k, _ in start_lanes(at_split)] == [1]
    assert sorted(r.lanes for r in lane_routes(at_split, 30.0, starts=start_lanes(at_split))) == [(1, 2, 4), (1, 3, 5)]
    assert [r.lanes for r in lane_routes(scenario, 30.0)] == [(1,)]


def test_bad_input_raises():
    scenario = _scenario(_t_map())
    scene = preprocess(scenario)
    with pytest.raises(ValueError, match="one scenario per scene"):
        lane_route_multimodal([scenario], [scene, scene], T_F)
    with pytest.raises(ValueError, match="does not match"):
        lane_route_multimodal([replace(scenario, scenario_id="other")], [scene], T_F)
    with pytest.raises(ValueError, match="t_f must be an int"):
        lane_route_multimodal([scenario], [scene], 0)
    with pytest.raises(ValueError, match="speed_factors"):
        lane_route_multimodal([scenario], [scene], T_F, speed_factors=(1.0, 0.5))
    bad = replace(scene, agent_history=np.where(True, np.nan, scene.agent_history))
    with pytest.raises(ValueError, match="NaN"):
        lane_route_multimodal([scenario], [bad], T_F)


# -------------------------------------------------------------------------- CV-6 grid fit on train

def _turning(n=40, yaw_rate=0.3, t_obs=20, t_f=T_F, seed=0):
    """Histories straight along +x at 4..12 m/s, futures turning at ``yaw_rate`` rad/s (exact arcs)."""
    speed = np.random.default_rng(seed).uniform(4.0, 12.0, n)
    back = DT * (np.arange(t_obs) - (t_obs - 1))
    history = np.stack([speed[:, None] * back, np.zeros((n, t_obs))], -1)
    t = DT * np.arange(1, t_f + 1)
    radius = speed[:, None] / yaw_rate
    future = np.stack([radius * np.sin(yaw_rate * t), radius * (1 - np.cos(yaw_rate * t))], -1)
    return history, future


def test_the_fitted_grid_picks_the_yaw_rate_of_the_training_turns():
    history, future = _turning(yaw_rate=0.3)
    fit = FittedConstantVelocity().fit(history, future)
    assert (fit.speed_factors_[0], fit.yaw_rates_[0]) == (1.0, 0.3)
    assert len(fit.prob_) == 6 and fit.prob_.sum() == pytest.approx(1.0, rel=1e-12)
    # the first mode is the best on every training future: 40 + 1 of 40 + 6 (add-one smoothing)
    assert fit.prob_[0] == pytest.approx(41 / 46, rel=1e-12)
    np.testing.assert_allclose(fit.prob_[1:], 1 / 46, rtol=1e-12)
    pred, prob = fit.predict(*_turning(n=5, yaw_rate=0.3, seed=1)[:1], T_F)
    test_future = _turning(n=5, yaw_rate=0.3, seed=1)[1]
    assert pred.shape == (5, 6, T_F, 2) and prob.shape == (5, 6)
    assert np.max(np.linalg.norm(pred[:, 0, -1] - test_future[:, -1], axis=-1)) < 1.0   # Euler steps vs the exact arc
    right = FittedConstantVelocity().fit(*_turning(yaw_rate=-0.5))
    assert right.yaw_rates_[0] == -0.5


def test_greedy_selection_covers_two_groups_of_futures():
    h1, f1 = _turning(n=30, yaw_rate=0.4)
    h2, f2 = _turning(n=10, yaw_rate=-0.2, seed=2)
    fit = FittedConstantVelocity(k=2).fit(np.concatenate([h1, h2]), np.concatenate([f1, f2]))
    assert list(zip(fit.speed_factors_, fit.yaw_rates_)) == [(1.0, 0.4), (1.0, -0.2)]
    np.testing.assert_allclose(fit.prob_, [31 / 42, 11 / 42], rtol=1e-12)


def test_fitted_grid_bad_input_raises():
    history, future = _turning(n=4)
    with pytest.raises(ValueError, match="future must be"):
        FittedConstantVelocity().fit(history, future[:3])
    with pytest.raises(ValueError, match="NaN"):
        FittedConstantVelocity().fit(history, np.where(True, np.nan, future))
    with pytest.raises(ValueError, match="call fit first"):
        FittedConstantVelocity().predict(history, T_F)
    with pytest.raises(ValueError, match="k must be"):
        FittedConstantVelocity(k=0)


def test_snapping_puts_a_mode_on_its_route_and_keeps_how_far_it_travels():
    """On the straight road (centerline y = -1.75, agent on it at x = -10): a mode 1 m to the left of the
    road, travelling 2 m per step, lands on the centerline at the same x; a mode 5 m off stays as it was."""
    scenario = _scenario(_straight_map())
    scene = preprocess(scenario)
    steps = np.arange(1, T_F + 1)
    near = np.stack([-10.0 + 2.0 * steps, np.full(T_F, -0.75)], 1)            # world: 1 m left, lateral only
    far = np.stack([-10.0 + 2.0 * steps, np.full(T_F, 3.25)], 1)              # 5 m off the centerline
    pred = scene.to_agent_frame(np.stack([near, far]))[None]                  # 1,2,T,2
    out = scene.to_world_frame(snap_to_lane_routes(pred, [scenario], [scene])[0])
    np.testing.assert_allclose(out[0, :, 0], near[:, 0], atol=1e-9)          # same arc length at every step
    np.testing.assert_allclose(out[0, :, 1], -1.75, atol=1e-9)               # on the centerline
    np.testing.assert_allclose(out[1], far, atol=1e-9)                       # too far from every route
    with pytest.raises(ValueError, match="snap_to_lane_routes: pred must be"):
        snap_to_lane_routes(pred[0], [scenario], [scene])
    with pytest.raises(ValueError, match="NaN"):
        snap_to_lane_routes(np.full_like(pred, np.nan), [scenario], [scene])


def test_snapping_moves_a_turning_mode_onto_the_left_arm():
    """At the T-junction a mode that turns left but cuts 1.5 m inside the bend ends on the northbound arm."""
    scenario = _scenario(_t_map())
    scene = preprocess(scenario)
    routes, pred, _ = _predict([scenario])
    world = scene.to_world_frame(pred[0])
    north = int(np.argmax(world[:, -1, 1]))                                   # a left-turn mode of the rule
    cut = world[north] + np.array([-1.5, 0.0]) * (world[north, :, 1:2] > 2.0)  # shifted inside on the arm
    out = scene.to_world_frame(snap_to_lane_routes(scene.to_agent_frame(cut)[None, None], [scenario], [scene])[0, 0])
    np.testing.assert_allclose(out[-1, 0], 11.75, atol=1e-6)                 # back on the arm's centerline
