"""Scene recording: manoeuvre classification by hand, recording (noise, view radius, track categories)
and the focal choice (junction-decision and turn shares over 200 scenes)."""
from dataclasses import replace

import numpy as np
import pytest

from goirl_ref.scene.scenario import validate_scenario
from goirl_ref.scene.synthetic import make_map, make_scenarios
from goirl_ref.scene.synthetic.recording import RecordingConfig, classify_future, classify_futures, scenarios_on_map

CFG = RecordingConfig()


# ---------------------------------------------------------------------------------------- by hand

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
