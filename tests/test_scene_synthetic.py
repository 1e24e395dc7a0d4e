"""Synthetic layouts: consistent lane graphs, drivable areas covering the lanes, determinism, scenes."""
import numpy as np
import pytest
from matplotlib.path import Path

from goirl_ref.scene.scenario import validate_scenario
from goirl_ref.scene.synthetic import LAYOUTS, make_map, make_scenario, make_scenarios
from goirl_ref.scene.geometry import wrap_angle

SEEDS = (0, 1, 2)


def _heading(points):
    d = points[-1] - points[-2] if len(points) > 1 else np.array([1.0, 0.0])
    return np.arctan2(d[1], d[0])


def _inside_any(points, polygons):
    inside = np.zeros(len(points), dtype=bool)
    for polygon in polygons:
        inside |= Path(polygon).contains_points(points)
    return inside


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("seed", SEEDS)
def test_lane_graph_is_consistent(layout, seed):
    m = make_map(np.random.default_rng(seed), layout)
    lanes = m.lanes
    assert len(lanes) >= 3
    for key, lane in lanes.items():
        assert key == lane.id
        c = lane.centerline
        assert c.dtype == np.float64 and c.shape[1] == 2 and len(c) >= 2
        assert lane.left_boundary.shape == c.shape == lane.right_boundary.shape
        assert np.hypot(*np.diff(c, axis=0).T).max() <= 1.0 + 1e-9            # sampled every <= 1 m
        width = np.hypot(*(lane.left_boundary - lane.right_boundary).T)
        assert np.all((width > 3.0 - 1e-6) & (width < 3.8 + 1e-6))
        # the left boundary is on the left of the direction of travel
        d = np.gradient(c, axis=0)
        assert np.all(d[:, 0] * (lane.left_boundary - c)[:, 1] - d[:, 1] * (lane.left_boundary - c)[:, 0] > 0)
        for s in lane.successors:                       # symmetry and connected centerlines
            assert key in lanes[s].predecessors
            assert np.hypot(*(lanes[s].centerline[0] - c[-1])) < 0.5
        for p in lane.predecessors:
            assert key in lanes[p].successors
        for side, other in (("left_neighbor", "right_neighbor"), ("right_neighbor", "left_neighbor")):
            nb = getattr(lane, side)
            if nb is None:
                continue
            assert nb in lanes and nb != key
            # same direction, side by side about one lane width away
            assert np.cos(_heading(c) - _heading(lanes[nb].centerline)) > 0.9
            gap = np.hypot(*(lanes[nb].centerline[:, None] - c[len(c) // 2]).T).min()
            assert 2.9 < gap < 3.9
            if getattr(lanes[nb], other) is not None:
                assert getattr(lanes[nb], other) == key
        if lane.is_intersection:
            assert lane.predecessors and lane.successors
    assert any(not l.predecessors for l in lanes.values()) and any(not l.successors for l in lanes.values())


@pytest.mark.parametrize("layout", LAYOUTS)
def test_drivable_areas_cover_every_lane(layout):
    for seed in SEEDS:
        m = make_map(np.random.default_rng(seed), layout)
        assert m.drivable_areas and all(a.ndim == 2 and a.shape[1] == 2 and len(a) >= 3 for a in m.drivable_areas)
        points = np.concatenate([np.concatenate([l.centerline, l.left_boundary, l.right_boundary])
                                 for l in m.lanes.values()])
        inside = _inside_any(points, m.drivable_areas)
        assert inside.all(), f"{layout} seed {seed}: {np.sum(~inside)} lane points outside the drivable area"


def _moves(m):
    """Heading change (deg) of every junction connector."""
    out = []
    for lane in m.lanes.values():
        if lane.is_intersection:
            before = m.lanes[lane.predecessors[0]].centerline
            after = m.lanes[lane.successors[0]].centerline
            d0, d1 = before[-1] - before[-2], after[1] - after[0]
            out.append(np.rad2deg(wrap_angle(np.arctan2(d1[1], d1[0]) - np.arctan2(d0[1], d0[0]))))
    return np.array(out)


@pytest.mark.parametrize("layout", ["t_junction", "crossing"])
def test_junctions_have_left_right_and_straight_connectors(layout):
    for seed in SEEDS:
        moves = _moves(make_map(np.random.default_rng(seed), layout))
        assert (moves > 40).any() and (moves < -40).any() and (np.abs(moves) < 40).any()
        assert np.abs(moves).max() < 150                                # no U-turns


def test_y_split_forks_and_merges_without_branch_to_branch_moves():
    for seed in SEEDS:
        m = make_map(np.random.default_rng(seed), "y_split")
        moves = _moves(m)
        assert len(moves) >= 4 and np.abs(moves).max() < 60            # only the trunk <-> branch moves
        choice = [l for l in m.lanes.values() if len(l.successors) >= 2 and not l.is_intersection]
        assert choice, "the fork offers a route choice"


def test_multi_lane_roads_have_neighbours_and_the_merge_joins():
    found = 0
    for seed in range(6):
        m = make_map(np.random.default_rng(seed), "straight")
        found += sum(l.left_neighbor is not None for l in m.lanes.values())
    assert found > 0
    m = make_map(np.random.default_rng(0), "merge")
    merging = [l for l in m.lanes.values() if len(l.predecessors) >= 2]
    assert len(merging) == 1                                            # the taper and the main lane meet


def test_same_seed_same_map_and_different_seed_different_map():
    for layout in LAYOUTS:
        a, b = make_map(np.random.default_rng(7), layout), make_map(np.random.default_rng(7), layout)
        assert list(a.lanes) == list(b.lanes)
        for k in a.lanes:
            for name in ("centerline", "left_boundary", "right_boundary"):
                assert np.array_equal(getattr(a.lanes[k], name), getattr(b.lanes[k], name))
            assert a.lanes[k].successors == b.lanes[k].successors
        assert all(np.array_equal(p, q) for p, q in zip(a.drivable_areas, b.drivable_areas))
        c = make_map(np.random.default_rng(8), layout)
        assert not np.array_equal(a.lanes[1].centerline, c.lanes[1].centerline)


def test_bad_arguments_raise_value_error():
    with pytest.raises(ValueError, match="unknown layout"):
        make_map(np.random.default_rng(0), "roundabout")
    with pytest.raises(ValueError, match="numpy.random.Generator"):
        make_map(0, "straight")
    with pytest.raises(ValueError, match="unknown option"):
        make_scenario(np.random.default_rng(0), "straight", speed_limit=3)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_make_scenario_is_valid_moving_and_deterministic(layout):
    s = validate_scenario(make_scenario(np.random.default_rng(3), layout))
    assert s.n_observed == 20 and s.n_steps == 50 and s.city == f"synthetic:{layout}"
    assert s.valid[s.focal_index].all() and s.track_categories[s.focal_index] == 3
    p = s.n_observed - 1
    assert np.hypot(*s.velocities[s.focal_index, p]) > 1.5                 # moving (> 2 m/s, minus noise)
    assert np.hypot(*(s.positions[s.focal_index, p:] - s.positions[s.focal_index, p]).T).max() < 45.0
    assert np.allclose(s.timestamps, 0.1 * np.arange(50))
    again = make_scenario(np.random.default_rng(3), layout)
    assert again.scenario_id == s.scenario_id
    assert np.array_equal(again.positions, s.positions) and np.array_equal(again.valid, s.valid)


def test_make_scenarios_gives_n_distinct_scenes():
    scenes = make_scenarios(np.random.default_rng(5), 10, runs_per_batch=3)
    assert len(scenes) == 10 and len({s.scenario_id for s in scenes}) == 10
    for s in scenes:
        validate_scenario(s)
