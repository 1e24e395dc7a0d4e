"""The measured blocks of docs/benchmarks.md: ``bench_common.write_doc_block`` and what each benchmark script
writes into its block from a result dict (hand-made here; the measurements themselves are run by hand)."""
import pytest

from helpers import REPO, benchmark_script


@pytest.mark.parametrize("script", ["bench_stage1", "bench_stage2", "bench_irl", "bench_memory"])
def test_docs_benchmarks_md_holds_each_scripts_block_once(script):
    block = benchmark_script(script).BLOCK
    doc = (REPO / "docs" / "benchmarks.md").read_text()
    begin, end = f"<!-- bench:{block} -->", f"<!-- /bench:{block} -->"
    assert doc.count(begin) == 1 and doc.count(end) == 1 and doc.index(begin) < doc.index(end)


def test_write_doc_block_replaces_exactly_the_block(tmp_path):
    common = benchmark_script("bench_common")
    doc = tmp_path / "doc.md"
    doc.write_text("intro\n<!-- bench:a -->\nold\n<!-- /bench:a -->\nmiddle\n<!-- bench:b -->\nkept\n"
                   "<!-- /bench:b -->\noutro")
    common.write_doc_block(doc, "a", "| new | table |\n\n")
    assert doc.read_text() == ("intro\n<!-- bench:a -->\n| new | table |\n<!-- /bench:a -->\nmiddle\n<!-- bench:b -->\n"
                               "kept\n<!-- /bench:b -->\noutro")
    common.write_doc_block(doc, "a", "again")                       # replaced, not appended to
    assert doc.read_text().count("again") == 1 and "new" not in doc.read_text() and "kept" in doc.read_text()


@pytest.mark.parametrize("body", ["no markers\n",
                                  "<!-- bench:a -->\nonly the opening one\n",
                                  "<!-- /bench:a -->\nclosing first\n<!-- bench:a -->\n",
                                  "<!-- bench:a -->\n<!-- /bench:a -->\n<!-- bench:a -->\n<!-- /bench:a -->\n"])
def test_write_doc_block_refuses_missing_duplicated_or_misordered_markers(tmp_path, body):
    common = benchmark_script("bench_common")
    doc = tmp_path / "doc.md"
    doc.write_text(body)
    with pytest.raises(ValueError) as err:
        common.write_doc_block(doc, "a", "text")
    message = str(err.value)
    assert "\n" not in message and str(doc) in message and "<!-- bench:a -->" in message
    assert doc.read_text() == body                                   # nothing written


def test_write_doc_block_other_tag(tmp_path):
    common = benchmark_script("bench_common")
    doc = tmp_path / "doc.md"
    doc.write_text("<!-- results:x -->\n<!-- /results:x -->\n")
    common.write_doc_block(doc, "x", "table", tag="results")
    assert doc.read_text() == "<!-- results:x -->\ntable\n<!-- /results:x -->\n"


def test_provenance_line_names_command_machine_load_and_a_quick_check():
    common = benchmark_script("bench_common")
    p = {"command": "python benchmarks/bench_x.py --quick", "date": "2030-01-02 03:04 UTC", "cpu": "Some CPU 9000",
         "cores": 2, "load_start": [0.25, 0.5, 0.5], "load_end": [1.5, 1, 1], "quick": True}
    line = common.provenance_line(p)
    assert "\n" not in line
    for part in ("2030-01-02 03:04 UTC", "`python benchmarks/bench_x.py --quick`", "Some CPU 9000 (2 cores)",
                 "load average 0.25 at the start and 1.50 at the end", "not a measurement"):
        assert part in line
    assert "not a measurement" not in common.provenance_line({**p, "quick": False})
    assert "not recorded" in common.provenance_line(None)
    started = common.start_provenance("bench_x.py", ["--reps", 3, "--doc", "my docs/b.md"], quick=False)
    assert started["command"] == "python benchmarks/bench_x.py --reps 3 --doc 'my docs/b.md'"
    assert started["cores"] >= 1 and len(started["load_start"]) == 3 and started["cpu"]
    assert "load_end" in common.end_provenance(started)


def test_benchmark_command_runs_a_script_as_python_benchmarks_script_would(tmp_path, monkeypatch):
    """``python -m goirl_ref benchmark NAME``: the script sees its own folder on sys.path (its sibling
    imports) and none of our arguments; both are restored afterwards."""
    import argparse
    import json
    import sys
    from goirl_ref import commands
    bench = tmp_path / "benchmarks"
    bench.mkdir()
    (bench / "bench_sibling_for_test.py").write_text("VALUE = 7\n")
    (bench / "bench_x.py").write_text("import json, sys\nfrom bench_sibling_for_test import VALUE\n"
                                      "if __name__ == '__main__':\n"
                                      "    open(sys.argv[0] + '.out', 'w').write(json.dumps([sys.argv, VALUE]))\n")
    monkeypatch.setattr(commands, "__file__", str(tmp_path / "goirl_ref" / "commands.py"))
    monkeypatch.setattr(sys, "argv", ["goirl_ref", "benchmark", "x"])
    monkeypatch.delitem(sys.modules, "bench_sibling_for_test", raising=False)
    path_before = list(sys.path)
    assert commands.benchmark_main(argparse.Namespace(names=["x"])) == 0
    sys.modules.pop("bench_sibling_for_test", None)
    assert json.loads((bench / "bench_x.py.out").read_text()) == [[str(bench / "bench_x.py")], 7]
    assert sys.argv == ["goirl_ref", "benchmark", "x"] and sys.path == path_before
    (bench / "bench_x.py.out").unlink()
    with pytest.raises(SystemExit, match="no benchmark"):                  # refused before anything runs
        commands.benchmark_main(argparse.Namespace(names=["x", "nope"]))
    assert not (bench / "bench_x.py.out").exists()


# ------------------------------------------------------------------ each script's block, from a hand-made result

PROVENANCE = {"command": "python benchmarks/bench_x.py --doc docs/benchmarks.md", "date": "2030-01-02 03:04 UTC",
              "cpu": "Some CPU 9000", "cores": 2, "load_start": [0.1, 0, 0], "load_end": [0.2, 0, 0], "quick": False}


def render_through_main(script, result, tmp_path):
    """``script.main(["--render", JSON, "--doc", DOC])`` on a doc holding the script's block: the block it
    writes is ``script.markdown(result)``, and nothing is measured."""
    import json
    (tmp_path / "r.json").write_text(json.dumps(result))
    doc = tmp_path / "doc.md"
    begin, end = f"<!-- bench:{script.BLOCK} -->", f"<!-- /bench:{script.BLOCK} -->"
    doc.write_text(f"before\n{begin}\n(not yet measured)\n{end}\nafter\n")
    script.main(["--render", str(tmp_path / "r.json"), "--doc", str(doc)])
    text = script.markdown(result)
    assert doc.read_text() == f"before\n{begin}\n{text}{end}\nafter\n"
    return text


def test_bench_stage1_block(tmp_path):
    bench = benchmark_script("bench_stage1")
    tp = {"1proc_float64": 2.0, "1proc_float32": 4.0, "2proc_float64": 3.0, "2proc_float32": 5.0,
          "1proc_float64_da2": 6.0, "1proc_float32_da2": 7.0, "2proc_float64_da2": 8.0, "2proc_float32_da2": 10.0}
    result = {"median_ms": {"numpy": 400.0, "torch": 500.0, "numpy_cpu": 390.0, "torch_cpu": 600.0, "numpy32": 300.0,
                            "torch32": 250.0},
              "setting": {"batch": 4, "reps": 5, "sizes": {"agents": 53, "lane_nodes": 1416, "da_nodes": 6797,
                                                           "da_edges": 167578}},
              "throughput_scenes_per_s": tp, "jobs": 2, "n_params": 119106, "machine": {"threads": 1},
              "ratio_numpy_over_torch": 0.8, "ratio_cpu_time": 0.65, "ratio_numpy_over_torch_float32": 1.2,
              "provenance": PROVENANCE}
    text = render_through_main(bench, result, tmp_path)
    assert text.splitlines()[0] == benchmark_script("bench_common").provenance_line(PROVENANCE)
    for row in ("| float64, wall | 400.0 | 500.0 | 0.80 |", "| float64, CPU time | 390.0 | 600.0 | 0.65 |",
                "| float32, wall | 300.0 | 250.0 | 1.20 |",
                "| 1-m DA lattice (the paper's) | 2.00 (x1.00) | 4.00 (x2.00) | 3.00 (x1.50) | 5.00 (x2.50) |",
                "| 2-m DA lattice (run's default, small_da2) | 6.00 (x3.00) | 7.00 (x3.50) | 8.00 (x4.00) | "
                "10.00 (x5.00) |",
                "B = 4 synthetic scenes (53 agents, 1,416 lane nodes, 6,797 DA nodes, 167,578 DA edges",
                "2 processes float32", "median of 5"):
        assert row in text, row


def test_bench_stage2_block(tmp_path):
    bench = benchmark_script("bench_stage2")
    med = {"numpy_train": 350.0, "torch_train": 430.0, "numpy_infer": 560.0, "torch_infer": 500.0,
           "numpy_train_cpu": 340.0, "torch_train_cpu": 420.0, "numpy_infer_cpu": 550.0, "torch_infer_cpu": 490.0,
           "numpy_train32": 280.0, "torch_train32": 320.0, "numpy_infer32": 420.0, "torch_infer32": 380.0}
    paired = {"train_step": (0.7, 0.8, 0.9), "inference": (0.95, 1.05, 1.15), "train_step_float32": (0.8, 0.85, 0.9),
              "inference_float32": (1.0, 1.1, 1.2)}
    result = {"median_ms": med, "paired_ratios": {k: dict(zip(("min", "median", "max"), v)) for k, v in paired.items()},
              "ratio_numpy_over_torch": {"train_step": 0.81, "inference": 1.12, "train_step_cpu": 0.82,
                                         "inference_cpu": 1.13, "train_step_float32": 0.88, "inference_float32": 1.11},
              "float32_speedup_numpy": {"train_step": 1.25, "inference": 1.33},
              "throughput_scenes_per_s": {"1proc_float64": 4.0, "2proc_float64": 6.0}, "jobs": 2,
              "setting": {"train": {"batch": 2, "n_plans": 64}, "infer": {"batch": 1, "n_plans": 600},
                          "throughput": {"batch": 4, "n_plans": 64}, "reps": 5},
              "machine": {"threads": 1}, "n_params": 320431, "provenance": {**PROVENANCE, "quick": True}}
    text = render_through_main(bench, result, tmp_path)
    assert "not a measurement" in text.splitlines()[0]
    for row in ("| training step, B = 2, L = 64, float64 | 350.0 | 430.0 | 0.81 | 0.70 / 0.80 / 0.90 |",
                "| same, float32 | 280.0 | 320.0 | 0.88 | 0.80 / 0.85 / 0.90 |",
                "| inference, one scene, L = 600, float64 | 560.0 | 500.0 | 1.12 | 0.95 / 1.05 / 1.15 |",
                "| same, float32 | 420.0 | 380.0 | 1.11 | 1.00 / 1.10 / 1.20 |",
                "| training step, float64, CPU time | 340.0 | 420.0 | 0.82 | |",
                "| inference, float64, CPU time | 550.0 | 490.0 | 1.13 | |",
                "x1.25 (training step), x1.33 (inference)",
                "| training throughput, B = 4, float64 | 1 process | 2 processes",
                "| scenes/s | 4.00 | 6.00 | x1.50 |", "320,431 parameters"):
        assert row in text, row


def test_bench_irl_block(tmp_path):
    bench = benchmark_script("bench_irl")

    def variant(scale):
        parts = {"value_iteration": 10.0 * scale, "svf": 2.0 * scale, "sampling": 8.0 * scale, "total": 20.0 * scale}
        return {"setting": {"batch": 16, "grid": [25, 25], "horizon": 25, "n_samples": 600, "reps": 9},
                "median_ms": {"numpy": parts, "torch_1_thread": {k: 2 * v for k, v in parts.items()},
                              "torch_2_threads": {k: 4 * v for k, v in parts.items()}},
                "median_cpu_ms": {"numpy": {k: v / 2 for k, v in parts.items()},
                                  "torch_1_thread": {k: v for k, v in parts.items()}},
                "torch_reference": "torch_1_thread", "ratio_numpy_over_torch": {k: 0.5 for k in parts},
                "cpu_ratio_numpy_over_torch_1_thread": {k: 0.5 for k in parts},
                "machine": {"load_average_1min": 0.1, "cpu_count": 2}}
    result = {"stationary": variant(1.0), "time_dependent": variant(3.0), "provenance": PROVENANCE}
    text = render_through_main(bench, result, tmp_path)
    assert text.splitlines()[0].startswith("Measured 2030-01-02 03:04 UTC")
    assert "stationary value iteration: B = 16, 25 x 25" in text and "time-dependent value iteration" in text
    assert "| part | NumPy, wall (ms) | torch 1 thread, wall (ms) | torch 2 threads, wall (ms) |" in text
    assert "| value iteration | 10.00 | 20.00 | 40.00 | 0.50 | 5.00 | 10.00 | 0.50 |" in text
    assert "| total | 60.00 | 120.00 | 240.00 | 0.50 | 30.00 | 60.00 | 0.50 |" in text       # time-dependent
    assert "wall ratio against torch 1 thread" in text


def test_bench_memory_block(tmp_path):
    bench = benchmark_script("bench_memory")
    rows = []
    for size, peak in ((200, 500.0), (2000, 1500.0)):
        for mode, factor in zip(bench.MODES, (1.0, 0.4, 0.4)):
            rows.append({"size": size, "mode": mode, "peak_after_prepare_mb": 100.0 * factor, "peak_mb": peak * factor,
                         "prepare_s": 12.5, "stage1_step_s": 2.25, "stage2_step_s": 2.5, "read_scenes_ms": 20.0,
                         "memo_rows_ms": 6.5, "memo_row_mb": 1.44, "scene_file_kb": 45.0})
    result = {"settings": {"config": "small_da2", "steps": 2, "sizes": [200, 2000], "base": 200}, "rows": rows,
              "seconds": 482.0, "provenance": PROVENANCE}
    text = render_through_main(bench, result, tmp_path)
    assert text.splitlines()[0].startswith("Measured 2030-01-02 03:04 UTC")
    for row in ("| 200 | memory | 100 | 500 | 12.5 | 2.25 | 2.50 | 20.00 | 6.50 |",
                "| 2000 | cache, reused | 40 | 600 | 12.5 | 2.25 | 2.50 | 20.00 | 6.50 |",
                "Config small_da2; 2 steps of 4 scenes per stage; train splits of 200 and 2000 files cycling through "
                "200 generated scenes; one process per row; 482 s in all.",
                "stage-1 memo row (one scene's stage-1 outputs): 1.44 MB", "45 kB on disk",
                "- memory: peak RSS x3.00 from 200 to 2000 training scenes.",
                "- cache, reused: peak RSS x3.00 from 200 to 2000 training scenes."):
        assert row in text, row
