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
