"""Dataset generator: splits on disk, manifest, resume / growth, realism report numbers, CLI entry."""
import json
from dataclasses import replace

import numpy as np
import pytest

from goirl_ref.__main__ import main
from goirl_ref.scene.synthetic.dataset import (generate_dataset, load_generated_split, realism_report, report_markdown,
                                               scene_path)
from goirl_ref.scene.npz import load_scenario_npz
from goirl_ref.scene.synthetic import make_scenario

def _generate(out, n_train=6, n_val=3, n_test=5, seed=3, **kw):
    return generate_dataset(out, n_train, n_val, n_test, seed=seed, progress=False, chunk_size=4, **kw)


def _same(a, b):
    return (a.scenario_id == b.scenario_id and np.array_equal(a.positions, b.positions)
            and np.array_equal(a.valid, b.valid) and a.focal_index == b.focal_index)


def test_generate_writes_splits_manifest_and_report(tmp_path):
    manifest = _generate(tmp_path)
    assert manifest["counts"] == dict(train=6, val=3, test=5) and manifest["complete"]
    assert manifest["written"] == 14 and manifest["skipped"] == 0
    on_disk = json.loads((tmp_path / "manifest.json").read_text())
    assert on_disk["settings"]["seed"] == 3 and on_disk["settings"]["traffic"]["dt"] == 0.1
    assert on_disk["package_version"] and on_disk["settings"]["format"].startswith("goirl-ref-synthetic")
    for split, n in (("train", 6), ("val", 3), ("test", 5)):
        scenes = list(load_generated_split(tmp_path / split))
        assert len(scenes) == n and all(s.n_steps == 50 and s.n_observed == 20 for s in scenes)
    train_ids = {s.scenario_id for s in load_generated_split(tmp_path / "train")}
    assert not train_ids & {s.scenario_id for s in load_generated_split(tmp_path / "test")}
    report = json.loads((tmp_path / "realism_report.json").read_text())
    assert report["n_scenes"] == 5 and sum(report["maneuvers"].values()) == pytest.approx(1.0, abs=1e-3)
    assert "| constant velocity min_fde |" in (tmp_path / "realism_report.md").read_text()


def test_resume_skips_valid_files_and_regenerates_missing_or_corrupt_ones(tmp_path):
    _generate(tmp_path)
    before = {i: load_scenario_npz(scene_path(tmp_path, "train", i)) for i in range(6)}
    again = _generate(tmp_path)
    assert again["written"] == 0 and again["skipped"] == 14
    scene_path(tmp_path, "train", 1).unlink()
    scene_path(tmp_path, "train", 5).write_bytes(b"not a zip")
    third = _generate(tmp_path)
    assert third["written"] == 4 + 2 and third["skipped"] == 8       # the two touched chunks are redone
    for i in range(6):
        assert _same(before[i], load_scenario_npz(scene_path(tmp_path, "train", i)))
    grown = _generate(tmp_path, n_train=9)                           # more scenes keep the old ones
    assert grown["written"] == 4 + 1                 # chunk 1 (files 4-7) is completed, chunk 2 (file 8) new
    for i in range(6):
        assert _same(before[i], load_scenario_npz(scene_path(tmp_path, "train", i)))


def test_other_settings_are_refused(tmp_path):
    _generate(tmp_path, n_val=0, n_test=0)
    with pytest.raises(ValueError, match="other settings"):
        _generate(tmp_path, n_val=0, n_test=0, seed=4)
    with pytest.raises(ValueError, match="counts must be"):
        generate_dataset(tmp_path / "x", -1, 0, 0)
    with pytest.raises(ValueError, match="not a folder"):
        list(load_generated_split(tmp_path / "missing"))


def test_realism_report_numbers_on_a_constant_velocity_scene():
    s = make_scenario(np.random.default_rng(0), "straight")
    f, t = s.focal_index, s.timestamps
    positions, velocities = s.positions.copy(), s.velocities.copy()
    positions[f] = np.stack([10.0 + 8.0 * t, -2.0 + 0 * t], axis=1)           # 8 m/s along +x
    velocities[f] = [8.0, 0.0]
    scene = replace(s, positions=positions, velocities=velocities)
    report = realism_report([scene, scene])
    assert report["n_scenes"] == 2
    assert report["speed"] == dict(p5=8.0, p50=8.0, p95=8.0)
    assert report["acceleration"] == dict(p5=0.0, p50=0.0, p95=0.0)
    assert report["maneuvers"]["straight"] == 1.0
    assert report["constant_velocity"] == dict(min_ade=0.0, min_fde=0.0, miss_rate=0.0)
    assert report["layouts"] == {"synthetic:straight": 2}
    # a 2 m/s error in the last observed velocity: FDE = 2 m/s * 3 s = 6 m, ADE = mean over 0.1..3 s
    velocities[f, s.n_observed - 1] = [8.0, 2.0]
    report = realism_report([replace(s, positions=positions, velocities=velocities)])
    assert report["constant_velocity"]["min_fde"] == pytest.approx(6.0)
    assert report["constant_velocity"]["min_ade"] == pytest.approx(2.0 * np.mean(np.arange(1, 31) * 0.1))
    assert report["constant_velocity"]["miss_rate"] == 1.0
    assert "| share straight | 1.0 |" in report_markdown(report)
    with pytest.raises(ValueError, match="no scenes"):
        realism_report([])


def test_generate_command_writes_the_splits_and_prints_the_report(tmp_path, capsys):
    code = main(["generate", "--out", str(tmp_path / "data"), "--n-train", "2", "--n-val", "1", "--n-test", "2",
                 "--seed", "1"])
    assert code == 0
    assert len(list(load_generated_split(tmp_path / "data" / "test"))) == 2
    out = capsys.readouterr().out
    assert "wrote 5 scenes" in out and "generator code fingerprint" in out and "# Realism report" in out
