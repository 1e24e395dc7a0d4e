"""benchmarks/readme_results.py: generate + one run per training seed + mean / spread tables, resumable."""
import functools
import json

import numpy as np
import pytest

from goirl_ref import commands, experiments as ex, viz
from goirl_ref.metrics import cluster_of, interval_cell, load_per_scene, paired_bootstrap, save_per_scene
from goirl_ref.scene.synthetic import dataset
from helpers import TINY_RUN_CONFIG, benchmark_script

TINY = TINY_RUN_CONFIG


def _script():
    return benchmark_script("readme_results")


def _results(values: dict, mass: float) -> dict:
    summary = dict(min_ade=values["ade"], min_fde=values["fde"], miss=0.5, brier_min_fde=values["fde"] + 0.1,
                   brier=0.1, spread=3.0)
    return {"metrics": {"GoIRL": {"k6": summary, "k1": {**summary, "min_fde": 9.0}}},
            "barricade": {"n_scenes": 3, "da_nodes_removed_mean": 70.0,
                          "counts": {"tried": 5, "own": 3},
                          "GoIRL": {"mass_before": mass, "mass_after": mass / 2, "relative_drop": 0.5,
                                    "mass_remaining_before": 0.3, "mass_remaining_after": 0.6}}}


def test_aggregate_is_the_mean_and_sample_std_over_seeds():
    rr = _script()
    per_seed = {0: _results(dict(ade=1.0, fde=2.0), 0.2), 1: _results(dict(ade=2.0, fde=2.0), 0.4),
                2: _results(dict(ade=4.0, fde=2.0), 0.9)}
    agg = rr.aggregate(per_seed)
    ade = agg["main"]["GoIRL"]["minADE6"]
    assert ade["mean"] == pytest.approx(7 / 3, rel=1e-12)
    assert ade["std"] == pytest.approx(np.sqrt(7 / 3), rel=1e-12)        # ddof = 1: (16 + 1 + 25) / 9 / 2
    assert (ade["min"], ade["max"], ade["n"], ade["values"]) == (1.0, 4.0, 3, [1.0, 2.0, 4.0])
    assert agg["main"]["GoIRL"]["minFDE6"]["std"] == 0.0 and agg["main"]["GoIRL"]["minFDE1"]["mean"] == 9.0
    assert agg["barricade"]["GoIRL"]["mass entering, before"]["mean"] == pytest.approx(0.5, rel=1e-12)
    assert agg["barricade"]["GoIRL"]["mass on free routes, after"]["mean"] == pytest.approx(0.6, rel=1e-12)
    assert set(agg["barricade"]) == {"GoIRL"}                          # "counts" is not a method row
    assert rr.cell(ade) == "2.333 ± 1.528 (1.000-4.000)"
    assert rr.cell(agg["barricade"]["GoIRL"]["relative drop"], percent=True) == "50.0% ± 0.0% (50.0%-50.0%)"
    assert rr.cell(rr.stats([1.5])) == "1.500 (1 seed)"


def test_readme_results_from_an_empty_folder_with_two_seeds_and_resume(tmp_path, monkeypatch):
    rr = _script()
    settings = ex.RunSettings(stage1_steps=2, stage2_steps=3, batch_size=2, validate_every=2,
                              n_val=2, n_barricade=4, ablations=("full",))
    monkeypatch.setattr(ex, "RunSettings", lambda **kw: settings)
    monkeypatch.setattr(viz, "write_figures", lambda *a, **kw: [])        # figures: tested in test_experiments
    monkeypatch.setattr(dataset, "generate_dataset", functools.partial(dataset.generate_dataset, chunk_size=4))
    out = tmp_path / "out"
    for seed in (0, 1):                                   # `run` reads its config from the run folder
        (out / "runs" / f"seed_{seed}").mkdir(parents=True)
        (out / "runs" / f"seed_{seed}" / "config.json").write_text(TINY.to_json())
    argv = ["--out", out, "--seeds", 0, 1, "--data-seed", 5, "--n-train", 8, "--n-val", 4, "--n-test", 6]
    assert rr.main(argv) == 0
    report = json.loads((out / "readme_results.json").read_text())
    per_seed = [json.loads((out / "runs" / f"seed_{s}" / "results" / "results.json").read_text()) for s in (0, 1)]
    main_table, barricade = report["tables"]["main"], report["tables"]["barricade"]
    assert set(main_table) == set(per_seed[0]["metrics"])
    assert set(barricade) == {"GoIRL", *ex.BC_NAMES.values(), ex.LANE_ROUTES, "CV-6", ex.CV_FIT}
    for method, row in main_table.items():
        for column, k, key in rr.MAIN_COLUMNS:
            values = [r["metrics"][method][k][key] for r in per_seed]
            assert row[column]["values"] == values
            assert row[column]["mean"] == pytest.approx(np.mean(values), rel=1e-12, abs=1e-15)
            assert row[column]["std"] == pytest.approx(np.std(values, ddof=1), rel=1e-12, abs=1e-15)
    for method, row in barricade.items():
        values = [r["barricade"][method]["mass_after"] for r in per_seed]
        assert row["mass entering, after"]["mean"] == pytest.approx(np.mean(values), rel=1e-12, abs=1e-15)
    # one data set for both seeds: the baselines do not move, GoIRL does (its seed is the training seed)
    assert main_table["constant velocity (K=1)"]["minFDE6"]["std"] == 0.0
    assert main_table["nearest neighbour"]["minADE6"]["std"] == 0.0
    assert any(main_table["GoIRL"][c[0]]["std"] > 0 for c in rr.MAIN_COLUMNS)
    manifest = json.loads((out / "data" / "manifest.json").read_text())
    meta = report["meta"]
    assert meta["data"]["content_fingerprints"] == manifest["content_fingerprints"]
    assert manifest["counts"] == dict(train=8, val=4, test=6) and manifest["settings"]["seed"] == 5
    assert set(meta["steps"]) == {"generate", "run seed 0", "run seed 1"}
    assert all(step["seconds"] >= 0 and len(step["load_start"]) == 3 for step in meta["steps"].values())
    assert meta["steps"]["run seed 1"]["command"].endswith("--seed 1")
    md = (out / "readme_results.md").read_text()
    assert manifest["content_fingerprints"]["test"] in md and meta["cpu"] in md and meta["git_commit"] in md
    assert f"| GoIRL | {rr.cell(main_table['GoIRL']['minADE6'])} |" in md
    assert "over 2 training seeds" in md
    # both BCs in both tables, and each trained model's budget and kept step per seed (agent BC: 2 + 3)
    for name in ex.BC_NAMES.values():
        assert f"| {name} | {rr.cell(main_table[name]['minADE6'])} |" in md
        assert f"| {name} | {rr.cell(barricade[name]['mass entering, before'])} |" in md
    for seed in (0, 1):
        for name, folder, n in (("GoIRL", "stage2_full", 3), (ex.BC_NAMES["bc"], "bc", 5),
                                (ex.BC_NAMES["bc_grid"], "bc_grid", 3)):
            kept = ex.kept_validation(out / "runs" / f"seed_{seed}" / folder)
            assert f"| {name} | {seed} | {n} | {kept['kept_step']} / {n} | {kept['brier_min_fde6']:.3f} |" in md
    assert meta["scenes_used"]["test"] == [per_seed[0]["meta"]["n_test"]] and per_seed[0]["meta"]["n_test"] > 0
    assert f"{per_seed[0]['meta']['n_test']} test scenes kept by preprocessing" in md
    # the per-seed diagnostics come from the run folders: the kept step's validation and results.json
    diag = report["diagnostics"]["GoIRL"]
    for seed in (0, 1):
        run = out / "runs" / f"seed_{seed}" / "stage2_full"
        best = json.loads((run / "best.json").read_text())["step"]
        kept = next(e for e in json.loads((run / "log.json").read_text())["validation"] if e["step"] == best)
        assert diag[str(seed)]["val demo FDE"] == kept["demo_fde"]
        assert diag[str(seed)]["stage 2: kept step / last"] == f"{best} / 3"
        assert diag[str(seed)]["test demo FDE"] == per_seed[seed]["metrics"]["GoIRL"]["demo"]["demo_fde"]
        ordering = per_seed[seed]["barricade"]["reward_ordering"]["before"]
        assert diag[str(seed)]["R off road"] == ordering["off_road"]
        assert diag[str(seed)]["plans entering, after"] == per_seed[seed]["barricade"]["GoIRL"]["plan_share_after"]
    assert f"| GoIRL | 1 | {diag['1']['stage 1: kept step / last']} |" in md
    # GoIRL - method: each scene's metric averaged over the two seeds, then the paired cluster bootstrap
    loaded = [load_per_scene(out / "runs" / f"seed_{s}" / "results" / "per_scene.npz") for s in (0, 1)]
    ids = loaded[0][0]
    assert set(report["bootstrap"]) == set(main_table) - {"GoIRL"}
    for method, row in report["bootstrap"].items():
        mean = [np.mean([values[m]["brier_min_fde6"] for _, values in loaded], axis=0) for m in ("GoIRL", method)]
        expected = paired_bootstrap(*mean, [cluster_of(i) for i in ids], n_boot=rr.BOOTSTRAP_RESAMPLES,
                                    seed=rr.BOOTSTRAP_SEED)
        assert {k: row["brier_min_fde6"][k] for k in expected} == expected
        per_seed = [main_table["GoIRL"]["brier-minFDE6"]["values"][s] - main_table[method]["brier-minFDE6"]["values"][s]
                    for s in (0, 1)]
        assert row["brier_min_fde6"]["seed_values"] == pytest.approx(per_seed, rel=1e-9, abs=1e-12)
        assert f"| {method} | " in md.split("| GoIRL - method |")[1]
    # resume: both seeds have results.json, so no training runs again and the tables are the same
    monkeypatch.setattr(commands, "run_main", lambda args: pytest.fail("a finished seed was rerun"))
    assert rr.main(argv) == 0
    again = json.loads((out / "readme_results.json").read_text())
    assert again["tables"] == report["tables"]
    assert again["meta"]["steps"]["run seed 0"]["seconds"] == meta["steps"]["run seed 0"]["seconds"]
    assert again["meta"]["steps"]["generate"]["seconds"] == meta["steps"]["generate"]["seconds"]
    # the README's headline block: every figure from the report, one sentence per comparison by its interval
    headline = rr.headline_markdown(report)
    goirl = main_table["GoIRL"]
    assert f"| GoIRL | {rr._short(goirl['minFDE6'])} | {rr._short(goirl['MR6'])} | " in headline
    for method, row in report["bootstrap"].items():
        d = row["min_fde6"]
        word = "ahead" if d["high"] < 0 else "behind" if d["low"] > 0 else "level"
        line = next(x for x in headline.splitlines() if x.startswith(f"| {method} | "))
        assert line.startswith(f"| {method} | {rr._short(main_table[method]['minFDE6'])} |")
        assert line.endswith(f"| {interval_cell(d)} {word} |")                  # the interval and its reading
    assert f"GoIRL {rr._short(barricade['GoIRL']['mass entering, before'])} -> " in headline
    # the test split by the focal car's observed history: every subset's scenes are test scenes, the
    # subsets do not overlap, and each row is the seeds' subset means
    subsets = rr.history_subset_ids(out / "data")
    assert set(subsets) == {"moving", "stationary"} and not set(subsets["moving"]) & set(subsets["stationary"])
    for name, table in report["tables"]["synthetic_subsets"].items():
        index = [ids.index(i) for i in subsets[name] if i in ids]
        assert table["n"] == len(index) > 0
        want = [values["GoIRL"]["min_fde6"][index].mean() for _, values in loaded]
        assert table["rows"]["GoIRL"]["minFDE6"]["values"] == pytest.approx(want, rel=1e-12)
        assert f"*Test split, {name} focal cars* ({len(index)} scenes" in md


def test_run_subprocess_records_the_step_and_keeps_the_output(tmp_path):
    """``--jobs``: a seed runs as its own ``python -m goirl_ref`` process; its record and log are written."""
    import threading
    rr = _script()
    steps, steps_file, log = {}, tmp_path / "steps.json", tmp_path / "runs" / "seed_0.log"
    rr.run_subprocess("run seed 0", ["generate", "--help"], steps, steps_file, log, threading.Lock(),
                      extra=lambda name: dict(data_fingerprints={"test": "abc"}, named=name))
    record = json.loads(steps_file.read_text())["run seed 0"]
    assert record["command"] == "python -m goirl_ref generate --help" and record["parallel_jobs"] is True
    assert record["seconds"] >= 0 and record["data_fingerprints"] == {"test": "abc"} and record["named"] == "run seed 0"
    assert "--n-train" in log.read_text()                     # the child's own output, kept
    with pytest.raises(SystemExit, match="failed with exit code 2"):
        rr.run_subprocess("run seed 1", ["generate", "--no-such-flag"], steps, steps_file, log, threading.Lock())


def test_aggregate_metrics_of_real_track_results_skips_missing_columns():
    rr = _script()
    real = [{"metrics": _results(dict(ade=a, fde=2 * a), 0.1)["metrics"],
             "subsets": {"moving": {"metrics": {"GoIRL": {
                 "k6": dict(min_ade=a, min_fde=3 * a, miss=0.5, brier_min_fde=1.0, brier=0.2),
                 "k1": dict(min_ade=a, min_fde=4 * a, miss=1.0, brier_min_fde=4.0, brier=0.0)}}}}}
            for a in (1.0, 3.0)]
    table = rr.aggregate_metrics([r["metrics"] for r in real])
    assert table["GoIRL"]["minFDE6"]["mean"] == pytest.approx(4.0, rel=1e-12)
    assert table["GoIRL"]["minFDE6"]["std"] == pytest.approx(np.sqrt(8.0), rel=1e-12)
    moving = rr.aggregate_metrics([r["subsets"]["moving"]["metrics"] for r in real])
    assert moving["GoIRL"]["minFDE1"]["values"] == [4.0, 12.0]
    assert "spread6" not in moving["GoIRL"] and "spread6" in table["GoIRL"]      # the moving subset has no spread


def test_run_all_runs_the_steps_side_by_side_and_records_each(tmp_path):
    rr = _script()
    steps, steps_file = {}, tmp_path / "steps.json"
    todo = [(f"run seed {k}", ["generate", "--help"], tmp_path / f"seed_{k}.log") for k in (0, 1)]
    rr.run_all(todo, 2, steps, steps_file)
    recorded = json.loads(steps_file.read_text())
    assert set(recorded) == {"run seed 0", "run seed 1"} and all(r["parallel_jobs"] for r in recorded.values())
    assert all("--n-train" in (tmp_path / f"seed_{k}.log").read_text() for k in (0, 1))


def test_seed_bootstrap_averages_each_scene_over_the_seeds(tmp_path):
    """Seed 0: GoIRL 1 m better on every scene, seed 1: 3 m: the seed-averaged difference is exactly -2
    (a zero-width interval) and the spread over seeds is std(-1, -3) = sqrt(2)."""
    rr = _script()
    ids = [f"traffic-{run:010x}-{focal:03d}" for run in range(4) for focal in range(3)]
    base = np.linspace(1.0, 4.0, 12)
    paths = []
    for seed, gain in ((0, 1.0), (1, 3.0)):
        per_scene = {name: {"min_fde6": v, "mr6": (v > 2).astype(float), "brier_min_fde6": v + 0.5}
                     for name, v in (("GoIRL", base), ("CV", base + gain), ("only seed 0", base))[:3 - seed]}
        paths.append(tmp_path / f"seed_{seed}.npz")
        save_per_scene(paths[-1], ids, per_scene)
    table = rr.seed_bootstrap(paths)
    assert set(table) == {"CV"}                                        # a row missing from a seed is left out
    d = table["CV"]["min_fde6"]
    assert d["mean"] == pytest.approx(-2.0, rel=1e-12) and d["low"] == pytest.approx(-2.0, rel=1e-12)
    assert d["high"] == pytest.approx(-2.0, rel=1e-12) and d["n_clusters"] == 4 and d["n_scenes"] == 12
    assert d["seed_values"] == pytest.approx([-1.0, -3.0], rel=1e-12)
    assert d["seed_std"] == pytest.approx(np.sqrt(2.0), rel=1e-12)
    sub = rr.seed_bootstrap(paths, index=[0, 1, 2])                    # one traffic run
    assert sub["CV"]["min_fde6"]["n_clusters"] == 1 and sub["CV"]["min_fde6"]["n_scenes"] == 3
    md = "\n".join(rr.bootstrap_markdown(table, "traffic runs"))
    assert "| CV | -2.000 [-2.000, -2.000] ± 1.414 |" in md and "over 4 traffic runs (12 scenes" in md
    assert "averaged over the 2 seeds" in md
    save_per_scene(tmp_path / "other.npz", ids[::-1],
                   {"GoIRL": {k: base for k in ("min_fde6", "mr6", "brier_min_fde6")}})
    with pytest.raises(ValueError, match="other scenes"):
        rr.seed_bootstrap([paths[0], tmp_path / "other.npz"])


def test_write_block_replaces_only_the_marked_text_and_refuses_a_file_without_markers(tmp_path):
    rr = _script()
    doc = tmp_path / "doc.md"
    doc.write_text("intro\n<!-- results:x -->\nold\n<!-- /results:x -->\noutro\n")
    rr.write_block(doc, "x", "new table\n")
    assert doc.read_text() == "intro\n<!-- results:x -->\nnew table\n<!-- /results:x -->\noutro\n"
    rr.write_block(doc, "x", "again")
    assert doc.read_text() == "intro\n<!-- results:x -->\nagain\n<!-- /results:x -->\noutro\n"
    with pytest.raises(ValueError, match="needs one '<!-- results:y -->' line"):
        rr.write_block(doc, "y", "text")


def test_realism_markdown_is_generate_s_comparison_under_its_command(tmp_path):
    rr = _script()
    (tmp_path / "realism_comparison.md").write_text("# Realism: synthetic split and real logs\n\n| quantity | synthetic |"
                                                    " real logs |\n|---|---|---|\n| kind stationary | 0.65 | 0.6663 |\n"
                                                    "\n![histograms](realism_comparison.png)\n")
    text = rr.realism_markdown(tmp_path, "python benchmarks/readme_results.py --out X")
    assert text.splitlines()[0].startswith("The test split of the README's run (`python benchmarks/readme_results.py "
                                           "--out X`")
    assert "| kind stationary | 0.65 | 0.6663 |" in text and "realism_comparison.png" not in text
    assert text.endswith("(figures/realism.png)\n") and "# Realism" not in text


def test_subset_tables_average_each_subset_over_its_scenes_then_the_seeds(tmp_path):
    rr = _script()
    ids = [f"traffic-{run:010x}-{focal:03d}" for run in range(4) for focal in range(3)]
    base = np.linspace(1.0, 4.0, 12)
    paths = []
    for seed, gain in ((0, 1.0), (1, 3.0)):
        paths.append(tmp_path / f"seed_{seed}.npz")
        save_per_scene(paths[-1], ids, {name: {"min_fde6": v, "mr6": 0 * v, "brier_min_fde6": v + 0.5}
                                        for name, v in (("GoIRL", base), ("CV", base + gain))})
    tables, boot = rr.subset_tables(paths, {"moving": ids[:3], "stationary": ids[3:6] + ["not scored"],
                                            "none": ["not scored"]})
    assert set(tables) == {"moving", "stationary"} and tables["stationary"]["n"] == 3   # unscored ids left out
    cv = tables["moving"]["rows"]["CV"]["minFDE6"]
    assert cv["values"] == pytest.approx([base[:3].mean() + 1.0, base[:3].mean() + 3.0], rel=1e-12)
    assert cv["std"] == pytest.approx(np.sqrt(2.0), rel=1e-12)
    d = boot["moving"]["CV"]["min_fde6"]
    assert d["mean"] == pytest.approx(-2.0, rel=1e-12) and d["n_scenes"] == 3 and d["n_clusters"] == 1


def test_reference_comparison_sets_the_readme_model_beside_the_synthetic_only_one(tmp_path):
    """README model 1 m worse on every scene than the synthetic-only model: the paired difference is +1,
    and the reading holds it to the synthetic-only model's seed spread."""
    rr = _script()
    ids = [f"traffic-{run:010x}-{focal:03d}" for run in range(3) for focal in range(2)]
    base = np.linspace(1.0, 2.0, 6)
    mix_paths, ref_paths = [], []
    for seed in (0, 1):
        for paths, offset, name in ((mix_paths, 1.0, "mix"), (ref_paths, 0.0, "ref")):
            paths.append(tmp_path / f"{name}_{seed}.npz")
            save_per_scene(paths[-1], ids, {"GoIRL": {"min_fde6": base + offset + 0.1 * seed, "mr6": 0 * base,
                                                      "brier_min_fde6": base + offset}})
    mix = [_results(dict(ade=1.0, fde=2.5 + 0.1 * s), 0.1) for s in (0, 1)]
    ref = [_results(dict(ade=1.0, fde=v), 0.1) for v in (1.0, 1.4)]
    for r in ref:                                        # the reference's baselines join the table; BC does not
        r["metrics"]["CV"] = r["metrics"]["BC (agent feature)"] = r["metrics"]["GoIRL"]
    out = rr.reference_comparison(mix_paths, ref_paths, mix, ref)
    assert list(out["table"])[:2] == ["GoIRL (README model)", "GoIRL (synthetic-only model)"]
    assert out["table"]["GoIRL (synthetic-only model)"]["minFDE6"]["values"] == [1.0, 1.4]
    assert list(out["table"])[2:] == ["CV"]
    assert out["difference"]["min_fde6"]["mean"] == pytest.approx(1.0, rel=1e-12) and out["n_scenes"] == 6
    assert out["reference_sd"] == pytest.approx(np.std([1.0, 1.4], ddof=1), rel=1e-12)
    reading = rr.reference_reading(out)
    assert "+1.350 m minFDE6" in reading and "beyond the synthetic-only model's seed spread (0.283 m)" in reading
    out["reference_sd"] = 2.0
    assert "within the synthetic-only model's seed spread (2.000 m)" in rr.reference_reading(out)
    with pytest.raises(ValueError, match="other scenes"):
        rr.reference_comparison(mix_paths, [ref_paths[0], _shuffled(tmp_path, ids)], mix, ref)


def _shuffled(tmp_path, ids):
    path = tmp_path / "shuffled.npz"
    save_per_scene(path, ids[::-1], {"GoIRL": {k: np.ones(len(ids)) for k in ("min_fde6", "mr6", "brier_min_fde6")}})
    return path


def test_reference_steps_are_the_documented_commands_and_finished_ones_are_left_out(tmp_path):
    rr = _script()
    out, ref = tmp_path / "out", tmp_path / "out" / "data_synthetic"
    sizes = {"steps": None}
    names = [name for name, _, _ in rr._reference_todo(out, ref, [0, 1], sizes, {}, slice(0, 4))]
    assert len(names) == 8 and names[0] == "synthetic-only stage 1 seed 0"
    first = rr._reference_todo(out, ref, [3], sizes, {}, slice(0, 1))[0]
    assert first[1] == ["train", "--stage", "1", "--data", str(ref), "--run", str(out / "runs_synthetic" / "seed_3"),
                        "--seed", "3"]
    readme = rr._reference_todo(out, ref, [3], {"steps": 5}, {}, slice(3, 4))[0]
    assert readme[1] == ["evaluate", "--data", str(ref), "--run", str(out / "runs" / "seed_3"), "--out",
                         str(out / "runs" / "seed_3" / "results_synthetic"), "--seed", "3"]
    stage2 = rr._reference_todo(out, ref, [3], {"steps": 5}, {}, slice(1, 2))[0]
    assert stage2[1][-2:] == ["--steps", "5"]
    done = out / "runs_synthetic" / "seed_0" / "stage1" / "best.npz"
    done.parent.mkdir(parents=True)
    done.write_bytes(b"")
    assert rr._reference_todo(out, ref, [0], sizes, {}, slice(0, 1))            # not recorded: run again
    assert not rr._reference_todo(out, ref, [0], sizes, {"synthetic-only stage 1 seed 0": {}}, slice(0, 1))
