"""Shared test fixtures: small hand-built scenes, lane graphs and DA lattices used by several test files
(test modules import these from here, never from each other)."""
import importlib.util
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy import sparse

from goirl_ref.encoder.lane import lane_relations
from goirl_ref.model import GoIRLConfig
from goirl_ref.scene.preprocess import PreprocessConfig, dilated_powers
from goirl_ref.scene.scenario import LaneSegment, MapData, Scenario


# ---------------------------------------------------------------- scenes (scene.scenario, scene.preprocess)

def make_scenario(n_agents=4, n_steps=8, n_observed=3) -> Scenario:
    """A small hand-built scene: agent 0 focal, the last agent the AV, a few invalid cells, three lanes
    (one with a dangling successor id 999), one drivable area and one blocked region."""
    t = np.arange(n_steps, dtype=np.float64)
    a = np.arange(n_agents, dtype=np.float64)[:, None]
    positions = np.stack([10.0 + 1.5 * t + 0.25 * a, -3.0 + 0.5 * t * a], axis=-1)       # N,T,2
    valid = np.ones((n_agents, n_steps), dtype=bool)
    valid[1, : n_observed - 1] = False            # appears at the present step
    valid[2, n_observed + 1:] = False             # leaves in the future
    positions[~valid] = 0.0
    lanes = {
        7: LaneSegment(7, np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]),
                       np.array([[0.0, 1.75], [10.0, 1.75], [20.0, 1.75]]),
                       np.array([[0.0, -1.75], [10.0, -1.75], [20.0, -1.75]]),
                       predecessors=[], successors=[8, 9], left_neighbor=None, right_neighbor=None),
        8: LaneSegment(8, np.array([[20.0, 0.0], [30.0, 0.5]]), np.array([[20.0, 1.75], [30.0, 2.25]]),
                       np.array([[20.0, -1.75], [30.0, -1.25]]), predecessors=[7], successors=[999],
                       left_neighbor=9, is_intersection=True),
        9: LaneSegment(9, np.array([[20.0, 0.0], [25.0, 5.0], [27.0, 12.0]]),
                       np.array([[19.0, 1.0], [24.0, 6.0], [26.0, 12.5]]),
                       np.array([[21.0, -1.0], [26.0, 4.0], [28.0, 11.5]]), predecessors=[7], successors=[],
                       right_neighbor=8, is_intersection=True, lane_type="BIKE"),
    }
    drivable = [np.array([[-1.0, -3.0], [31.0, -3.0], [31.0, 14.0], [-1.0, 14.0]])]
    return Scenario(
        scenario_id="toy-scene-1", positions=positions, valid=valid,
        headings=np.tile(np.linspace(0.0, 0.3, n_steps), (n_agents, 1)) * valid,
        velocities=np.stack([np.full((n_agents, n_steps), 15.0), 5.0 * a * np.ones(n_steps)], axis=-1)
        * valid[..., None],
        track_ids=[f"track-{i}" for i in range(n_agents - 1)] + ["AV"],
        object_types=["vehicle", "pedestrian", "cyclist", "vehicle"][:n_agents - 1] + ["vehicle"],
        track_categories=np.array([3] + [2] * (n_agents - 2) + [1], dtype=np.int64),
        focal_index=0, n_observed=n_observed, timestamps=100.0 + 0.1 * t,
        map=MapData(lanes=lanes, drivable_areas=drivable), av_index=n_agents - 1, city="toytown",
        blocked_regions=[np.array([[12.0, -1.0], [14.0, -1.0], [14.0, 1.0], [12.0, 1.0]])])


def assert_scenarios_equal(a: Scenario, b: Scenario, exact=True):
    """Every field equal (bitwise when ``exact``; else positions etc. within 1e-9 m)."""
    close = np.array_equal if exact else (lambda x, y: x.shape == y.shape and np.allclose(x, y, rtol=0, atol=1e-9))
    assert (a.scenario_id, a.city, a.track_ids, a.object_types) == (b.scenario_id, b.city, b.track_ids, b.object_types)
    assert (a.focal_index, a.av_index, a.n_observed) == (b.focal_index, b.av_index, b.n_observed)
    assert np.array_equal(a.valid, b.valid) and np.array_equal(a.track_categories, b.track_categories)
    for name in ("positions", "headings", "velocities"):
        x, y = getattr(a, name), getattr(b, name)
        assert close(x[a.valid], y[b.valid]), name
        if exact:
            assert x.dtype == y.dtype == np.float64 and np.array_equal(x, y), name
    assert close(a.timestamps, b.timestamps) if exact else np.allclose(a.timestamps, b.timestamps, rtol=1e-12, atol=0)
    assert list(a.map.lanes) == list(b.map.lanes)
    for lane_id, la in a.map.lanes.items():
        lb = b.map.lanes[lane_id]
        for name in ("centerline", "left_boundary", "right_boundary"):
            assert close(getattr(la, name), getattr(lb, name)), (lane_id, name)
        fields = ("predecessors", "successors", "left_neighbor", "right_neighbor", "is_intersection", "lane_type")
        assert [getattr(la, f) for f in fields] == [getattr(lb, f) for f in fields], lane_id
        assert all(type(i) is int for i in lb.predecessors + lb.successors)
    for pa_, pb_ in ((a.map.drivable_areas, b.map.drivable_areas), (a.blocked_regions, b.blocked_regions)):
        assert len(pa_) == len(pb_) and all(close(p, q) for p, q in zip(pa_, pb_))


def box(x0, x1, y0, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _lane(id_, start, end, pre=(), suc=(), left=None, right=None, inter=False):
    c = np.array([start, end], dtype=np.float64)
    normal = np.array([-(end[1] - start[1]), end[0] - start[0]]) / np.hypot(end[0] - start[0], end[1] - start[1])
    return LaneSegment(id_, c, c + 1.75 * normal, c - 1.75 * normal, list(pre), list(suc), left, right, inter)


def road_scene(theta=0.0, shift=(0.0, 0.0), lanes=True, drivable=None, blocked=(), future=None,
               focal_speed=1.0):
    """Focal drives along +y=0 with ``focal_speed`` m per step, present at (0, 0); 20 + 30 steps at 10 Hz."""
    n_obs, n_fut = 20, 30
    t = np.arange(n_obs + n_fut) - (n_obs - 1)
    focal = np.stack([focal_speed * t, np.zeros_like(t, dtype=float)], axis=1)
    if future is not None:
        focal[n_obs:] = future
    other = np.stack([5.0 + 0.8 * t, np.full(t.shape, 3.5)], axis=1)          # on lane C/D
    far = np.stack([200.0 + t, np.zeros(t.shape)], axis=1)                      # beyond the radius
    gone = np.stack([-3.0 + t, np.full(t.shape, -1.0)], axis=1)                 # not observed at present
    positions = np.stack([other, focal, far, gone]).astype(np.float64)
    valid = np.ones(positions.shape[:2], dtype=bool)
    valid[3, n_obs - 3:] = False
    valid[1, 2] = False                                                          # a gap in the focal history
    lane_list = [
        _lane(1, (-40, 0), (0, 0), suc=[2], left=3), _lane(2, (0, 0), (40, 0), pre=[1], left=4),
        _lane(3, (-40, 3.5), (0, 3.5), suc=[4], right=1), _lane(4, (0, 3.5), (40, 3.5), pre=[3], right=2),
        _lane(5, (10, -40), (10, -6), suc=[6]), _lane(6, (10, -6), (10, 10), pre=[5], suc=[7], inter=True),
        _lane(7, (10, 10), (10, 40), pre=[6], suc=[999]),                       # 999: a dangling id
    ] if lanes else []
    if drivable is None:
        drivable = [box(-50, 50, -2, 6), box(8, 12, -50, 50)]
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]])

    def move(xy):
        return np.asarray(xy, dtype=np.float64) @ rot.T + np.asarray(shift)

    for lane in lane_list:
        lane.centerline, lane.left_boundary, lane.right_boundary = (
            move(lane.centerline), move(lane.left_boundary), move(lane.right_boundary))
    headings = np.full(valid.shape, theta)
    headings[1] = theta + 0.3                      # a wrong recorded heading: the displacement must win
    return Scenario(
        scenario_id="road", positions=move(positions), valid=valid, headings=headings,
        velocities=np.zeros_like(positions), track_ids=["other", "focal", "far", "gone"],
        object_types=["vehicle"] * 4, track_categories=np.array([2, 3, 1, 0]), focal_index=1,
        n_observed=n_obs, timestamps=0.1 * np.arange(n_obs + n_fut),
        map=MapData({l.id: l for l in lane_list}, [move(p) for p in drivable]),
        blocked_regions=[move(p) for p in blocked])


# ------------------------------------------------------------------------- graphs (encoder.lane, .drivable)

def random_lane_graph(rng, n, dilations=(1, 2)):
    """Two chains of lane nodes (pre = the previous node of the chain) with left / right links."""
    u = np.arange(1, n)
    u = u[u != n // 2]                                       # break the chain: two lanes
    pre = sparse.csr_matrix((np.ones(u.size), (u, u - 1)), shape=(n, n))
    powers = dilated_powers(pre, dilations)
    rows = rng.choice(n, size=n // 2, replace=False)
    left = sparse.csr_matrix((np.ones(rows.size), (rows, (rows + n // 2) % n)), shape=(n, n))
    return lane_relations(powers, [p.T.tocsr() for p in powers], left, left.T.tocsr(), n)


def lattice(rng, n_side=4, dilations=(1, 2), drop=2):
    """A small DA lattice (n_side^2 nodes minus a few) with 8-neighbour edges at the given dilations."""
    r, c = np.divmod(np.arange(n_side * n_side), n_side)
    keep = np.sort(rng.choice(r.size, size=r.size - drop, replace=False))
    cells = np.stack([r[keep], c[keep]], axis=1)
    delta = cells[None, :, :] - cells[:, None, :]                               # i, j, 2 : x_j - x_i
    cheb = np.abs(delta).max(axis=-1)
    ok = np.zeros_like(cheb, dtype=bool)
    for d in dilations:
        ok |= (cheb == d) & ((np.abs(delta) == d) | (delta == 0)).all(axis=-1)
    dst, src = np.nonzero(ok)
    positions = cells[:, ::-1] + 0.5 + 0.01 * rng.standard_normal(cells.shape)
    return positions, np.stack([src, dst])


# ----------------------------------------------------------------- tiny end-to-end runs and benchmark scripts

REPO = Path(__file__).resolve().parents[1]
# the tiny sizes of test_experiments (a 40 x 40 m grid: 10 x 10 MDP, horizon 10; 50 evaluation plans), and a
# 2-m drivable-area lattice within 40 m (half the CPU time of the 1-m lattice within 80 m)
_BASE = GoIRLConfig()
TINY_RUN_CONFIG = replace(_BASE, preprocess=PreprocessConfig(grid_size=40, horizon=10, da_resolution=2.0,
                                                             lane_radius=40.0, agent_radius=40.0),
                          stage1=replace(_BASE.stage1, fine_size=40, coarse_size=10, horizon=10, n_iters=10),
                          stage2=replace(_BASE.stage2, n_plans_eval=50))


def benchmark_script(name: str):
    """Import ``benchmarks/<name>.py`` (not a package) as a module, with ``benchmarks/`` on ``sys.path`` as
    when the script runs (the scripts import their sibling ``bench_common``)."""
    folder = str(REPO / "benchmarks")
    if folder not in sys.path:
        sys.path.insert(0, folder)
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
