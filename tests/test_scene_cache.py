"""The on-disk scene cache: exact round trip, reuse and invalidation, crash safety, and a whole tiny run
whose every checkpoint and number equals the in-memory run bit for bit."""
import json
from dataclasses import fields, replace

import numpy as np
import pytest
from scipy import sparse

from goirl_ref import commands, experiments as ex, model, nn
from goirl_ref.irl.grid import Grid
from goirl_ref.model import GoIRLConfig
from goirl_ref.scene import cache as sc
from goirl_ref.scene.preprocess import PreprocessConfig, SceneInputs
from goirl_ref.scene.synthetic.dataset import generate_dataset

BASE = GoIRLConfig()
TINY = replace(BASE, preprocess=PreprocessConfig(grid_size=40, horizon=10),
               stage1=replace(BASE.stage1, fine_size=40, coarse_size=10, horizon=10, n_iters=10),
               stage2=replace(BASE.stage2, n_plans_eval=50))


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data")
    generate_dataset(out, n_train=8, n_val=4, n_test=6, seed=5, progress=False, report=False)
    return out


@pytest.fixture(scope="module")
def scenarios(tiny_data):
    return ex.load_split_scenarios(tiny_data, "train")


def assert_same_scene(a: SceneInputs, b: SceneInputs):
    """Every field equal in value, dtype and type (CSR: data, indices, indptr and shape)."""
    for f in fields(SceneInputs):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert type(x) is type(y), f.name
        pairs = list(zip(x, y)) if isinstance(x, tuple) and x and sparse.issparse(x[0]) else [(x, y)]
        for u, v in pairs:
            if sparse.issparse(u):
                assert u.shape == v.shape, f.name
                for part in ("data", "indices", "indptr"):
                    assert getattr(u, part).dtype == getattr(v, part).dtype, f.name
                    np.testing.assert_array_equal(getattr(u, part), getattr(v, part), err_msg=f.name)
            elif isinstance(u, np.ndarray):
                assert u.dtype == v.dtype and u.shape == v.shape, f.name
                np.testing.assert_array_equal(u, v, err_msg=f.name)
            else:
                assert u == v, f.name


def test_save_load_scene_is_exact(scenarios, tmp_path):
    scenes, _, _ = ex.prepare(scenarios[:3], TINY)
    for j, scene in enumerate(scenes):
        path = sc.save_scene(scene, tmp_path / f"s{j}.npz", key="k")
        back = sc.load_scene(path, key="k")
        assert_same_scene(scene, back)
        assert isinstance(back.fine_grid, Grid) and back.fine_grid == scene.fine_grid
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s0.npz", "s1.npz", "s2.npz"]    # no temporary left
    with pytest.raises(ValueError, match=r"s0\.npz: scene-cache scene file of format .* and key k, expected "):
        sc.load_scene(tmp_path / "s0.npz", key="other")


def test_prepare_cached_matches_prepare_and_is_reused(scenarios, tmp_path, monkeypatch):
    scenes, kept, skipped = ex.prepare(scenarios, TINY)
    cache, kept_c, skipped_c = sc.prepare_cached(scenarios, TINY, tmp_path, ex.prepare)
    assert isinstance(cache, sc.SceneCache) and len(cache) == len(scenes) == 8
    assert [s.scenario_id for s in kept_c] == [s.scenario_id for s in kept] and skipped_c == skipped
    for i in range(len(scenes)):
        assert_same_scene(cache[i], scenes[i])
    assert [s.scenario_id for s in cache] == [s.scenario_id for s in scenes]         # iteration stops at the end
    part = cache[2:5]
    assert isinstance(part, sc.SceneCache) and len(part) == 3
    assert_same_scene(part[0], scenes[2])
    assert_same_scene(cache[np.array([6, 1])][1], scenes[1])
    for name in ("focal_future", "focal_history"):
        args = (TINY.stage2.t_f,) if name == "focal_future" else ()
        got, want = getattr(model, name)(sc.summaries(cache), *args), getattr(model, name)(scenes, *args)
        np.testing.assert_array_equal(got[0] if name == "focal_future" else got,
                                      want[0] if name == "focal_future" else want)
    assert [s.scenario_id for s in sc.summaries(part)] == [s.scenario_id for s in scenes[2:5]]
    # the same key reads the folder back without preprocessing anything
    monkeypatch.setattr(ex, "preprocess", lambda *a, **k: pytest.fail("preprocessed again"))
    again, kept_again, skipped_again = sc.prepare_cached(scenarios, TINY, tmp_path, ex.prepare)
    assert again.folder == cache.folder and skipped_again == skipped
    assert [s.scenario_id for s in kept_again] == [s.scenario_id for s in kept]
    assert_same_scene(again[7], scenes[7])
    monkeypatch.undo()
    # another preprocess config, or other data, is another key and another folder
    other = replace(TINY, preprocess=replace(TINY.preprocess, lane_spacing=3.0))
    assert sc.cache_key(scenarios, other) != cache.key != sc.cache_key(scenarios[:7], TINY)
    moved = [replace(scenarios[0], positions=scenarios[0].positions + 1e-3), *scenarios[1:]]
    assert sc.cache_key(moved, TINY) != cache.key
    assert sc.prepare_cached(scenarios, other, tmp_path, ex.prepare)[0].folder != cache.folder
    assert len([p for p in tmp_path.iterdir() if p.is_dir()]) == 2


def test_crash_leftovers_are_never_read_and_corrupt_files_are_named(scenarios, tmp_path):
    key = sc.cache_key(scenarios[:4], TINY)
    folder = tmp_path / key
    folder.mkdir()
    (folder / "scene_00000.npz").write_bytes(b"PK\x03\x04 half a file")      # a crash before the index
    (folder / ".index.npz.123.tmp").write_bytes(b"PK")
    cache, _, _ = sc.prepare_cached(scenarios[:4], TINY, tmp_path, ex.prepare)   # no index: rebuilt
    assert_same_scene(cache[0], ex.prepare(scenarios[:1], TINY)[0][0])
    # a scene file damaged after the cache was complete: one line naming it
    path = folder / "scene_00001.npz"
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match=rf"^{path}: corrupt scene-cache scene file \(.*\); delete it to rebuild"):
        cache[1]
    index = folder / "index.npz"
    index.write_bytes(index.read_bytes()[:100])
    with pytest.raises(ValueError, match=rf"^{index}: corrupt scene-cache index"):
        sc.prepare_cached(scenarios[:4], TINY, tmp_path, ex.prepare)


def test_row_store_returns_what_it_was_given(scenarios, tmp_path):
    scenes, _, _ = ex.prepare(scenarios[:3], TINY)
    out = model.stage1_outputs(model.init_goirl(np.random.default_rng(0), TINY)[0], scenes, TINY)
    store = sc.RowStore(tmp_path)
    rows = [{k: v[j] for k, v in out.items()} for j in range(3)]
    for j, row in enumerate(rows):
        store[j] = row
    assert 2 in store and 3 not in store
    assert list(tmp_path.iterdir()) == []                     # the file has no name: nothing to clean up
    for j, row in enumerate(rows):
        back = store[j]
        assert set(back) == set(row)
        for k, v in row.items():
            if k == "agent_context":
                assert type(back[k]) is type(v) and back[k].target == v.target
                for u, w in zip(back[k], v):
                    np.testing.assert_array_equal(u, w)
            else:
                assert np.asarray(back[k]).dtype == np.asarray(v).dtype
                np.testing.assert_array_equal(back[k], v)


def _run(tiny_data, run, settings, scene_cache):
    run.mkdir()
    (run / "config.json").write_text(TINY.to_json())
    root = tiny_data / "scene_cache" if scene_cache else None
    commands.dataset_run(run, settings, data_dir=tiny_data, scene_cache=root, command="test")
    return json.loads((run / "results" / "results.json").read_text())


def test_a_cached_run_equals_the_in_memory_run_bit_for_bit(tiny_data, tmp_path):
    """Stage 1, stage 2 (5 steps of 2 of 8 scenes: the fifth revisits an encoded scene), both BCs and the
    evaluation through the cache: every kept parameter array_equal and every reported number equal."""
    settings = ex.RunSettings(stage1_steps=3, stage2_steps=5, bc_steps=3, batch_size=2, validate_every=2,
                              n_val=3, n_barricade=3, ablations=("full",))
    plain = _run(tiny_data, tmp_path / "plain", settings, scene_cache=False)
    cached = _run(tiny_data, tmp_path / "cached", settings, scene_cache=True)
    assert (tiny_data / "scene_cache").is_dir()
    for stage in ("stage1", "stage2_full", "bc", "bc_grid"):
        a, b = (nn.load_npz(tmp_path / run / stage / "best.npz") for run in ("plain", "cached"))
        assert set(a) == set(b)
        for key in a:
            assert np.array_equal(a[key], b[key]), (stage, key)
        log_a, log_b = (json.loads((tmp_path / run / stage / "log.json").read_text()) for run in ("plain", "cached"))
        assert log_a["losses"] == log_b["losses"] and log_a["validation"] == log_b["validation"], stage
    assert plain["metrics"] == cached["metrics"] and plain["barricade"] == cached["barricade"]
    # a second cached run reads the folders the first one wrote
    folders = sorted(p.name for p in (tiny_data / "scene_cache").iterdir())
    assert len(folders) == 3                                  # train, val, test
    again = _run(tiny_data, tmp_path / "again", settings, scene_cache=True)
    assert sorted(p.name for p in (tiny_data / "scene_cache").iterdir()) == folders
    assert again["metrics"] == cached["metrics"]
