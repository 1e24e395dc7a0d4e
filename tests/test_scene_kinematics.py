"""Focal kinematics: kinds by hand, the focal_mix option (shares, drivable area, acceleration limits,
default unchanged bit for bit), parked cars, the realism report / comparison, manifest handling."""
import hashlib
import json
from argparse import Namespace
from dataclasses import replace

import numpy as np
import pytest
from matplotlib.path import Path as PolygonPath

from goirl_ref import commands
from goirl_ref.scene.provenance import content_fingerprint
from goirl_ref.scene.synthetic import dataset, make_map, make_scenario, make_scenarios, simulate_traffic
from goirl_ref.scene.synthetic.kinematics import (FOCAL_KINDS, LOT_ACROSS_SHARE, LOT_DRIVABLE_SHARE, LOT_SHARE,
                                                  REAL_FOCAL_SHARES, displacement_speed, focal_kinds, focal_shares,
                                                  park_vehicles)
from goirl_ref.scene.synthetic.realism import (PLACEMENTS, REAL_LOGS_DIR, placement, realism_comparison,
                                              realism_distance, realism_report, real_windows)
from goirl_ref.scene.synthetic.recording import MIX_RECORDING, MIX_TRAFFIC, RecordingConfig, split_options

T = np.arange(50) * 0.1


def _track(kind):
    """(50, 2) true tracks of each kind along +x."""
    if kind == "stationary":
        x = 0 * T + 5.0
    elif kind == "starting":                       # at rest 2 s, then 2 m/s^2
        x = np.where(T < 2.0, 0.0, (T - 2.0) ** 2)
    elif kind == "stopping":                       # 6 m/s, braking at 2 m/s^2 from 1 s: at rest from 4 s
        x = np.where(T < 1.0, 6 * T, 6.0 + 9.0 - np.maximum(4.0 - T, 0.0) ** 2)
    elif kind == "slow":
        x = 1.0 * T
    else:
        x = 8.0 * T
    return np.stack([x, 0 * T], axis=1)


def test_focal_kinds_by_hand():
    xy = np.stack([_track(k) for k in FOCAL_KINDS])
    assert focal_kinds(xy, 0.1).tolist() == list(FOCAL_KINDS)
    assert displacement_speed(xy, 0.1)[4] == pytest.approx(np.zeros(40))           # stationary
    assert displacement_speed(xy, 0.1)[0] == pytest.approx(np.full(40, 8.0))
    with pytest.raises(ValueError, match="need \\(C, T, 2\\) tracks"):
        focal_kinds(np.zeros((2, 10, 2)), 0.1)


def test_focal_mix_option_is_checked_and_sets_traffic_defaults():
    assert focal_shares("synthetic") is None
    assert focal_shares("real")["stationary"] == pytest.approx(0.666 / 0.999)
    assert focal_shares((1, 1, 0, 0, 2)) == dict(moving=0.25, slow=0.25, starting=0.0, stopping=0.0, stationary=0.5)
    for bad in ("parked", (1, 2), (1, 0, 0, 0, -1), (0, 0, 0, 0, 0), (np.nan, 1, 1, 1, 1), ["real"], None):
        with pytest.raises(ValueError, match="focal_mix"):
            RecordingConfig(focal_mix=bad)
    traffic, recording = split_options(focal_mix="real")
    assert recording.focal_mix == "real" and recording.junction_share == MIX_RECORDING["junction_share"] == 0.0
    assert (traffic.parked_density, traffic.stop_share, traffic.stop_wait) == (
        MIX_TRAFFIC["parked_density"], MIX_TRAFFIC["stop_share"], MIX_TRAFFIC["stop_wait"])
    traffic, recording = split_options(focal_mix="real", parked_density=0.01, junction_share=0.5)
    assert traffic.parked_density == 0.01 and traffic.stop_share == MIX_TRAFFIC["stop_share"]
    assert recording.junction_share == 0.5
    traffic, recording = split_options()
    assert (traffic.parked_density, traffic.stop_share, traffic.stop_wait, recording.focal_mix,
            recording.junction_share) == (0.0, 0.1, (1.0, 3.0), "synthetic", 0.85)


# ------------------------------------------------------------------------- default output unchanged

def _exact_fingerprint(scenes):
    digest = hashlib.sha256()
    for s in scenes:
        digest.update(s.scenario_id.encode() + s.city.encode() + str(s.focal_index).encode())
        for a in (s.positions, s.valid, s.headings, s.velocities, s.timestamps, s.track_categories):
            digest.update(np.ascontiguousarray(a).tobytes())
    return digest.hexdigest()[:16]


@pytest.mark.parametrize("seed,layout,rounded,exact", [(0, None, "5a3c519a515b9004", "8de372672c51e10a"),
                                                       (1, "crossing", "c14585723bcedaf5", "9e2f273da658972f"),
                                                       (2, "straight", "320777f9549ffd73", "735652c3d57d12ec")])
def test_default_generator_output_is_bit_identical_to_before_the_option(seed, layout, rounded, exact):
    """Fingerprints recorded with the generator before focal_mix / parked_density / stop_wait existed:
    ``provenance.content_fingerprint`` (arrays rounded to 1e-6) and a sha256 of the raw float64 bytes.
    The raw one pins the last bits, which differ between CPUs (see test_scene_toy_data); the rounded
    one tells such a difference from a change of the generator."""
    scenes = make_scenarios(np.random.default_rng(seed), 6, layout, runs_per_batch=3)
    assert content_fingerprint(scenes) == rounded, "the default generator output changed"
    assert _exact_fingerprint(scenes) == exact, ("raw bytes differ while the 1e-6-rounded fingerprint matches: "
                                                 "a last-bit difference of this CPU, not a generator change")


# ------------------------------------------------------------------------------------ the mix

def _on_drivable_area(scenario):
    xy = scenario.positions[scenario.valid]
    inside = np.zeros(len(xy), dtype=bool)
    for polygon in scenario.map.drivable_areas:
        inside |= PolygonPath(polygon).contains_points(xy)
    return inside


@pytest.mark.parametrize("mix", [(0.2, 0.2, 0.2, 0.2, 0.2), "real"])
def test_focal_mix_gives_the_requested_shares_on_the_drivable_area(mix):
    n = 40
    scenes = make_scenarios(np.random.default_rng(5), n, focal_mix=mix, runs_per_batch=8)
    kinds = focal_kinds(np.stack([s.positions[s.focal_index] for s in scenes]), 0.1)     # recorded tracks
    shares = focal_shares(mix)
    for kind in FOCAL_KINDS:
        assert abs(np.sum(kinds == kind) - shares[kind] * n) <= 3, (kind, np.sum(kinds == kind))
    for s in scenes:                  # every vehicle that moves is on the drivable area (lot cars may not be)
        first = s.positions[np.arange(s.n_agents), np.argmax(s.valid, axis=1)]
        travel = np.where(s.valid, np.hypot(*(s.positions - first[:, None]).transpose(2, 0, 1)), 0.0)
        moves = np.repeat(travel.max(axis=1, keepdims=True) > 1.0, s.valid.shape[1], axis=1)
        on = np.zeros(s.valid.shape, dtype=bool)
        on[s.valid] = _on_drivable_area(s)
        assert on[moves & s.valid].all(), s.scenario_id
        assert moves.any()


def test_starting_and_stopping_focals_keep_acceleration_limits():
    """IDM: speeding up at most a_max <= 2 m/s^2, braking at most the 9 m/s^2 clip (1-s means of the
    recorded tracks)."""
    scenes = make_scenarios(np.random.default_rng(8), 30, focal_mix=(0, 0, 0.5, 0.5, 0), runs_per_batch=8)
    xy = np.stack([s.positions[s.focal_index] for s in scenes])
    kinds = focal_kinds(xy, 0.1)
    assert np.sum(kinds == "starting") >= 12 and np.sum(kinds == "stopping") >= 12
    v = displacement_speed(xy, 0.1)
    accel = v[:, 10:] - v[:, :-10]                      # over 1 s
    assert accel.max() <= 2.1 and accel.min() >= -9.0
    assert np.all(v[kinds == "starting", 0] < 0.5) and np.all(v[kinds == "stopping", -1] < 0.5)


def test_parked_cars_stand_in_bays_and_lots_beside_the_rightmost_lanes():
    """Bay cars on an added drivable rectangle beside the lane, heading along it; lot cars further out,
    along or across the lane, some with their space on the drivable area; every parked car clear of
    every lane, standing still. Shares near LOT_SHARE / LOT_ACROSS_SHARE / LOT_DRIVABLE_SHARE."""
    rng = np.random.default_rng(3)
    maps = [make_map(rng, "straight") for _ in range(10)]
    counts = dict(cars=0, lot=0, across=0, lot_on=0)
    for map_data in maps:
        result = simulate_traffic(map_data, rng, 40)
        grown, parked_map = park_vehicles(result, map_data, rng, density=1 / 10)
        k = len(grown.length) - len(result.length)
        assert k >= 3
        xy, heading = grown.positions[-k:], grown.headings[-k:, 0]
        assert np.all(grown.active[-k:]) and np.all(grown.speed[-k:] == 0.0) and np.all(xy == xy[:, :1])
        centre = xy[:, 0]
        spaces = parked_map.drivable_areas[len(map_data.drivable_areas):]
        on = np.zeros(k, dtype=bool)
        for polygon in spaces:
            on |= PolygonPath(polygon).contains_points(centre)
        assert on.sum() == len(spaces) <= k                   # one added space per car on the drivable area
        distance = np.full(k, np.inf)
        lane_heading = np.zeros(k)
        for lane in map_data.lanes.values():        # clear of every lane: > half lane width + 0.9 m off its centre
            c = np.asarray(lane.centerline)
            d = np.hypot(*(centre[:, None] - c[None]).transpose(2, 0, 1))
            half = 0.5 * np.hypot(*(lane.left_boundary[0] - lane.right_boundary[0]))
            assert np.all(d.min(axis=1) > half + 0.9)
            nearer = d.min(axis=1) < distance
            tangent = np.diff(c, axis=0)[np.minimum(d.argmin(axis=1), len(c) - 2)]
            lane_heading = np.where(nearer, np.arctan2(tangent[:, 1], tangent[:, 0]), lane_heading)
            distance = np.minimum(distance, d.min(axis=1))
        off = np.abs((heading - lane_heading + np.pi / 2) % np.pi - np.pi / 2)
        assert np.all((off < 1e-6) | (np.abs(off - np.pi / 2) < 1e-6))     # along the lane or at right angles
        lot = distance > 3.4                                   # bays stand 2.85 m out, lots from 3.95 m
        assert np.all(on[~lot])
        counts["cars"] += k
        counts["lot"] += lot.sum()
        counts["across"] += (lot & (off > 1.0)).sum()
        counts["lot_on"] += (lot & on).sum()
    assert counts["cars"] >= 100
    assert abs(counts["lot"] / counts["cars"] - LOT_SHARE) < 0.12
    assert abs(counts["across"] / counts["lot"] - LOT_ACROSS_SHARE) < 0.15
    assert abs(counts["lot_on"] / counts["lot"] - LOT_DRIVABLE_SHARE) < 0.15
    same, same_map = park_vehicles(result, map_data, rng, density=0.0)
    assert same is result and same_map is map_data


# ---------------------------------------------------------------------------------- realism report

def _stationary_scene():
    s = make_scenario(np.random.default_rng(0), "straight")
    f = s.focal_index
    positions, velocities, headings = s.positions.copy(), s.velocities.copy(), s.headings.copy()
    positions[f], velocities[f], headings[f] = [12.0, -3.0], 0.0, 0.7
    return replace(s, positions=positions, velocities=velocities, headings=headings)


def test_realism_report_of_a_stationary_track():
    report = realism_report([_stationary_scene()] * 3)
    assert report["n_scenes"] == 3
    assert report["kinds"] == dict(moving=0.0, slow=0.0, starting=0.0, stopping=0.0, stationary=1.0)
    for name in ("speed", "acceleration", "yaw_rate", "distance"):
        assert report[name] == dict(p5=0.0, p50=0.0, p95=0.0), name
    assert report["maneuvers"]["stationary"] == 1.0
    assert report["constant_velocity"] == dict(min_ade=0.0, min_fde=0.0, miss_rate=0.0)
    where = placement(_stationary_scene())
    assert report["stationary_placement"] == {
        "in lane": float(where["lane_distance"] < 1.5), "beside a lane": float(1.5 <= where["lane_distance"] < 4.0),
        "away from the lanes": float(where["lane_distance"] >= 4.0),
        "off the drivable area": float(not where["on_drivable"]), "across the lane": float(where["across"])}


def test_placement_of_a_hand_built_stationary_focal():
    """Lane distance, drivable area and "across" of a focal put by hand on the straight layout's lanes."""
    s = _stationary_scene()
    f, p = s.focal_index, s.n_observed - 1
    lane = next(iter(s.map.lanes.values()))
    c = np.asarray(lane.centerline)
    direction = np.arctan2(*(c[1] - c[0])[::-1])
    normal = np.array([-np.sin(direction), np.cos(direction)])
    for offset, turn, lane_distance_below, on, across in ((0.0, 0.0, 0.3, True, False),
                                                         (0.0, np.pi / 2, 0.3, True, True),
                                                         (0.0, np.pi + 0.2, 0.3, True, False),
                                                         (60.0, 0.0, np.inf, False, False)):
        positions, headings = s.positions.copy(), s.headings.copy()
        positions[f] = c[len(c) // 2] + offset * normal
        headings[f] = direction + turn
        where = placement(replace(s, positions=positions, headings=headings))
        assert where["on_drivable"] == on and where["across"] == across, (offset, turn, where)
        if np.isfinite(lane_distance_below):
            assert where["lane_distance"] < lane_distance_below
        else:
            assert where["lane_distance"] > 4.0


def _hand_samples(speed_shift=0.0, kinds=("moving", "stationary"), maneuvers=("straight", "stationary"),
                  lane_distance=(0.0, 0.5)):
    """A two-window ``focal_samples`` dict by hand (per-step samples of five steps)."""
    return dict(speed=np.array([0.0, 1.0, 2.0, 3.0, 4.0]) + speed_shift, acceleration=np.array([-1.0, 0.0, 1.0, 0.0, 0.0]),
                distance=np.array([0.0, 10.0]), kind=np.array(kinds), maneuver=np.array(maneuvers),
                lane_distance=np.array(lane_distance), on_drivable=np.array([True, True]),
                across=np.array([False, False]))


def test_realism_distance_by_hand():
    """Zero for a set against itself; a shift of the speeds by c adds c / sd(real speeds); the share terms
    are total-variation distances (kinds, manoeuvres) and the mean placement difference."""
    real = _hand_samples()
    d = realism_distance(real, real)
    assert set(d) == {"speed", "acceleration", "distance", "kinds", "stationary_placement", "maneuvers", "total"}
    assert all(v == 0.0 for v in d.values())
    shifted = realism_distance(_hand_samples(speed_shift=0.5), real)
    assert shifted["speed"] == pytest.approx(0.5 / np.std([0.0, 1, 2, 3, 4]), rel=1e-12)
    assert shifted["total"] == pytest.approx(shifted["speed"], rel=1e-12)
    other = realism_distance(_hand_samples(kinds=("moving", "slow"), maneuvers=("left", "stationary"),
                                           lane_distance=(0.0, 5.0)), real)
    assert other["kinds"] == pytest.approx(0.5) and other["maneuvers"] == pytest.approx(0.5)
    assert other["stationary_placement"] == 1.0      # no stationary focal: the largest placement distance
    moved = realism_distance(_hand_samples(lane_distance=(0.0, 5.0)), real)   # in lane -> away from the lanes
    assert moved["stationary_placement"] == pytest.approx(2 / len(PLACEMENTS))
    with pytest.raises(ValueError, match="distance: samples must be finite"):
        realism_distance(real, {**real, "distance": np.array([1.0, 1.0])})


def test_realism_comparison_writes_table_and_figure(tmp_path):
    s = make_scenario(np.random.default_rng(0), "straight")
    moving = replace(s, positions=s.positions.copy())
    moving.positions[s.focal_index] = np.stack([8.0 * s.timestamps, 0 * s.timestamps], axis=1)     # 8 m/s
    reports = realism_comparison([moving, moving], [_stationary_scene()], tmp_path)
    assert reports["synthetic"]["kinds"]["moving"] == 1.0 and reports["real"]["kinds"]["stationary"] == 1.0
    assert reports["synthetic"]["distance"]["p50"] == pytest.approx(8.0 * 4.9)
    table = (tmp_path / "realism_comparison.md").read_text()
    assert "| kind stationary | 0.0 | 1.0 |" in table and "| focal speed p50 (m/s) | 8.0 | 0.0 |" in table
    assert json.loads((tmp_path / "realism_comparison.json").read_text())["real"]["n_scenes"] == 1
    png = (tmp_path / "realism_comparison.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    with pytest.raises(ValueError, match="not valid at every step"):
        bad = replace(s, valid=s.valid.copy())
        bad.valid[s.focal_index, 3] = False
        realism_report([bad])


@pytest.mark.skipif(not REAL_LOGS_DIR.is_dir(), reason=f"real sensor logs not found at {REAL_LOGS_DIR}")
def test_real_log_shares_and_generate_writes_the_comparison(tmp_path):
    windows = real_windows()
    kinds = realism_report(windows)["kinds"]
    assert len(windows) == 986
    assert kinds == pytest.approx(REAL_FOCAL_SHARES, abs=6e-4)           # the recorded shares
    manifest = dataset.generate_dataset(tmp_path, 2, 0, 3, seed=1, progress=False, chunk_size=4,
                                        real_logs=REAL_LOGS_DIR)
    assert manifest["report"]["comparison"] == "realism_comparison.md"
    table = (tmp_path / "realism_comparison.md").read_text()
    assert f"| kind stationary | {realism_report(tmp_path / 'test')['kinds']['stationary']} | 0.6663 |" in table
    assert (tmp_path / "realism_comparison.png").stat().st_size > 10_000


# ---------------------------------------------------------------------------------------- manifest

def _generate(out, **kw):
    return dataset.generate_dataset(out, 4, 0, 2, seed=2, progress=False, chunk_size=2, **kw)


def test_recheck_keeps_the_finished_manifest_until_a_file_is_rewritten(tmp_path, monkeypatch):
    _generate(tmp_path)
    path = tmp_path / "manifest.json"
    finished = path.read_text()
    assert json.loads(finished)["complete"] is True

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(dataset, "realism_report", interrupted)       # interrupt after the re-check
    with pytest.raises(KeyboardInterrupt):
        _generate(tmp_path)
    assert path.read_text() == finished
    monkeypatch.setattr(dataset, "save_scenario_npz", interrupted)    # interrupt writing a missing file
    dataset.scene_path(tmp_path, "train", 3).unlink()
    with pytest.raises(KeyboardInterrupt):
        _generate(tmp_path)
    assert json.loads(path.read_text())["complete"] is False
    monkeypatch.undo()
    again = _generate(tmp_path)
    assert again["complete"] and again["written"] == 2 and again["skipped"] == 4
    assert json.loads(path.read_text()) == again
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")) == []


def test_generate_main_records_the_focal_mix_in_the_manifest(tmp_path, monkeypatch):
    monkeypatch.setattr(dataset, "REAL_LOGS_DIR", tmp_path / "no_logs")           # no comparison here
    args = Namespace(out=str(tmp_path / "data"), n_train=0, n_val=0, n_test=3, seed=1, focal_mix="real",
                     allow_stale=False, real_maps=None, real_map_share=0.0)
    assert commands.generate_main(args) == 0
    manifest = json.loads((tmp_path / "data" / "manifest.json").read_text())
    traffic = manifest["settings"]["traffic"]
    assert traffic["focal_mix"] == "real" and traffic["parked_density"] == MIX_TRAFFIC["parked_density"]
    assert traffic["stop_wait"] == list(MIX_TRAFFIC["stop_wait"]) and "comparison" not in manifest["report"]
    with pytest.raises(ValueError, match="other settings"):          # the same folder, the default mix
        commands.generate_main(Namespace(**{**vars(args), "focal_mix": "synthetic"}))
