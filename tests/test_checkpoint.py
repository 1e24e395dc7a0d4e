"""The committed pre-trained checkpoint (``goirl_ref.checkpoint``): it loads as the demo's float64 model,
reproduces the toy-split metrics its meta.json records, its README is the one meta.json makes, its commands
are command lines of this package, ``write_checkpoint`` re-writes it from a run folder, and a missing,
corrupt or mismatched file is a one-line ValueError naming the file. Nothing here names the run the
checkpoint came from: re-writing it from another run needs no change of this file."""
import json
import shlex
import shutil

import numpy as np
import pytest

from goirl_ref import model, nn
from goirl_ref.__main__ import build_parser
from goirl_ref.checkpoint import (CHECKPOINT_DIR, DEFAULT_DATA, DEFAULT_RUN, FILES, REPO, _sha256, checkpoint_readme,
                                  generate_command, load_pretrained, parameter_counts, toy_metrics, toy_split,
                                  write_checkpoint)
from goirl_ref.commands import DEMO_CONFIG, _with_dtypes
from goirl_ref.model import GoIRLConfig
from goirl_ref.scene.synthetic.dataset import DEFAULT_SIZES, _settings as generator_settings

META = json.loads((CHECKPOINT_DIR / "meta.json").read_text())


@pytest.fixture(scope="module")
def pretrained():
    return load_pretrained()


def test_the_checkpoint_is_the_demos_float64_model(pretrained):
    config, params1, params2 = pretrained
    assert config == GoIRLConfig.named(META["config"]) == GoIRLConfig.named(DEMO_CONFIG)
    assert (config.stage1.dtype, config.stage2.dtype) == ("float64", "float64") and META["dtype"] == "float64"
    fresh1, fresh2 = model.init_goirl(np.random.default_rng(0), config)
    assert META["parameters"] == {"stage1": parameter_counts(params1), "stage2_full": parameter_counts(params2)}
    counts = [parameter_counts(p) for p in (params1, params2, fresh1, fresh2)]
    assert counts[:2] == counts[2:]
    assert META["parameters"]["stage1"]["values"] > 10_000 and META["parameters"]["stage2_full"]["arrays"] > 10
    assert {v.dtype for v in (*params1.values(), *params2.values())} == {np.dtype(np.float64)}
    for stage in ("stage1", "stage2_full"):
        assert 0 < META["kept"][stage]["step"] <= META["kept"][stage]["steps_trained"], stage
    assert sum(META["data"]["counts"].values()) > 0 and META["test"]["n_test"] <= META["data"]["counts"]["test"]
    goirl = META["test"]["k6"]["GoIRL"]
    assert 0 < goirl["min_ade"] < goirl["min_fde"] < goirl["brier_min_fde"] and 0 <= goirl["miss"] <= 1


def test_the_readme_is_the_one_meta_json_makes():
    readme = (CHECKPOINT_DIR / "README.md").read_text()
    assert readme == checkpoint_readme(META)
    assert f"{META['toy_split']['min_fde6']:.3f}" in readme and META["data"]["code_fingerprint"] in readme
    assert f"| GoIRL (this checkpoint) | {META['test']['k6']['GoIRL']['min_ade']:.3f} |" in readme
    assert all(f"    {command}\n" in readme for command in META["commands"])
    assert "/work" not in readme and str(REPO) not in readme


def test_the_recorded_commands_are_command_lines_with_repo_relative_folders():
    generate, run, checkpoint = (shlex.split(c) for c in META["commands"])
    parsed = [build_parser().parse_args(words[3:]) for words in (generate, run, checkpoint)]
    assert [words[:3] for words in (generate, run, checkpoint)] == [["python", "-m", "goirl_ref"]] * 3
    assert [p.command for p in parsed] == ["generate", "run", "checkpoint"]
    generate, run, checkpoint = parsed
    assert generate.out == run.data == checkpoint.data and run.run == checkpoint.run
    assert generate.seed == META["data"]["seed"]
    assert (generate.n_train, generate.n_val, generate.n_test) == tuple(META["data"]["counts"].values())
    for folder in (generate.out, run.run, generate.real_maps or "."):
        assert not folder.startswith(("/", "~")) and ".." not in folder, folder


def test_toy_split_metrics_reproduce_the_recorded_ones(pretrained):
    config, params1, params2 = pretrained
    scenes, names = toy_split(config)
    assert names == META["toy_split"]["scenes"] and len(names) == 13
    got = toy_metrics(config, params1, params2, scenes, seed=META["toy_split"]["plan_seed"])
    for key in ("min_fde6", "mr6", "brier_min_fde6"):
        np.testing.assert_allclose(got[key], META["toy_split"][key], rtol=1e-9, atol=0, err_msg=key)
    assert 0.5 < got["min_fde6"] < 3.0 and got["brier_min_fde6"] > got["min_fde6"]   # a trained model's range


def _copy(tmp_path):
    folder = tmp_path / "checkpoint"
    shutil.copytree(CHECKPOINT_DIR, folder)
    return folder


def _rehash(folder):
    """meta.json's sha256 updated to the files as they are (to reach the checks after the hash)."""
    meta = json.loads((folder / "meta.json").read_text())
    meta["sha256"] = {name: _sha256(folder / name) for name in FILES}
    (folder / "meta.json").write_text(json.dumps(meta))


def _one_line_error(folder, match):
    with pytest.raises(ValueError, match=match) as info:
        load_pretrained(folder)
    assert "\n" not in str(info.value)


def test_a_missing_file_is_named(tmp_path):
    folder = _copy(tmp_path)
    (folder / "stage2_full" / "best.npz").unlink()
    _one_line_error(folder, r"stage2_full/best.npz is missing")
    _one_line_error(tmp_path / "nowhere", r"nowhere/meta.json is missing")


def test_a_changed_byte_fails_the_hash(tmp_path):
    folder = _copy(tmp_path)
    path = folder / "stage1" / "best.npz"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    _one_line_error(folder, r"stage1/best.npz does not match its sha256 in meta.json")
    (folder / "meta.json").write_text("{not json")
    _one_line_error(folder, r"meta.json is not a checkpoint meta.json")


def test_a_truncated_archive_with_a_matching_hash_is_unreadable(tmp_path):
    folder = _copy(tmp_path)
    path = folder / "stage2_full" / "best.npz"
    path.write_bytes(path.read_bytes()[:1000])
    _rehash(folder)
    _one_line_error(folder, r"stage2_full/best.npz is not a readable .npz archive")


@pytest.mark.parametrize("change, match", [
    (lambda p: p.pop("reward.head.weight"),
     r"does not hold the parameters of its config.json \(missing \['reward.head"),
    (lambda p: p.update({"extra": np.zeros(2)}), r"unexpected \['extra'\]"),
    (lambda p: p.update({"reward.head.weight": p["reward.head.weight"][:1, :1]}), r"the config needs float64"),
    (lambda p: p.update({"reward.head.weight": p["reward.head.weight"].astype(np.float32)}),
     r"is float32 .* the config needs float64"),
    (lambda p: p["reward.head.weight"].flat.__setitem__(0, np.nan), r"reward.head.weight holds NaN or inf"),
])
def test_parameters_that_do_not_fit_the_config_are_refused(tmp_path, change, match):
    folder = _copy(tmp_path)
    path = folder / "stage1" / "best.npz"
    params = nn.load_npz(path)
    change(params)
    nn.save_npz(path, params)
    _rehash(folder)
    _one_line_error(folder, match)


def test_a_config_with_another_width_does_not_load_the_parameters(tmp_path):
    folder = _copy(tmp_path)
    raw = json.loads((folder / "config.json").read_text())
    raw["stage1"]["feature"] = 16
    (folder / "config.json").write_text(json.dumps(raw))
    _rehash(folder)
    _one_line_error(folder, r"stage1/best.npz: .* is float64 \(.*\), the config needs float64")


def _streams(entropies) -> dict:
    """{entropy: the first 4 words of its SeedSequence state}: equal words mean the same random stream
    (SeedSequence pads with zeros, so [0, 0] and [0, 0, 0] are one stream)."""
    return {tuple(e): tuple(np.random.SeedSequence(list(e)).generate_state(4)) for e in entropies}


def test_no_demo_test_scene_draws_from_a_stream_of_the_checkpoints_training_scenes():
    """The checkpoint trained on the train split of its data seed D (meta.json), chunk c from
    ``default_rng([D, 0, c])``; the demo's test chunk c is ``default_rng([seed, 2, c])``: another stream for
    every demo seed (checked for seeds 0-19 and every chunk the split sizes make)."""
    from goirl_ref.commands import DEMO_SIZES
    seed, chunks = META["data"]["seed"], -(-META["data"]["counts"]["train"] // 48)
    train = set(_streams([(seed, 0, c) for c in range(chunks)]).values())
    demo = _streams([(s, 2, c) for s in range(20) for c in range(-(-DEMO_SIZES["n_test"] // 48))])
    assert len(train) == chunks and not set(demo.values()) & train
    assert _streams([(0, 0)])[(0, 0)] == _streams([(0, 0, 0)])[(0, 0, 0)]     # the check sees a shared stream


def _runs_and_tracks(scenarios):
    """(traffic-run ids, focal tracks (N, T, 2) in world coordinates) of synthetic scenes."""
    return ({s.scenario_id.rsplit("-", 2)[1] for s in scenarios},
            np.stack([s.positions[s.focal_index] for s in scenarios]))


def test_the_barricade_top_up_sharing_a_stream_with_seed_0_training_makes_other_scenes():
    """The barricade top-up's batch 0 is ``default_rng([TOP_UP_SEED, 0])`` (TOP_UP_SEED 0), which the
    SeedSequence's zero padding makes the stream of train chunk 0 of data seed 0 (the generator's default
    options): its scenes still differ (fixed layout, batch of 8), checked on run ids and tracks."""
    from goirl_ref.barricade_experiment import TOP_UP_SEED
    from goirl_ref.scene.barricade_data import JUNCTION_LAYOUTS
    from goirl_ref.scene.synthetic import make_scenarios
    from goirl_ref.scene.synthetic.dataset import _runs_per_batch

    same = np.random.default_rng([TOP_UP_SEED, 0]).random(4), np.random.default_rng([0, 0, 0]).random(4)
    assert np.array_equal(*same)                        # the shared stream this test is about
    train_runs, train_tracks = _runs_and_tracks(make_scenarios(np.random.default_rng([0, 0, 0]), 48,
                                                               runs_per_batch=_runs_per_batch(48)))
    runs, tracks = _runs_and_tracks(make_scenarios(np.random.default_rng([TOP_UP_SEED, 0]), 8,
                                                   layout=JUNCTION_LAYOUTS[0]))
    assert not runs & train_runs
    gaps = np.abs(tracks[:, None] - train_tracks[None]).max(axis=(2, 3))   # scene x train scene, metres
    assert gaps.min() > 1.0


def _fake_run(tmp_path, config_json=None):
    """A finished run folder holding the committed checkpoint's files (as `run` leaves them: best.json, a log
    of 5 steps, results/results.json with its command) and a data folder with a manifest of seed 3."""
    run, data = tmp_path / "somewhere" / "run", tmp_path / "elsewhere" / "data"
    for name in FILES:
        (run / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(CHECKPOINT_DIR / name, run / name)
    if config_json is not None:
        (run / "config.json").write_text(config_json)
    for stage, score in (("stage1", 3.5), ("stage2_full", 1.9)):
        (run / stage / "best.json").write_text(json.dumps({"step": 4, "score": score}))
        (run / stage / "log.json").write_text(json.dumps({"losses": [1.0] * 5, "validation": []}))
    k6 = {"min_ade": 1.0, "min_fde": 1.9, "miss": 0.3, "brier_min_fde": 2.4, "brier": 0.5, "spread": 8.0}
    results = {"meta": {"command": f"python -m goirl_ref run --data {data} --run={run} --seed 0", "split": "test",
                        "n_test": 7, "seed": 0, "n_plans_eval": 600},
               "metrics": {"GoIRL": {"k6": k6}, "nearest neighbour": {"k6": {**k6, "min_fde": 2.5}}}}
    (run / "results").mkdir()
    (run / "results" / "results.json").write_text(json.dumps(results))
    data.mkdir(parents=True)
    manifest = {"settings": generator_settings(3, 48, 20, 30, {}), "counts": {"train": 10, "val": 300, "test": 7},
                "code_fingerprint": "0123456789abcdef", "content_fingerprints": {"train": "a", "val": "b", "test": "c"},
                "package_version": "0.1.0", "versions": {"python": "3", "numpy": "2"}}
    (data / "manifest.json").write_text(json.dumps(manifest))
    return run, data


def test_write_checkpoint_rewrites_the_folder_from_a_run(tmp_path, pretrained):
    run, data = _fake_run(tmp_path)
    out = tmp_path / "checkpoint"
    meta = write_checkpoint(run, data, out)
    assert json.loads((out / "meta.json").read_text()) == meta
    assert (out / "README.md").read_text() == checkpoint_readme(meta)
    assert meta["commands"] == [
        f"python -m goirl_ref generate --out {DEFAULT_DATA} --seed 3 --n-train 10 --n-test 7",
        f"python -m goirl_ref run --data {DEFAULT_DATA} --run={DEFAULT_RUN} --seed 0",
        f"python -m goirl_ref checkpoint --run {DEFAULT_RUN} --data {DEFAULT_DATA}"]
    assert str(tmp_path) not in json.dumps(meta) and str(tmp_path) not in (out / "README.md").read_text()
    assert meta["kept"] == {"stage1": {"step": 4, "val_nll": 3.5, "steps_trained": 5},
                            "stage2_full": {"step": 4, "val_brier_min_fde6": 1.9, "steps_trained": 5}}
    assert list(meta["test"]["k6"]) == ["GoIRL", "nearest neighbour"] and meta["test"]["n_test"] == 7
    assert meta["sha256"] == META["sha256"] and meta["parameters"] == META["parameters"]
    assert meta["config"] == META["config"] and meta["data"]["seed"] == 3
    for key in ("min_fde6", "mr6", "brier_min_fde6"):         # the same model on the same toy scenes
        np.testing.assert_allclose(meta["toy_split"][key], META["toy_split"][key], rtol=1e-12, err_msg=key)
    config, params1, _ = load_pretrained(out)
    np.testing.assert_array_equal(params1["reward.head.weight"], pretrained[1]["reward.head.weight"])


def test_write_checkpoint_refuses_an_unfinished_run_or_another_dtype_before_writing(tmp_path):
    run, data = _fake_run(tmp_path)
    (run / "results" / "results.json").unlink()
    with pytest.raises(ValueError, match=r"results/results.json is missing") as info:
        write_checkpoint(run, data, tmp_path / "out")
    assert "\n" not in str(info.value) and not (tmp_path / "out").exists()
    float32 = _with_dtypes(GoIRLConfig.named(META["config"]), "float32", "float32")
    run, data = _fake_run(tmp_path / "second", config_json=float32.to_json())
    with pytest.raises(ValueError, match=r"none of the float64 configs"):
        write_checkpoint(run, data, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_generate_command_names_the_committed_real_maps_and_the_focal_mix():
    maps = REPO / "toy_data" / "argoverse2" / "scenario"
    manifest = {"settings": generator_settings(7, 48, 20, 30, {"focal_mix": "real"}, maps, 0.15),
                "counts": {**DEFAULT_SIZES, "val": 50}}
    assert generate_command(manifest, "data/synthetic") == (
        "python -m goirl_ref generate --out data/synthetic --seed 7 --n-val 50 --focal-mix real "
        "--real-maps toy_data/argoverse2/scenario --real-map-share 0.15")
    args = build_parser().parse_args(shlex.split(generate_command(manifest, "data/x"))[3:])
    assert (args.seed, args.n_val, args.focal_mix, args.real_map_share) == (7, 50, "real", 0.15)


def test_generate_command_refuses_settings_no_command_line_makes():
    manifest = {"settings": generator_settings(0, 24, 20, 30, {}), "counts": dict(DEFAULT_SIZES)}
    with pytest.raises(ValueError, match=r"not those of any `python -m goirl_ref generate` command line"):
        generate_command(manifest, "data/synthetic")
    maps = REPO / "toy_data" / "argoverse2" / "scenario"
    settings = generator_settings(0, 48, 20, 30, {}, maps, 0.5)
    settings["real_maps"]["files"][0]["sha256"] = "0" * 16                # a map that is not the committed one
    with pytest.raises(ValueError, match=r"real maps \['log_map_archive_.*'\] are not committed"):
        generate_command({"settings": settings, "counts": dict(DEFAULT_SIZES)}, "data/synthetic")
