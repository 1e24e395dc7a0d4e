"""The on-disk scene cache: exact round trip, reuse and invalidation, damaged and stale files, the
stage-1 row store, and whole tiny runs whose every parameter and number equal the in-memory run's."""
import json
import os
import weakref
from dataclasses import fields, replace

import numpy as np
import pytest
from scipy import sparse

from goirl_ref import __main__ as cli, commands, experiments as ex, model, nn
from goirl_ref.irl.grid import Grid
from goirl_ref.model import GoIRLConfig
from goirl_ref.scene import cache as sc
from goirl_ref.scene.preprocess import PreprocessConfig, SceneInputs
from goirl_ref.scene.synthetic.dataset import generate_dataset

BASE = GoIRLConfig()
TINY = replace(BASE, preprocess=PreprocessConfig(grid_size=40, horizon=10),
               stage1=replace(BASE.stage1, fine_size=40, coarse_size=10, horizon=10, n_iters=10),
               stage2=replace(BASE.stage2, n_plans_eval=50))
T_F = TINY.stage2.t_f


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data")
    generate_dataset(out, n_train=8, n_val=4, n_test=6, seed=5, progress=False, report=False)
    return out


@pytest.fixture(scope="module")
def files(tiny_data):
    return ex.load_split_scenarios(tiny_data, "train", lazy=True)


def _cached(files, root, config=TINY):
    return sc.prepare_cached(files, files.fingerprint(), config.preprocess, config.stage2.t_f, root)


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


def test_save_load_scene_is_exact_and_checks_its_stamp_and_crc(files, tmp_path):
    scenes, _, _ = ex.prepare(list(files[:3]), TINY)
    stamp = {"key": "k", "row": 0, "source": "a.npz"}
    for j, scene in enumerate(scenes):
        size = sc.save_scene(scene, tmp_path / f"s{j}.bin", {**stamp, "row": j})
        assert size == (tmp_path / f"s{j}.bin").stat().st_size
        back = sc.load_scene(tmp_path / f"s{j}.bin", {**stamp, "row": j})
        assert_same_scene(scene, back)
        assert isinstance(back.fine_grid, Grid) and back.fine_grid == scene.fine_grid
        assert back.agent_history.flags.writeable and back.agent_history.ctypes.data % 16 == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s0.bin", "s1.bin", "s2.bin"]    # no temporary left
    path = tmp_path / "s0.bin"
    with pytest.raises(ValueError, match=r"s0\.bin: damaged scene-cache file \(stamp .*'key': 'k'.*expected .*'other'"):
        sc.load_scene(path, {**stamp, "key": "other"})
    with pytest.raises(ValueError, match=r"s0\.bin: damaged scene-cache file \(stamp .*'row': 0.*expected .*'row': 1"):
        sc.load_scene(path, {**stamp, "row": 1})                # a file in another file's place
    body = path.read_bytes()
    path.write_bytes(body[:-300])                               # truncated
    with pytest.raises(ValueError, match=rf"^{path}: damaged scene-cache file \(error: .*\); remove {tmp_path} to"):
        sc.load_scene(path, stamp)
    path.write_bytes(b"PK\x03\x04" + body[4:])                  # not this format
    with pytest.raises(ValueError, match=r"damaged scene-cache file \(not a scene-cache file\)"):
        sc.load_scene(path, stamp)


def test_a_changed_blob_fails_the_crc(files, tmp_path, monkeypatch):
    """The CRC-32 covers the arrays themselves (a damage zlib would not see: the blob changed before
    compression)."""
    scene = ex.prepare([files[0]], TINY)[0][0]
    real = sc.zlib.compress
    monkeypatch.setattr(sc.zlib, "compress", lambda blob, level: real(blob[:-1] + bytes([blob[-1] ^ 1]), level))
    sc.save_scene(scene, tmp_path / "s.bin", {"key": "k"})
    monkeypatch.undo()
    with pytest.raises(ValueError, match=r"s\.bin: damaged scene-cache file \(CRC-32 mismatch\)"):
        sc.load_scene(tmp_path / "s.bin", {"key": "k"})


def test_scenario_files_read_lazily_and_fingerprint_the_bytes(tiny_data, files, tmp_path):
    assert isinstance(files, sc.ScenarioFiles) and len(files) == 8
    eager = ex.load_split_scenarios(tiny_data, "train")
    assert [s.scenario_id for s in files] == [s.scenario_id for s in eager]
    np.testing.assert_array_equal(files[np.array([5, 2])][1].positions, eager[2].positions)
    assert [s.scenario_id for s in files[1:3]] == [s.scenario_id for s in eager[1:3]]
    copy = tmp_path / "train"
    copy.mkdir()
    for p in files.paths:
        (copy / p.name).write_bytes(p.read_bytes())
    again = ex.load_split_scenarios(tmp_path, "train", lazy=True)
    assert again.fingerprint() == files.fingerprint()              # the same bytes: the same data
    assert files[:7].fingerprint() != files.fingerprint()
    last = copy / files.paths[-1].name
    last.write_bytes(files.paths[-2].read_bytes())                  # one file's content replaced
    assert ex.load_split_scenarios(tmp_path, "train", lazy=True).fingerprint() != files.fingerprint()


def test_prepare_cached_matches_prepare_and_is_reused(files, tmp_path, monkeypatch):
    scenes, kept, skipped = ex.prepare(list(files), TINY)
    cache, rows, skipped_c = _cached(files, tmp_path)
    assert isinstance(cache, sc.SceneCache) and len(cache) == len(scenes) == 8
    assert [s.scenario_id for s in files[rows]] == [s.scenario_id for s in kept] and skipped_c == skipped
    for i in range(len(scenes)):
        assert_same_scene(cache[i], scenes[i])
    assert [s.scenario_id for s in cache] == [s.scenario_id for s in scenes]         # iteration stops at the end
    part = cache[2:5]
    assert isinstance(part, sc.SceneCache) and len(part) == 3
    assert_same_scene(part[0], scenes[2])
    assert_same_scene(part[np.array([2, 0])][0], scenes[4])
    assert_same_scene(cache[np.array([6, 1])][1], scenes[1])
    np.testing.assert_array_equal(model.focal_future(sc.summaries(cache), T_F)[0], model.focal_future(scenes, T_F)[0])
    np.testing.assert_array_equal(model.focal_history(sc.summaries(part)), model.focal_history(scenes[2:5]))
    assert [s.scenario_id for s in sc.summaries(part)] == [s.scenario_id for s in scenes[2:5]]
    # the same key reads the folder back: no scenario preprocessed or even read
    fp = files.fingerprint()
    monkeypatch.setattr(sc, "prepare_scenes", lambda *a, **k: pytest.fail("preprocessed again"))
    monkeypatch.setattr(files, "reader", lambda path: pytest.fail("read a scenario"))
    again, rows_again, skipped_again = sc.prepare_cached(files, fp, TINY.preprocess, T_F, tmp_path)
    assert again.folder == cache.folder and skipped_again == skipped and list(rows_again) == list(rows)
    assert_same_scene(again[7], scenes[7])
    monkeypatch.undo()
    # another preprocessing config, another t_f or other data is another key and another folder
    other = replace(TINY, preprocess=replace(TINY.preprocess, lane_spacing=3.0))
    keys = {sc.cache_key(fp, TINY.preprocess, T_F), sc.cache_key(fp, other.preprocess, T_F),
            sc.cache_key(fp, TINY.preprocess, T_F - 1), sc.cache_key(files[:7].fingerprint(), TINY.preprocess, T_F)}
    assert len(keys) == 4 and cache.key in keys
    assert _cached(files, tmp_path, other)[0].folder != cache.folder
    assert len([p for p in tmp_path.iterdir() if p.is_dir()]) == 2


def test_building_the_cache_holds_one_scene_at_a_time(files, tmp_path, monkeypatch):
    """When scene k is written no array of an earlier scene is alive (the summaries are copies, not views
    that would keep each scene's agent arrays): the build's memory does not grow with the split."""
    alive, held = [], []
    save = sc.save_scene

    def counting_save(scene, path, stamp):
        held.append(sum(ref() is not None for ref in alive))
        alive.extend(weakref.ref(getattr(scene, name)) for name in ("agent_history", "agent_history_valid",
                                                                     "focal_future", "focal_future_valid"))
        return save(scene, path, stamp)
    monkeypatch.setattr(sc, "save_scene", counting_save)
    assert len(_cached(files, tmp_path)[0]) == 8
    assert held == [0] * 8


def test_missing_index_truncated_files_and_damaged_index_are_rebuilt(files, tmp_path, capsys):
    part = files[:4]
    key = sc.cache_key(part.fingerprint(), TINY.preprocess, T_F)
    folder = tmp_path / key
    folder.mkdir()
    (folder / "scene_00000.bin").write_bytes(b"GOIRLSC2 half a file")      # a crash before the index
    (folder / ".index.npz.123.tmp").write_bytes(b"PK")
    want = ex.prepare(list(part), TINY)[0]
    cache, _, _ = _cached(part, tmp_path)                                  # no index: rebuilt
    assert_same_scene(cache[0], want[0])
    # scene files missing or truncated after the cache was complete: rebuilt at open, one line says so
    capsys.readouterr()
    (folder / "scene_00001.bin").write_bytes((folder / "scene_00001.bin").read_bytes()[:200])
    (folder / "scene_00003.bin").unlink()
    cache, _, _ = _cached(part, tmp_path)
    assert capsys.readouterr().err == f"scene cache: rebuilt 2 missing or truncated scene file(s) in {folder}\n"
    assert_same_scene(cache[1], want[1])
    assert_same_scene(cache[3], want[3])
    # damage of the same size is found at read: one line naming the file
    path = folder / "scene_00002.bin"
    body = bytearray(path.read_bytes())
    body[-40] ^= 0xFF
    path.write_bytes(bytes(body))
    with pytest.raises(ValueError, match=rf"^{path}: damaged scene-cache file \(.*\); remove {folder} to rebuild"):
        cache[2]
    # an unreadable index (or one of another key): the folder is rebuilt, one line says so
    index = folder / "index.npz"
    index.write_bytes(index.read_bytes()[:100])
    cache, _, _ = _cached(part, tmp_path)
    err = capsys.readouterr().err
    assert err.startswith(f"scene cache: {index} unreadable (") and err.endswith(f"; rebuilding {folder}\n")
    assert_same_scene(cache[2], want[2])
    np.savez(index, **{**dict(np.load(index)), "key": np.array("0123456789abcdef")})
    _cached(part, tmp_path)
    assert "key 0123456789abcdef, expected" in capsys.readouterr().err
    assert_same_scene(_cached(part, tmp_path)[0][3], want[3])


def test_row_store_returns_what_it_was_given(files, tmp_path, monkeypatch):
    scenes, _, _ = ex.prepare(list(files[:3]), TINY)
    out = model.stage1_outputs(model.init_goirl(np.random.default_rng(0), TINY)[0], scenes, TINY)
    store = sc.RowStore(tmp_path)
    rows = [{k: v[j] for k, v in out.items()} for j in range(3)]
    for j, row in enumerate(rows):
        store[j] = row
    assert 2 in store and 3 not in store and len(store) == 3
    assert list(tmp_path.iterdir()) == []                     # the file has no name: nothing to clean up
    for j, row in enumerate(rows):
        back = store[j]
        assert set(back) == set(row)
        for k, v in row.items():
            assert np.asarray(back[k]).dtype == np.asarray(v).dtype
            np.testing.assert_array_equal(back[k], v)
    store._pid = os.getpid() + 1                              # as in a forked child
    with pytest.raises(ValueError, match=r"^RowStore: written from process \d+, made by \d+ \(one writer\)$"):
        store[3] = rows[0]
    handle = store._file
    del store
    assert handle.closed                                      # closed with the store, no ResourceWarning
    full = sc.RowStore(tmp_path)

    def no_space(*args):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(sc.os, "pwrite", no_space)
    with pytest.raises(ValueError, match=rf"^RowStore: cannot write stage-1 rows in {tmp_path} \(No space left "
                                         r"on device\); free disk space, or pass --scene-cache-dir DIR or"):
        full[0] = rows[0]


def test_an_unwritable_cache_folder_is_a_one_line_error(files, tmp_path):
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(ValueError, match=r"^cannot write the scene cache in .*file/[0-9a-f]{16} \(.*\): pass "
                                         r"--scene-cache-dir DIR \(a writable folder\) or --no-scene-cache$"):
        _cached(files[:2], tmp_path / "file")


def test_stage1_memo_of_a_scene_cache_equals_the_in_memory_memo(files, tmp_path):
    scenes = ex.prepare(list(files), TINY)[0]
    cache = _cached(files, tmp_path)[0]
    params1 = model.init_goirl(np.random.default_rng(1), TINY)[0]
    plain, disk = ex.Stage1Memo(params1, scenes, TINY, 2), ex.Stage1Memo(params1, cache, TINY, 2)
    assert isinstance(disk.done, sc.RowStore) and isinstance(plain.done, dict)
    for idx in ([5, 1, 5], slice(0, 3), np.array([7, 0])):
        a, b = plain.rows(idx), disk.rows(idx)
        assert set(a) == set(b)
        for k in a:
            assert np.array_equal(a[k], b[k]), k
    assert len(disk.done) == 5                                # scenes 5, 1, 0, 2, 7, each encoded once


def _run(tiny_data, run, settings, scene_cache):
    run.mkdir()
    (run / "config.json").write_text(TINY.to_json())
    commands.dataset_run(run, settings, data_dir=tiny_data, scene_cache=scene_cache, command="test")
    return json.loads((run / "results" / "results.json").read_text())


def _same_stage(a_dir, b_dir, stage):
    a, b = nn.load_npz(a_dir / stage / "best.npz"), nn.load_npz(b_dir / stage / "best.npz")
    assert set(a) == set(b)
    for key in a:
        assert a[key].dtype == np.float64 and np.array_equal(a[key], b[key]), (stage, key)
    log_a, log_b = (json.loads((d / stage / "log.json").read_text()) for d in (a_dir, b_dir))
    assert log_a["losses"] == log_b["losses"] and log_a["validation"] == log_b["validation"], stage


def test_a_cached_run_equals_the_in_memory_run_bit_for_bit(tiny_data, tmp_path):
    """Stage 1, stage 2 (5 steps of 2 of 8 scenes: the fifth revisits an encoded scene), both BCs and the
    evaluation through the cache: every kept parameter array_equal and every reported number equal."""
    settings = ex.RunSettings(stage1_steps=3, stage2_steps=5, bc_steps=3, batch_size=2, validate_every=2,
                              n_val=3, n_barricade=3, ablations=("full",))
    root = tmp_path / "cache"
    plain = _run(tiny_data, tmp_path / "plain", settings, scene_cache=False)
    assert not (tiny_data / "scene_cache").exists()
    cached = _run(tiny_data, tmp_path / "cached", settings, scene_cache=root)
    for stage in ("stage1", "stage2_full", "bc", "bc_grid"):
        _same_stage(tmp_path / "plain", tmp_path / "cached", stage)
    assert plain["metrics"] == cached["metrics"] and plain["barricade"] == cached["barricade"]
    # a second cached run reads the folders the first one wrote
    folders = sorted(p.name for p in root.iterdir())
    assert len(folders) == 3                                  # train, val, test
    again = _run(tiny_data, tmp_path / "again", settings, scene_cache=root)
    assert sorted(p.name for p in root.iterdir()) == folders
    assert again["metrics"] == cached["metrics"]


def test_scene_cache_options(tmp_path, capsys):
    assert commands.scene_cache_root(False, "d") is None
    assert commands.scene_cache_root(True, "d") == commands.Path("d") / "scene_cache"
    assert commands.scene_cache_root(True, "d", "av2") == commands.Path("av2") / "scene_cache"
    assert commands.scene_cache_root(tmp_path, "d") == tmp_path
    args = cli.build_parser().parse_args(["train", "--stage", "1", "--scene-cache-dir", str(tmp_path)])
    assert commands._scene_cache(args) == tmp_path
    args = cli.build_parser().parse_args(["train", "--stage", "1", "--no-scene-cache"])
    assert commands._scene_cache(args) is False
    args = cli.build_parser().parse_args(["run"])
    assert commands._scene_cache(args) is commands.SCENE_CACHE
    code = cli.main(["train", "--stage", "1", "--run", str(tmp_path / "r"), "--no-scene-cache",
                     "--scene-cache-dir", str(tmp_path)])
    assert code == 2 and capsys.readouterr().err == ("goirl_ref train: error: --no-scene-cache and --scene-cache-dir "
                                                     "contradict each other: pass one of them\n")
