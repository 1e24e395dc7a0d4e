"""reward_probe: cell classes on the coarse grid and the mean stage-1 reward per class, before / after a block."""
import numpy as np
import pytest

from goirl_ref.encoder import init_stage1
from goirl_ref.reward_probe import cell_classes, ordering_table, reward_ordering, stage1_rewards
from goirl_ref.scene.barricade import block
from goirl_ref.scene.preprocess import preprocess
from stage1_scenes import tiny_preprocess_config, tiny_scenario, tiny_stage1_config

REGION = np.array([[3.5, -3.0], [8.0, -3.0], [8.0, 3.0], [3.5, 3.0]])     # agent frame: centres (6, +-2)


def _pairs(rng, n=3):
    config = tiny_preprocess_config()
    scenarios = [tiny_scenario(rng, scenario_id=f"t{b}") for b in range(n)]
    scenes = [preprocess(s, config) for s in scenarios]
    blocked = [preprocess(block(s, scene.to_world_frame(REGION)), config) for s, scene in zip(scenarios, scenes)]
    return scenes, blocked


def test_cell_classes_by_hand(rng):
    scene = _pairs(rng, 1)[0][0]
    c = cell_classes(scene, REGION)
    centres = scene.coarse_grid.cell_centers()
    np.testing.assert_array_equal(np.argwhere(c["blocked"]), np.argwhere((np.abs(centres[..., 0] - 6) < 1e-9)
                                                                          & (np.abs(centres[..., 1]) == 2)))
    demo = scene.demo_cells[:scene.demo_length]
    assert c["demonstrated"][demo[:, 0], demo[:, 1]].all() and c["demonstrated"].sum() == len(np.unique(demo, axis=0))
    assert not (c["road_ahead"] & (c["demonstrated"] | c["blocked"])).any()
    assert not (c["off_road"] & c["blocked"]).any() and c["off_road"].any() and c["road_ahead"].any()
    assert np.all(centres[c["road_ahead"]][:, 0] > 0)


def test_reward_ordering_equals_the_per_scene_means(rng):
    scenes, blocked = _pairs(rng)
    config = tiny_stage1_config()
    params = init_stage1(rng, config)
    out = reward_ordering(params, scenes, config, blocked, [REGION] * len(scenes))
    R0, R1 = stage1_rewards(params, scenes, config), stage1_rewards(params, blocked, config)
    classes = [cell_classes(s, REGION) for s in scenes]
    for name in ("demonstrated", "road_ahead", "off_road", "blocked"):
        assert out["before"][name] == pytest.approx(np.mean([r[c[name]].mean() for r, c in zip(R0, classes)]))
        assert out["after"][name] == pytest.approx(np.mean([r[c[name]].mean() for r, c in zip(R1, classes)]))
    change = np.mean([(b - a)[c["blocked"]].mean() for a, b, c in zip(R0, R1, classes)])
    assert out["blocked_change"] == pytest.approx(change) and abs(change) > 0     # the block changes R there
    assert out["n_scenes"] == 3 and out["cells_per_scene"]["blocked"] == 2.0
    assert "| blocked |" in ordering_table(out)
    assert "after" not in reward_ordering(params, scenes, config)
    with pytest.raises(ValueError, match="both"):
        reward_ordering(params, scenes, config, blocked)


def test_reward_ordering_reads_given_reward_maps(rng):
    scenes, blocked = _pairs(rng)
    config = tiny_stage1_config()
    params = init_stage1(rng, config)
    R0, R1 = stage1_rewards(params, scenes, config), stage1_rewards(params, blocked, config)
    computed = reward_ordering(params, scenes, config, blocked, [REGION] * 3)
    assert reward_ordering(params, scenes, config, blocked, [REGION] * 3, rewards=(R0, R1)) == computed
    shifted = reward_ordering(params, scenes, config, blocked, [REGION] * 3, rewards=(R0 - 1.0, R1))
    assert shifted["before"]["blocked"] == pytest.approx(computed["before"]["blocked"] - 1.0)   # the maps are used
    with pytest.raises(ValueError, match="reward maps of shape"):
        reward_ordering(params, scenes, config, blocked, [REGION] * 3, rewards=(R0[:2], R1))
    with pytest.raises(ValueError, match="reward maps of shape"):
        reward_ordering(params, scenes, config, blocked, [REGION] * 3, rewards=(R0, None))
