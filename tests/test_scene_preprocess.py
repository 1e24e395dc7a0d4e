"""Scene preprocessing on hand-built scenes with known geometry.

``road_scene`` (tests/helpers.py) is a straight two-lane road along +x (lanes A -> B at y = 0, C -> D
at y = 3.5, each 40 m + 40 m) crossed by a north-bound lane E1 -> E2 (intersection) -> E3 at x = 10,
optionally moved by a rigid transform (theta, shift) so the agent frame has something to undo.
"""
import time

import numpy as np
import pytest
from scipy import sparse

from goirl_ref.irl.grid import Grid
from goirl_ref.scene.geometry import resample_polylines_by_spacing
from goirl_ref.scene.preprocess import (EIGHT_NEIGHBOURS, PreprocessConfig, adaptor_indices, dilated_powers,
                                        preprocess)
from goirl_ref.scene.timing import benchmark_preprocess

from helpers import box, road_scene


def test_frame_transform_and_agents():
    scenario = road_scene(theta=0.7, shift=(100.0, -50.0))
    inputs = preprocess(scenario)
    np.testing.assert_allclose(inputs.origin, [100.0, -50.0], atol=1e-12)
    assert inputs.heading == pytest.approx(0.7, abs=1e-12)      # from the displacement, not headings[1]
    np.testing.assert_allclose(inputs.agent_positions[0], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(inputs.agent_history[0, :, 1], 0.0, atol=1e-12)      # heading along +x
    np.testing.assert_allclose(inputs.agent_history[0, -1, 0] - inputs.agent_history[0, -2, 0], 1.0)
    # focal first, far agent (200 m) and the one unseen at present dropped
    assert inputs.agent_indices.tolist() == [1, 0]
    np.testing.assert_allclose(inputs.agent_positions[1], [5.0, 3.5], atol=1e-12)
    np.testing.assert_allclose(inputs.to_world_frame(inputs.agent_history[:, -1]),
                               scenario.positions[[1, 0], 19], atol=1e-12)
    np.testing.assert_allclose(inputs.to_agent_frame(scenario.positions[0, 5]), inputs.agent_history[1, 5],
                               atol=1e-12)
    np.testing.assert_allclose(inputs.rotation @ inputs.rotation.T, np.eye(2), atol=1e-15)
    # features [dx, dy, valid, t_rel]: the gap at step 2 zeroes the displacements into and out of it
    f = inputs.agent_features[0]
    assert f.shape == (20, 4)
    np.testing.assert_allclose(f[:, 2], [1, 1, 0] + [1] * 17)
    np.testing.assert_allclose(f[:, 0], [0, 1, 0, 0] + [1] * 16, atol=1e-12)
    np.testing.assert_allclose(f[:, 3], 0.1 * np.arange(20) - 1.9, atol=1e-12)
    np.testing.assert_allclose(inputs.focal_future[:, 0], np.arange(1, 31), atol=1e-12)
    assert inputs.focal_future_valid.all() and inputs.focal_future.shape == (30, 2)


def test_slow_focal_falls_back_to_recorded_heading():
    inputs = preprocess(road_scene(theta=0.2, focal_speed=0.01))           # 4 cm over the look-back
    assert inputs.heading == pytest.approx(0.5, abs=1e-12)               # the recorded theta + 0.3


def test_lane_nodes_of_a_straight_lane():
    inputs = preprocess(road_scene(theta=-1.1, shift=(7.0, 3.0)))
    ids = inputs.lane_ids[inputs.lane_node_lane]
    counts = {i: int((ids == i).sum()) for i in range(1, 8)}
    assert counts == {1: 20, 2: 20, 3: 20, 4: 20, 5: 17, 6: 8, 7: 15}
    a = ids == 1
    np.testing.assert_allclose(inputs.lane_nodes[a], np.stack([np.arange(-39, 0, 2.0), np.zeros(20)], 1),
                               atol=1e-9)
    np.testing.assert_allclose(inputs.lane_dv[a], np.tile([2.0, 0.0], (20, 1)), atol=1e-9)
    assert inputs.lane_is_intersection.sum() == 8 and np.all(ids[inputs.lane_is_intersection] == 6)


def test_resample_uneven_polyline():
    points, n = resample_polylines_by_spacing([np.array([[0.0, 0], [3, 0], [3, 4]]), np.array([[0.0, 0], [0.5, 0]])],
                                              2.0)
    assert n.tolist() == [4, 1]                  # 7 m -> 4 steps of 1.75 m; 0.5 m -> 1 step
    np.testing.assert_allclose(points[:5], [[0, 0], [1.75, 0], [3, 0.5], [3, 2.25], [3, 4]], atol=1e-12)
    np.testing.assert_allclose(points[5:], [[0, 0], [0.5, 0]])


def test_dilated_lane_adjacency():
    inputs = preprocess(road_scene())
    n = len(inputs.lane_nodes)
    pre1 = inputs.lane_pre[0].toarray()
    # two hops == pre^2, binarised; suc^k == (pre^k)^T at every dilation
    np.testing.assert_array_equal(inputs.lane_pre[1].toarray(), (pre1 @ pre1 > 0).astype(float))
    for k, d in enumerate(inputs.lane_dilations):
        power = np.linalg.matrix_power(pre1, d) > 0
        np.testing.assert_array_equal(inputs.lane_pre[k].toarray() > 0, power)
        np.testing.assert_array_equal(inputs.lane_suc[k].toarray(), inputs.lane_pre[k].toarray().T)
        assert isinstance(inputs.lane_pre[k], sparse.csr_matrix) and inputs.lane_pre[k].shape == (n, n)
    node = {tuple(np.round(p, 6)): i for i, p in enumerate(inputs.lane_nodes)}
    first_b, last_a = node[(1.0, 0.0)], node[(-1.0, 0.0)]
    assert np.flatnonzero(pre1[first_b]).tolist() == [last_a]              # across the A -> B joint
    assert np.flatnonzero(inputs.lane_pre[1].toarray()[first_b]).tolist() == [node[(-3.0, 0.0)]]
    assert np.flatnonzero(inputs.lane_pre[2].toarray()[node[(7.0, 0.0)]]).tolist() == [node[(-1.0, 0.0)]]
    # straight chain A -> B of 40 nodes: pre^32 has exactly 40 - 32 = 8 entries on it
    ab = np.isin(inputs.lane_ids[inputs.lane_node_lane], [1, 2])
    assert inputs.lane_pre[5].toarray()[np.ix_(ab, ab)].sum() == 8
    # 1-step edges: 7 lanes within (sum n - 1) plus the joints A-B, C-D, E1-E2, E2-E3 (999 ignored)
    assert pre1.sum() == (n - 7) + 4


def test_left_right_neighbours():
    inputs = preprocess(road_scene(theta=0.4))
    ids = inputs.lane_ids[inputs.lane_node_lane]
    left, right = inputs.lane_left.toarray(), inputs.lane_right.toarray()
    assert left.sum() == 40 and right.sum() == 40
    u, v = np.nonzero(left)
    assert set(ids[u]) == {1, 2} and np.all(ids[v] == ids[u] + 2)
    np.testing.assert_allclose(inputs.lane_nodes[v] - inputs.lane_nodes[u], np.tile([0, 3.5], (40, 1)), atol=1e-9)
    np.testing.assert_array_equal(right, left.T)                 # here the relation is mutual
    far = preprocess(road_scene(), PreprocessConfig(lateral_max_distance=3.0))
    assert far.lane_left.nnz == 0                                 # 3.5 m apart: beyond 3 m


def test_drivable_lattice_rectangle_and_barricade():
    rect = [box(-10, 10, -5, 5)]
    free = preprocess(road_scene(drivable=rect))
    assert len(free.da_nodes) == 200
    assert free.da_nodes[:, 0].min() == -9.5 and free.da_nodes[:, 1].max() == 4.5
    blocked = preprocess(road_scene(drivable=rect, blocked=[box(0, 4, -2, 2)]))
    assert len(blocked.da_nodes) == 184
    removed = {tuple(p) for p in free.da_nodes} - {tuple(p) for p in blocked.da_nodes}
    assert removed == {(x, y) for x in (0.5, 1.5, 2.5, 3.5) for y in (-1.5, -0.5, 0.5, 1.5)}
    # a rotated + shifted world gives the same lattice in the agent frame
    moved = preprocess(road_scene(theta=0.9, shift=(-30.0, 12.0), drivable=rect, blocked=[box(0, 4, -2, 2)]))
    np.testing.assert_allclose(moved.da_nodes, blocked.da_nodes)


def test_drivable_edges_symmetric_eight_neighbour():
    inputs = preprocess(road_scene(drivable=[box(-10, 10, -5, 5)], blocked=[box(0, 4, -2, 2)]))
    src, dst = inputs.da_edges
    triples = set(zip(src.tolist(), dst.tolist(), inputs.da_edge_dilation.tolist()))
    assert len(triples) == src.size                                                  # no duplicates
    assert triples == {(b, a, k) for a, b, k in triples}                            # both directions
    step = inputs.da_cells[dst] - inputs.da_cells[src]
    dil = np.asarray(inputs.da_dilations)[inputs.da_edge_dilation]
    unit = step // dil[:, None]
    assert np.all(unit * dil[:, None] == step)
    assert {tuple(u) for u in unit} == {tuple(u) for u in EIGHT_NEIGHBOURS}
    np.testing.assert_allclose(inputs.da_nodes[dst] - inputs.da_nodes[src], step[:, ::-1].astype(float))
    # full 20 x 10 rectangle: 2 [(a-d) b + a (b-d) + 2 (a-d)(b-d)] directed edges at dilation d
    full = preprocess(road_scene(drivable=[box(-10, 10, -5, 5)]))
    counts = np.bincount(full.da_edge_dilation, minlength=4)
    expected = [2 * ((20 - d) * 10 + 20 * (10 - d) + 2 * (20 - d) * (10 - d)) if d < 10
                else 2 * (20 - d) * 10 for d in (1, 2, 4, 8)]
    assert counts.tolist() == expected


def test_adaptor_nearest_node():
    inputs = preprocess(road_scene(drivable=[box(-10, 10, -5, 5)]))
    index = inputs.adaptor_index
    assert index.shape == (100 * 100,)
    # the 200 lattice cells + the 2 (20 + 10) cells 1 m outside the edges; corners (1.41 m) and beyond: -1
    assert (index >= 0).sum() == 260
    centres = inputs.fine_grid.cell_centers().reshape(-1, 2)
    hit = index >= 0
    dist = np.hypot(*(centres[hit] - inputs.da_nodes[index[hit]]).T)
    assert dist.max() == pytest.approx(1.0)
    inside = (np.abs(centres[:, 0]) < 10) & (np.abs(centres[:, 1]) < 5)
    np.testing.assert_allclose(inputs.da_nodes[index[inside]], centres[inside])
    # off-lattice nodes: 0.9 m away -> hit, 1.2 m away -> -1
    grid = Grid.centered(4, 1.0)
    got = adaptor_indices(np.array([[0.5, 1.4], [-1.5, -1.5]]), grid, 1.0)
    assert got.reshape(4, 4)[2, 2] == 0 and got.reshape(4, 4)[0, 0] == 1 and got.reshape(4, 4)[0, 3] == -1
    assert adaptor_indices(np.zeros((0, 2)), grid, 1.0).tolist() == [-1] * 16


def test_scene_without_lanes():
    inputs = preprocess(road_scene(lanes=False))
    assert inputs.lane_nodes.shape == (0, 2) and inputs.lane_dv.shape == (0, 2)
    assert all(m.shape == (0, 0) for m in inputs.lane_pre + inputs.lane_suc)
    assert inputs.lane_left.shape == (0, 0) and len(inputs.da_nodes) > 0
    # lanes that exist but lie outside the radius
    far = preprocess(road_scene(shift=(0.0, 0.0)), PreprocessConfig(lane_radius=0.5))
    assert far.lane_nodes.shape == (0, 2) and far.lane_pre[3].shape == (0, 0)


def test_focal_off_grid_and_bad_inputs():
    with pytest.raises(ValueError, match="off the coarse grid"):
        preprocess(road_scene(), PreprocessConfig(grid_center=(200.0, 0.0)))
    scenario = road_scene()
    scenario.valid[1, 19] = False
    with pytest.raises(ValueError, match="not valid at the present"):
        preprocess(scenario)
    scenario = road_scene()
    scenario.positions[0, 4, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        preprocess(scenario)
    scenario = road_scene()
    scenario.map.lanes[1].centerline = np.zeros((1, 2))
    with pytest.raises(ValueError, match=r"lanes\[1\].*centerline"):
        preprocess(scenario)
    with pytest.raises(ValueError, match="coarse_factor"):
        PreprocessConfig(grid_size=100, coarse_factor=3)


def test_demonstration_cells():
    inputs = preprocess(road_scene())
    cells, length = inputs.demo_cells, inputs.demo_length
    assert cells.shape == (25, 2) and length == 9                 # x = 0 .. 30 m over 4 m cells: cols 12..20
    np.testing.assert_array_equal(cells[:length], np.stack([np.full(9, 12), np.arange(12, 21)], 1))
    np.testing.assert_array_equal(cells[length:], np.tile(cells[length - 1], (25 - length, 1)))
    # a curving future: starts at the agent's cell, 8-connected, no repeats
    s = np.linspace(0.05, 1.0, 30)
    curve = np.stack([25 * np.sin(1.5 * s), 25 * (1 - np.cos(1.5 * s))], axis=1)
    inputs = preprocess(road_scene(theta=0.3, shift=(4.0, 4.0), future=curve @ np.array(
        [[np.cos(0.3), np.sin(0.3)], [-np.sin(0.3), np.cos(0.3)]]) + 4.0))
    cells, length = inputs.demo_cells, inputs.demo_length
    np.testing.assert_array_equal(cells[0], inputs.coarse_grid.cell_of(np.zeros((1, 2)))[0])
    steps = np.abs(np.diff(cells[:length], axis=0)).max(axis=1)
    assert length > 5 and np.all(steps == 1)
    np.testing.assert_array_equal(cells[length - 1], inputs.coarse_grid.cell_of(inputs.focal_future[-1:])[0])


def test_dilated_powers_odd_dilation(rng):
    a = sparse.random(30, 30, density=0.08, random_state=np.random.RandomState(0), format="csr")
    dense = (a.toarray() > 0).astype(int)
    for got, d in zip(dilated_powers(a, (1, 3, 6)), (1, 3, 6)):
        np.testing.assert_array_equal(got.toarray(), (np.linalg.matrix_power(dense, d) > 0).astype(float))


def test_vectorised_lattice_timing():
    """A 50 x 40 = 2000-node lattice with its lane graph: print the time (no timing assert)."""
    scenario = road_scene(drivable=[box(-25, 25, -20, 20)])
    start = time.perf_counter()
    inputs = preprocess(scenario)
    elapsed = time.perf_counter() - start
    assert len(inputs.da_nodes) == 2000
    print(f"\npreprocess of a 2000-node DA lattice + {len(inputs.lane_nodes)} lane nodes: {1e3 * elapsed:.1f} ms")
    result = benchmark_preprocess([scenario, road_scene()], repeats=2)
    assert result["total_ms"].shape == (2,) and result["n_da_nodes"][0] == 2000


def test_real_argoverse2_scene():
    from goirl_ref.scene.av2 import load_scenario
    from goirl_ref.scene.av2_toy_data import SAMPLE_SCENARIO_DIR

    scenario = load_scenario(SAMPLE_SCENARIO_DIR)
    inputs = preprocess(scenario)
    present = scenario.n_observed - 1
    np.testing.assert_allclose(inputs.to_world_frame(inputs.agent_positions),
                               scenario.positions[inputs.agent_indices, present], atol=1e-9)
    assert inputs.agent_indices[0] == scenario.focal_index and len(inputs.agent_indices) > 1
    assert np.all(np.hypot(*inputs.agent_positions.T) <= 80.0)
    assert len(inputs.lane_nodes) > 100 and np.all(np.hypot(*inputs.lane_nodes.T) <= 80.0)
    steps = np.hypot(*inputs.lane_dv.T)
    assert steps.max() <= 2.0 + 1e-9 and steps.min() > 0.5           # AV2 centerlines: ~2 m steps
    for pre, suc in zip(inputs.lane_pre, inputs.lane_suc):
        assert (pre != suc.T).nnz == 0
    u, v = inputs.lane_pre[0].nonzero()                                # a predecessor lies behind, ~2 m
    assert np.median(np.hypot(*(inputs.lane_nodes[u] - inputs.lane_nodes[v]).T)) < 2.5
    assert inputs.lane_left.nnz > 0 and inputs.lane_right.nnz > 0
    src, dst = inputs.da_edges
    assert len(inputs.da_nodes) > 500 and src.size == dst.size > 0
    assert {(a, b) for a, b in zip(src.tolist(), dst.tolist())} == {(b, a) for a, b in zip(src.tolist(), dst.tolist())}
    assert inputs.demo_cells.shape == (25, 2) and inputs.demo_length >= 1
