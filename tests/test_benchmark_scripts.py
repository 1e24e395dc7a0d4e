"""Every script in ``benchmarks/`` imports (its ``main`` is not run): a renamed library function must
break this test, not the next person who runs the benchmark."""
import json
import subprocess
import sys

import numpy as np
import pytest

from helpers import REPO, benchmark_script

SCRIPTS = sorted(p.stem for p in (REPO / "benchmarks").glob("*.py"))


def test_every_benchmark_script_imports():
    assert {"bench_stage1", "bench_stage2", "profile_stage1", "profile_stage2", "readme_results"} <= set(SCRIPTS)
    code = ("import importlib, sys\n"
            f"sys.path.insert(0, {str(REPO / 'benchmarks')!r})\n"
            "failed = []\n"
            f"for name in {SCRIPTS!r}:\n"
            "    try:\n"
            "        importlib.import_module(name)\n"
            "    except Exception as exc:\n"
            "        failed.append(f'{name}: {type(exc).__name__}: {exc}')\n"
            "print('\\n'.join(failed))\n"
            "sys.exit(1 if failed else 0)\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_bench_memory_data_and_child(tmp_path):
    """bench_memory's split of N files cycles through the base scenes, and one child measurement runs
    through the scene cache (its folder beside the data) and reports every column of the table."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    import bench_memory

    folders = bench_memory.make_data(tmp_path, [6], base=4)
    train = sorted((folders[6] / "train").glob("*.npz"))
    base = sorted((tmp_path / "base" / "train").glob("*.npz"))
    assert len(train) == 6 and [p.read_bytes() for p in train] == [base[k % 4].read_bytes() for k in range(6)]
    row = bench_memory.child(folders[6], "cache", steps=1, config_name="small_da2")
    assert len(list((folders[6] / "scene_cache").iterdir())) == 2           # train and val
    assert row["peak_mb"] >= row["peak_after_prepare_mb"] > 0 and row["read_scenes_ms"] > 0
    assert row["memo_row_mb"] > 0.1 and 1 < row["scene_file_kb"] < 1000
    assert "| 6 | cache |" in bench_memory.table([{"size": 6, "mode": "cache", **row}])


def test_lateral_error_splits_the_best_mode_along_and_across_the_true_direction():
    le = benchmark_script("lateral_error")
    t = np.arange(1, 31, dtype=np.float64)
    gt = np.stack([np.stack([t, np.zeros(30)], -1),                            # straight along +x
                   np.stack([np.zeros(30), t], -1),                            # straight along +y
                   np.zeros((30, 2))])                                         # parked: the agent's heading
    pred = np.zeros((3, 2, 30, 2))
    pred[0, 0] = gt[0] + [2.0, 0.5]            # best: 2 m ahead, 0.5 m to the left of +x
    pred[0, 1] = gt[0] + [9.0, 0.0]
    pred[1, 0] = gt[1] + [0.0, -1.0]            # best: 1 m short along +y; across (+90 degrees of +y is -x) 0
    pred[1, 1] = gt[1] + [3.0, 3.0]
    pred[2, 1] = [0.3, -0.4]                    # best of the parked scene: along +x 0.3, across -0.4
    pred[2, 0] = [5.0, 5.0]
    parts = le.decompose(pred, gt)
    np.testing.assert_allclose(parts["along"], [2.0, -1.0, 0.3], atol=1e-12)
    np.testing.assert_allclose(parts["across"], [0.5, 0.0, -0.4], atol=1e-12)
    np.testing.assert_allclose(parts["fde"], [np.hypot(2.0, 0.5), 1.0, 0.5], atol=1e-12)
    row = le.summary(parts)
    assert row["mean |across|"] == pytest.approx(0.3, abs=1e-12) and row["mean along"] == pytest.approx(1.3 / 3)
    with pytest.raises(ValueError, match="pred must be"):
        le.decompose(pred[0], gt)
    masks = {"stationary": np.array([False, False, True]), "moving": np.array([True, True, False]),
             "none": np.zeros(3, dtype=bool)}
    six = np.concatenate([pred, np.repeat(pred[:, :1] + 100.0, 4, axis=1)], axis=1)   # 4 far modes: K = 6
    tables = le.subset_tables({"m": (six, None), "one mode": (pred[:, :1], None)}, gt, masks)
    assert list(tables) == ["all", "stationary", "moving"] and list(tables["all"]) == ["m"]
    assert tables["all"]["m"] == {"n": 3, **row}
    assert tables["moving"]["m"]["n"] == 2 and tables["moving"]["m"]["mean along"] == pytest.approx(0.5)
    assert tables["stationary"]["m"]["mean |across|"] == pytest.approx(0.4)


def test_plan_following_combine_averages_seeds_and_counts_wins(tmp_path):
    pf = benchmark_script("plan_following")

    def report(full, anchor, steps=300):
        row = lambda b: {"min_fde6": b - 0.5, "mr6": 0.1, "brier_min_fde6": b, "spread6": 2.0, "demo_fde": 1.0,
                         "min_fde6_moving": b + 1.0}
        return {"rows": {"GoIRL (full)": row(full), "GoIRL (no_plan_anchor)": row(anchor),
                         "nearest neighbour": {k: v for k, v in row(2.0).items() if k != "demo_fde"}},
                "meta": {"steps": steps, "n_val": 150}}
    reports = [report(1.0, 1.2), report(1.1, 1.0), report(1.2, 1.5)]
    out, text = pf.combine(reports, ["a", "b", "c"])
    full = out["rows"]["GoIRL (full)"]["brier_min_fde6"]
    assert full["mean"] == pytest.approx(1.1) and full["sd"] == pytest.approx(0.1)
    assert out["rows"]["GoIRL (no_plan_anchor)"]["seeds_better_than_full"] == 1      # only seed b: 1.0 < 1.1
    assert "| GoIRL (no_plan_anchor) | 0.733 ± 0.252 |" in text and "| 1 of 3 |" in text
    assert "| nearest neighbour |" in text and text.split("| nearest neighbour |")[1].split("\n")[0].count(" - ") == 2
    assert "| minFDE6 moving |" in text and "| 2.100 ± 0.100 | - |" in text          # full's moving column
    with pytest.raises(ValueError, match="at least two"):
        pf.combine(reports[:1], ["a"])
    doc = tmp_path / "doc.md"
    doc.write_text("x\n<!-- bench:levers-seeds -->\nold\n<!-- /bench:levers-seeds -->\ny\n")
    for i, r in enumerate(reports):
        (tmp_path / f"s{i}").mkdir()
        (tmp_path / f"s{i}" / "plan_following.json").write_text(__import__("json").dumps(r))
    assert pf.main(["--combine", *(str(tmp_path / f"s{i}") for i in range(3)), "--out", str(tmp_path / "o"),
                    "--doc", str(doc)]) == 0
    assert "| 1 of 3 |" in doc.read_text() and "old" not in doc.read_text() and doc.read_text().endswith("y\n")


def test_readme_figure_draws_turning_scenes_first(tmp_path):
    rf = benchmark_script("readme_figure")
    from goirl_ref.checkpoint import load_pretrained, toy_split
    from goirl_ref import viz
    config, _, _ = load_pretrained()
    scenes, _ = toy_split(config)
    picked = rf.pick_scenes(scenes, 3)
    assert len(picked) == 3 and all(viz.ground_truth_maneuver(scenes[i]) in ("left", "right") for i in picked)
    assert rf.main(["--out", str(tmp_path / "f.png"), "--n", "1"]) == 0 and (tmp_path / "f.png").stat().st_size > 1000


def test_mix_realism_ranks_candidates_by_their_realism_distance(tmp_path, monkeypatch):
    """Two candidates on 4 validation scenes each: the table is sorted by the total, each row's terms are
    ``realism_distance`` of that candidate's generated split against the real windows, and ``--doc``
    writes the table between its markers."""
    from goirl_ref.scene.npz import load_generated_split
    from goirl_ref.scene.synthetic import realism
    mr = benchmark_script("mix_realism")
    candidates = [dict(stop_share=0.1, parked_density=1 / 640, junction_share=0.0),
                  dict(stop_share=0.4, parked_density=1 / 160, junction_share=0.85)]
    monkeypatch.setattr(mr, "CANDIDATES", candidates)
    doc = tmp_path / "doc.md"
    doc.write_text("before\n<!-- bench:mix-realism -->\nold\n<!-- /bench:mix-realism -->\nafter\n")
    out = tmp_path / "out"
    assert mr.main(["--out", str(out), "--n", "4", "--jobs", "1", "--real-map-share", "0", "--doc", str(doc)]) == 0
    report = json.loads((out / "mix_realism.json").read_text())
    rows = report["candidates"]
    assert [r["name"] for r in rows] != [] and {r["name"] for r in rows} == {mr.name_of(c) for c in candidates}
    assert [r["distance"]["total"] for r in rows] == sorted(r["distance"]["total"] for r in rows)
    real = realism.focal_samples(realism.real_windows())
    for r in rows:
        again = realism.realism_distance(realism.focal_samples(load_generated_split(out / r["name"] / "val")), real)
        assert r["distance"] == pytest.approx(again, rel=1e-12)
        assert f"| {r['name']} | " in doc.read_text()
    assert mr.name_of(candidates[0]) == "stop0.1_park1in640_junction0"
    text = doc.read_text()
    assert text.startswith("before\n<!-- bench:mix-realism -->\n| candidate |") and text.endswith("after\n")
    assert "old" not in text
