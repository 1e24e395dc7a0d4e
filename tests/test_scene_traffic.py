"""Traffic model: IDM / classification by hand, realism of runs on every layout and on the real AV2 map,
determinism, recording (noise, view radius), the junction-decision share and the throughput."""
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from goirl_ref.scene.scenario import LaneSegment, MapData, validate_scenario
from goirl_ref.scene.synthetic import LAYOUTS, make_map, make_scenarios
from goirl_ref.scene.traffic import (TrafficConfig, build_lane_graph, classify_future, classify_futures,
                                     idm_acceleration, scenarios_on_map, simulate_traffic, simulate_traffic_batch)

SAMPLE_ROOT = Path(__file__).resolve().parents[2] / "shared" / "av2_sample"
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


def _track(kind):
    t = np.arange(50) * 0.1
    if kind == "straight":
        return np.stack([8 * t, 0 * t], axis=1)
    if kind in ("left", "right"):                 # straight, then a quarter circle of radius 12 m at 6 m/s
        sign = 1 if kind == "left" else -1
        phi = np.clip((t - 2.0) * 6 / 12, 0, np.pi / 2)
        x = np.where(t < 2.0, 6 * (t - 2.0), 12 * np.sin(phi))
        y = np.where(t < 2.0, 0.0, sign * 12 * (1 - np.cos(phi)))
        return np.stack([x, y], axis=1)
    if kind == "lane_change":                     # 3.5 m to the left during the future
        y = 3.5 * np.clip((t - 2.0) / 2.5, 0, 1)
        return np.stack([10 * t, y], axis=1)
    if kind == "stationary":
        return np.zeros((50, 2)) + [3.0, 4.0]
    if kind == "bend":                            # constant curvature, 20 degrees over the future
        s = 9 * t
        kappa = np.deg2rad(20) / (9 * 3.0)
        return np.stack([np.sin(kappa * s) / kappa, (1 - np.cos(kappa * s)) / kappa], axis=1)
    raise ValueError(kind)


@pytest.mark.parametrize("kind,expected", [("straight", "straight"), ("left", "left"), ("right", "right"),
                                           ("lane_change", "lane_change"), ("stationary", "stationary"),
                                           ("bend", "straight")])
def test_classify_future_by_hand(kind, expected):
    assert classify_future(_track(kind), 20) == expected
    angle = 0.7                                   # invariant to rotation
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    assert classify_futures((_track(kind) @ rot.T)[None], 20)[0] == expected
    with pytest.raises(ValueError, match="n_observed"):
        classify_future(_track(kind), 48)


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


# -------------------------------------------------------------------------------------- recording

def test_recording_noise_view_radius_and_categories():
    m = make_map(np.random.default_rng(2), "crossing")
    clean = scenarios_on_map(m, np.random.default_rng(9), n_scenes=3, config=replace(CFG, position_noise=0.0),
                             with_info=True)
    noisy = scenarios_on_map(m, np.random.default_rng(9), n_scenes=3, config=CFG, with_info=True)
    assert len(clean) == len(noisy) >= 2
    for (c, ci), (s, si) in zip(clean, noisy):
        validate_scenario(s)
        assert ci == si and c.track_ids == s.track_ids and np.array_equal(c.valid, s.valid)
        error = (s.positions - c.positions)[s.valid]
        assert 0.6 * CFG.position_noise < error.std() < 1.4 * CFG.position_noise
        lag = (s.positions - c.positions)[:, 1:][s.valid[:, 1:] & s.valid[:, :-1]]
        lag0 = (s.positions - c.positions)[:, :-1][s.valid[:, 1:] & s.valid[:, :-1]]
        assert np.corrcoef(lag.ravel(), lag0.ravel())[0, 1] > 0.7            # AR(1) tracking noise
        f = c.focal_index
        assert c.valid[f].all() and c.track_categories[f] == 3
        distance = np.hypot(*(c.positions - c.positions[f][None]).transpose(2, 0, 1))
        assert np.all(distance[c.valid] <= CFG.view_radius + 1e-6)           # visible only near the focal
        others = np.arange(c.n_agents) != f
        assert np.array_equal(c.track_categories[others] == 2, c.valid[others].all(axis=1))


def test_focal_choice_decision_share_over_200_scenes():
    scenes = make_scenarios(np.random.default_rng(2025), 200, with_info=True)
    junction = [(s, info) for s, info in scenes if info.junction]
    turning = np.mean([info.maneuver in ("left", "right") for _, info in junction])
    recorded = classify_futures(np.stack([s.positions[s.focal_index] for s, _ in scenes]), 20)
    agree = np.mean([r == info.maneuver for r, (_, info) in zip(recorded, scenes)])
    entering = sum(bool(((~s.valid[:, :-1]) & s.valid[:, 1:]).any()) for s, _ in scenes)
    print(f"\njunction scenes {len(junction) / len(scenes):.2f}, turning among them {turning:.2f}, "
          f"recorded labels agree {agree:.2f}, scenes with an agent entering view {entering}")
    assert len(junction) >= 0.2 * len(scenes)
    assert 0.25 <= turning <= 0.75
    assert agree > 0.9
    assert entering > 50
    p = 19
    for s, _ in scenes:
        f = s.focal_index
        assert np.hypot(*s.velocities[f, p]) > 1.5
        assert np.hypot(*(s.positions[f, p:] - s.positions[f, p]).T).max() < 45.0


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
    paths = sorted(SAMPLE_ROOT.glob("*/log_map_archive_*.json")) if SAMPLE_ROOT.is_dir() else []
    if not paths:
        pytest.skip("Argoverse 2 sample not found at ../shared/av2_sample")
    from goirl_ref.scene.av2 import load_map
    return load_map(paths[0])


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
