"""Tiny hand-built scenes for the stage-1 tests, run through the real preprocessing.

A two-lane straight road (two segments per lane, successor links, left / right neighbours) inside a
rectangular drivable area, a focal agent driving along the lower lane and a few other agents, all
rotated and shifted by a random world transform. ``tiny_preprocess_config`` shrinks the grid to
16 x 16 cells (coarse 4 x 4, horizon 6) so the whole stage 1 runs in milliseconds.
"""
import numpy as np

from goirl_ref.encoder.stage1 import Stage1Config
from goirl_ref.scene.preprocess import PreprocessConfig, preprocess
from goirl_ref.scene.scenario import LaneSegment, MapData, Scenario

N_OBSERVED, N_FUTURE = 8, 6


def tiny_preprocess_config(**overrides):
    base = dict(agent_radius=30.0, lane_radius=30.0, lane_spacing=2.0, lane_dilations=(1, 2),
                da_dilations=(1, 2), grid_size=16, coarse_factor=4, horizon=6)
    base.update(overrides)
    return PreprocessConfig(**base)


def tiny_stage1_config(**overrides):
    base = dict(feature=8, da_feature=4, agent_channels=(4, 8), agent_blocks=1, lane_dilations=(1, 2),
                lane_layers=1, da_blocks=1, att_layers=1, l2l_layers=1, d2d_blocks=1, radius_a2l=7.0,
                radius_d2l=2.0, radius_l2d=3.0, radius_l2a=6.0, radius_a2a=100.0, reward_channels=4,
                reward_groups=2, fine_size=16, coarse_size=4, horizon=6, n_iters=6, time_dependent=True)
    base.update(overrides)
    return Stage1Config(**base)


def _rect(x0, x1, y0, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def tiny_scenario(rng, with_lanes=True, with_drivable=True, n_others=3, scenario_id="tiny"):
    """A random two-lane road scene (world frame = random rotation + shift of the road frame)."""
    width = 3.5
    y_lanes = np.array([0.0, width]) + rng.uniform(-0.3, 0.3, size=2)
    lanes = {}
    if with_lanes:
        for k, y in enumerate(y_lanes):            # lane ids: 10*k + 1 (x < 0) -> 10*k + 2 (x >= 0)
            xs = [np.linspace(-22.0, 0.0, 5), np.linspace(0.0, 22.0, 5)]
            for j, x in enumerate(xs):
                lid = 10 * k + 1 + j
                c = np.column_stack([x, np.full_like(x, y) + 0.1 * np.sin(x / 5.0)])
                lanes[lid] = LaneSegment(
                    id=lid, centerline=c, left_boundary=c + [0, width / 2], right_boundary=c - [0, width / 2],
                    predecessors=[lid - 1] if j == 1 else [], successors=[lid + 1] if j == 0 else [],
                    left_neighbor=(lid + 10) if k == 0 else None, right_neighbor=(lid - 10) if k == 1 else None)
    drivable = [_rect(-22.0, 22.0, -width / 2 - 0.5, width * 1.5 + 0.5)] if with_drivable else []

    T = N_OBSERVED + N_FUTURE
    dt = 0.5
    n = 1 + n_others
    t = np.arange(T) * dt
    speed = rng.uniform(1.5, 3.0, size=n)
    x_now = np.concatenate([[0.0], rng.uniform(-12.0, 10.0, size=n_others)])
    lane_of = np.concatenate([[0], rng.integers(0, 2, size=n_others)])
    x = x_now[:, None] + speed[:, None] * (t[None, :] - t[N_OBSERVED - 1])
    y = y_lanes[lane_of][:, None] + 0.05 * rng.standard_normal((n, T))
    road = np.stack([x, y], axis=-1)                                              # N, T, 2
    valid = np.ones((n, T), dtype=bool)
    valid[1:, :rng.integers(0, 4)] = False                                         # late appearances
    angle, shift = rng.uniform(-np.pi, np.pi), rng.uniform(-50.0, 50.0, size=2)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    world = lambda p: np.asarray(p) @ rot.T + shift                                # noqa: E731
    positions = np.where(valid[..., None], world(road), 0.0)
    for lane in lanes.values():
        for name in ("centerline", "left_boundary", "right_boundary"):
            setattr(lane, name, world(getattr(lane, name)))
    velocities = np.zeros_like(positions)
    velocities[:, 1:] = np.diff(positions, axis=1) / dt
    return Scenario(
        scenario_id=scenario_id, positions=positions, valid=valid,
        headings=np.full((n, T), angle), velocities=velocities,
        track_ids=[f"a{i}" for i in range(n)], object_types=["vehicle"] * n,
        track_categories=np.array([3] + [2] * n_others), focal_index=0, n_observed=N_OBSERVED,
        timestamps=t, map=MapData(lanes=lanes, drivable_areas=[world(p) for p in drivable]))


def tiny_scenes(rng, n_scenes, config=None, **scenario_kwargs):
    """``n_scenes`` preprocessed SceneInputs (tiny grid)."""
    config = config or tiny_preprocess_config()
    return [preprocess(tiny_scenario(rng, scenario_id=f"tiny{b}", **scenario_kwargs), config)
            for b in range(n_scenes)]
