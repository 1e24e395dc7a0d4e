"""benchmarks/bench_scale.py: the wall-time model's arithmetic and the doc block it writes (the measurements
themselves are run by hand: `python benchmarks/bench_scale.py --out DIR [--quick]`)."""
import pytest

from helpers import benchmark_script


def stage(per_scene, n_params):
    return {"per_scene_s": per_scene, "n_params": n_params, "step_s": 4 * per_scene, "step_cpu_s": 4 * per_scene,
            "batch": 4, "peak_rss_setup_mb": 100.0, "peak_rss_mb": 150.0, "n_plans_train": 32}


def test_wall_time_model_by_hand():
    bench = benchmark_script("bench_scale")
    stages = {"x": {1: stage(0.5, 1_000_000), 2: stage(0.25, 500_000)}}
    tp = {"x": {"efficiency_loky_2": 0.8, "efficiency_dask_2": 0.5}}
    model = bench.wall_time_model(stages, tp, epochs=2, machines=[1, 4], bandwidth=1e8)
    assert model["steps_per_stage"] == 2 * 805                       # ceil(205942 / 256) = 805 steps per epoch
    row = model["rows"]["x"]
    steps, b = 1610, 256
    assert row["one_process_h"] == pytest.approx(steps * b * 0.75 / 3600)
    assert row["one_machine_h"] == pytest.approx(steps * b * 0.75 / (2 * 0.8) / 3600)
    # 4 machines = 8 workers: compute 256 c / (8 * 0.5), exchange 8 workers * 16 bytes * P / 1e8 B/s
    compute = b * 0.75 / (8 * 0.5)
    exchange = 8 * 16 * 1.5e6 / 1e8
    assert row["machines_4_h"] == pytest.approx(steps * (compute + exchange) / 3600)
    assert row["machines_4_exchange_share"] == pytest.approx(exchange / (compute + exchange))
    assert row["best_workers"][1] == pytest.approx((b * 0.5 * 1e8 / (16 * 1e6 * 0.5)) ** 0.5)


def test_markdown_goes_between_the_markers(tmp_path):
    bench = benchmark_script("bench_scale")
    doc = tmp_path / "scale.md"
    doc.write_text(f"# title\n\n{bench.MARKERS[0]}\nold table\n{bench.MARKERS[1]}\n\ntext after\n")
    bench.put_in_doc(doc, "| new | table |\n")
    assert doc.read_text() == f"# title\n\n{bench.MARKERS[0]}\n| new | table |\n{bench.MARKERS[1]}\n\ntext after\n"
    bench.put_in_doc(doc, "| again |\n")                              # the block is replaced, not appended to
    assert doc.read_text().count("|") == 2 and "new" not in doc.read_text()
    (tmp_path / "plain.md").write_text("no markers\n")
    with pytest.raises(ValueError, match="has no <!-- bench_scale:begin -->"):
        bench.put_in_doc(tmp_path / "plain.md", "x")


def test_markdown_of_a_saved_result_is_the_markdown_of_the_run(tmp_path):
    import json
    bench = benchmark_script("bench_scale")
    stages = {"x": {1: stage(0.5, 1_000_000), 2: stage(0.25, 500_000)}}
    tp = {"x": {"one_process": 2.0, "loky_2": 3.2, "efficiency_loky_2": 0.8, "dask_1": 1.5, "dask_2": 1.5,
                "efficiency_dask_2": 0.5}}
    result = {"command": "python benchmarks/bench_scale.py --out o", "quick": True, "load_average": (1.0, 1, 1),
              "load_average_end": (2.0, 2, 2), "stages": stages, "throughput": tp, "throughput_scenes": 8,
              "machines": [4], "model": bench.wall_time_model(stages, tp, 36, [4], bench.GBIT),
              "machine": {"python": "3", "numpy": "2", "cpus": 2, "processor": "x86_64"}}
    text = bench.markdown(result)
    assert "| x | 1 | 1,000,000 | 4 | 2.00 | 2.00 | 0.500 | 100 / 150 |" in text
    assert "| x | 2.00 | 3.20 | 0.80 | 1.50 | 1.50 | 0.50 |" in text
    assert "--quick" in text and "36 epochs per stage = 28,980 steps per stage" in text
    assert all(len(line) <= 110 for line in text.splitlines() if not line.startswith("|"))
    (tmp_path / "r.json").write_text(json.dumps(result))
    assert bench.markdown(bench.load_result(tmp_path / "r.json")) == text
