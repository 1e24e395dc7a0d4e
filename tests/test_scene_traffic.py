"""Traffic model: IDM by hand, realism of runs on every layout and on the real AV2 map, determinism and
the throughput (the recording of scenes is tested in test_scene_recording.py)."""
import time

import numpy as np
import pytest

from goirl_ref.scene.av2 import load_map
from goirl_ref.scene.av2_toy_data import SAMPLE_SCENARIO_DIR, SAMPLE_SCENARIO_ID
from goirl_ref.scene.synthetic.recording import scenarios_on_map
from goirl_ref.scene.scenario import LaneSegment, MapData, validate_scenario
from goirl_ref.scene.synthetic import LAYOUTS, make_map, make_scenarios
from goirl_ref.scene.synthetic.traffic import (TrafficConfig, build_lane_graph, idm_acceleration, simulate_traffic,
                                     simulate_traffic_batch)

CFG = TrafficConfig()
WARMUP = 10


# ---------------------------------------------------------------------------------------- by hand

def test_idm_by_hand():
    one = np.ones(1)
    # free road at standstill: a_max; at the desired speed: 0
    assert idm_acceleration(0 * one, 10 * one, np.inf * one, 0 * one, 1.5, 2.0, 1.2, 2.0)[0] == pytest.approx(1.5)
    assert idm_acceleration(10 * one, 10 * one, np.inf * one, 0 * one, 1.5, 2.0, 1.2, 2.0)[0] == pytest.approx(0.0)
    # v = 5, dv = 1: s* = 2 + 5 * 1.2 + 5 / (2 sqrt(3)) ; at gap = s*: a = 1.5 (1 - (5/10)^4 - 1)
    s_star = 2.0 + 6.0 + 5.0 / (2 * np.sqrt(3.0))
    a = idm_acceleration(5 * one, 10 * one, s_star * one, one, 1.5, 2.0, 1.2, 2.0)[0]
    assert a == pytest.approx(-1.5 * 0.5 ** 4)
    assert idm_acceleration(5 * one, 10 * one, 0.01 * one, one, 1.5, 2.0, 1.2, 2.0)[0] == -9.0   # clipped


# ------------------------------------------------------------------------------------------- runs

def _runs(n_maps=12, seed=0, n_steps=100):
    maps = [make_map(np.random.default_rng(seed + i), LAYOUTS[i % len(LAYOUTS)]) for i in range(n_maps)]
    return maps, simulate_traffic_batch(maps, np.random.default_rng(seed), n_steps)


def _min_same_lane_gap(r):
    worst = np.inf
    for t in range(r.lane.shape[1]):
        a = np.flatnonzero(r.lane[:, t] >= 0)
        order = a[np.lexsort((r.s_lane[a, t], r.lane[a, t]))]
        same = r.lane[order[1:], t] == r.lane[order[:-1], t]
        gap = r.s_lane[order[1:], t] - r.s_lane[order[:-1], t] - 0.5 * (r.length[order[1:]] + r.length[order[:-1]])
        if same.any():
            worst = min(worst, gap[same].min())
    return worst


def _accelerations(r, dt=0.1):
    """Lateral and longitudinal accelerations from the true positions (central differences) after warm-up."""
    p = r.positions
    ok = r.active[:, 2:] & r.active[:, 1:-1] & r.active[:, :-2]
    ok[:, :WARMUP] = False
    v = (p[:, 2:] - p[:, :-2]) / (2 * dt)
    a = (p[:, 2:] - 2 * p[:, 1:-1] + p[:, :-2]) / dt ** 2
    speed = np.hypot(v[..., 0], v[..., 1])
    ok &= speed > 1.0
    lat = np.abs(v[..., 0] * a[..., 1] - v[..., 1] * a[..., 0]) / np.maximum(speed, 1e-9)
    lon = (v[..., 0] * a[..., 0] + v[..., 1] * a[..., 1]) / np.maximum(speed, 1e-9)
    return lat[ok], lon[ok]


@pytest.fixture(scope="module")
def runs():
    return _runs()


def test_speeds_gaps_and_accelerations_are_realistic(runs):
    maps, results = runs
    lats, lons = [], []
    for r in results:
        assert r.active.any(axis=1).all()
        speed = r.speed[r.active]
        assert speed.min() >= 0.0 and speed.max() <= max(CFG.v0[1], 9.0) + 1e-9     # never above the wish
        assert _min_same_lane_gap(r) > 0.0                                        # no overlaps on a lane
        lat, lon = _accelerations(r)
        lats.append(lat)
        lons.append(lon)
    lat, lon = np.concatenate(lats), np.concatenate(lons)
    print(f"\nlateral acceleration p50/p99/max {np.percentile(lat, 50):.2f} / {np.percentile(lat, 99):.2f} / "
          f"{lat.max():.2f}; longitudinal p1/p99 {np.percentile(lon, 1):.2f} / {np.percentile(lon, 99):.2f}")
    assert np.percentile(lat, 99) <= 1.1 * CFG.a_lat_max          # the curvature speed limit holds
    assert lat.max() <= 2.0 * CFG.a_lat_max
    assert np.mean(np.abs(lon) <= 9.0 + 1e-6) > 0.999               # IDM braking within [-9, a_max]
    assert np.percentile(lon, 99) <= 2.0 + 1e-6


def test_route_choice_lane_changes_stop_and_go_and_spawns(runs):
    _, results = runs
    turns = straights = lane_changes = stops = spawned = 0
    for r in results:
        g = r.graph
        prev, nxt = r.lane[:, :-1], r.lane[:, 1:]
        moved = (prev >= 0) & (nxt >= 0) & (prev != nxt)
        along = (g.successors[np.maximum(prev, 0)] == nxt[..., None]).any(axis=-1)
        lane_changes += (moved & ~along).sum()
        entering = moved & along & g.is_intersection[np.maximum(nxt, 0)]
        for a, t in zip(*np.nonzero(entering)):
            lane = nxt[a, t]
            p = g.points[g.first[lane]:g.first[lane] + g.n_points[lane]]
            d0, d1 = p[1] - p[0], p[-1] - p[-2]
            dpsi = np.angle(np.exp(1j * (np.arctan2(d1[1], d1[0]) - np.arctan2(d0[1], d0[0]))))
            turns += abs(dpsi) > np.deg2rad(40)
            straights += abs(dpsi) <= np.deg2rad(40)
        stopped = (r.speed < 0.1) & r.active
        stops += (stopped[:, WARMUP:].any(axis=1) & (r.speed[:, -1] > 2.0)).sum()           # stop, then go
        spawned += (~r.active[:, 0] & r.active.any(axis=1)).sum()
    assert turns > 5 and straights > 5
    assert lane_changes > 3 and stops > 0 and spawned > 5


def test_runs_are_deterministic_and_batching_keeps_maps_apart():
    maps, a = _runs(n_maps=3, seed=4, n_steps=40)
    _, b = _runs(n_maps=3, seed=4, n_steps=40)
    for ra, rb in zip(a, b):
        assert np.array_equal(ra.positions, rb.positions) and np.array_equal(ra.active, rb.active)
    single = simulate_traffic(maps[0], np.random.default_rng(11), 40)
    again = simulate_traffic_batch([maps[0]], np.random.default_rng(11), 40)[0]
    assert np.array_equal(single.positions, again.positions)
    for m, r in zip(maps, a):
        lo = np.min([l.centerline.min(axis=0) for l in m.lanes.values()], axis=0) - 5
        hi = np.max([l.centerline.max(axis=0) for l in m.lanes.values()], axis=0) + 5
        xy = r.positions[r.active]
        assert np.all((xy >= lo) & (xy <= hi))                  # every vehicle stays on its own map
        assert r.lane[r.active].max() < len(r.graph.ids)


def test_bad_inputs_raise_value_error():
    m = make_map(np.random.default_rng(0), "straight")
    with pytest.raises(ValueError, match="Generator"):
        simulate_traffic(m, 3, 10)
    with pytest.raises(ValueError, match="n_steps"):
        simulate_traffic(m, np.random.default_rng(0), 0)
    bike = LaneSegment(id=1, centerline=np.array([[0.0, 0.0], [10.0, 0.0]]),
                       left_boundary=np.array([[0.0, 1.0], [10.0, 1.0]]),
                       right_boundary=np.array([[0.0, -1.0], [10.0, -1.0]]), lane_type="BIKE")
    with pytest.raises(ValueError, match="no drivable lane"):
        build_lane_graph(MapData(lanes={1: bike}, drivable_areas=[]))
    with pytest.raises(ValueError, match="unknown option"):
        TrafficConfig.from_options(wobble=1.0)


# ------------------------------------------------------------------------------------- throughput

def test_throughput_is_measured(capsys):
    rng = np.random.default_rng(0)
    make_scenarios(rng, 20)                                        # warm caches
    start = time.process_time()
    scenes = make_scenarios(rng, 200)
    rate = len(scenes) / (time.process_time() - start)
    with capsys.disabled():
        print(f"\nmake_scenarios: {rate:.0f} scenes/s (CPU time, one process, runs_per_batch=16)")
    assert len(scenes) == 200


# ------------------------------------------------------------------------------------ real AV2 map

def _av2_map():
    return load_map(SAMPLE_SCENARIO_DIR / f"log_map_archive_{SAMPLE_SCENARIO_ID}.json")


def test_traffic_runs_on_the_real_av2_map():
    m = _av2_map()
    g = build_lane_graph(m)
    assert len(g.ids) == sum(l.lane_type in CFG.lane_types for l in m.lanes.values())
    results = [simulate_traffic(m, np.random.default_rng(seed), 90, graph=g) for seed in range(3)]
    for r in results:
        assert r.active.any(axis=1).sum() >= 10
        assert r.speed[r.active].max() <= CFG.v0[1] + 1e-9
        assert _min_same_lane_gap(r) > 0.0
        # vehicles stay close to the map's vehicle lanes
        centre = np.concatenate([l.centerline for l in m.lanes.values() if l.lane_type == "VEHICLE"])
        xy = r.positions[r.active][::7]
        assert np.hypot(*(xy[:, None] - centre[None]).transpose(2, 0, 1)).min(axis=1).max() < 4.0
    lat = np.concatenate([_accelerations(r)[0] for r in results])
    assert np.percentile(lat, 95) <= 1.1 * CFG.a_lat_max
    scenes = scenarios_on_map(m, np.random.default_rng(1), n_scenes=3, graph=g)
    assert scenes
    for s in scenes:
        validate_scenario(s)
