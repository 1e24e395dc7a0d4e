"""benchmarks/mode_selection.py on a tiny finished run: the paper's rule reproduces the run's own test
metrics, the endpoint rule is scored on the same plans, and the tables aggregate over runs."""
import json

import numpy as np
import pytest

from goirl_ref import commands, experiments as ex
from goirl_ref.scene.synthetic.dataset import generate_dataset
from helpers import TINY_RUN_CONFIG, benchmark_script

TINY = TINY_RUN_CONFIG


def _script():
    return benchmark_script("mode_selection")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    data = tmp_path_factory.mktemp("data")
    generate_dataset(data, n_train=8, n_val=4, n_test=6, seed=5, progress=False, report=False)
    run = tmp_path_factory.mktemp("run")
    (run / "config.json").write_text(TINY.to_json())
    settings = ex.RunSettings(stage1_steps=2, stage2_steps=2, bc_steps=1, batch_size=2, validate_every=2, n_val=2,
                              n_barricade=2, ablations=("full",), seed=1)
    commands.dataset_run(run, settings, data_dir=data)
    return data, run


def test_paper_rule_reproduces_the_runs_test_metrics(tiny_run):
    ms = _script()
    data, run = tiny_run
    result = ms.score_run(run, data, "test")
    rows = result["rows"]
    own = json.loads((run / "results" / "results.json").read_text())["metrics"]
    for key in ("min_fde", "miss", "brier_min_fde"):
        assert rows[ms.LABELS["trajectory"]][key] == pytest.approx(own["GoIRL"]["k6"][key], rel=1e-12)
        assert rows["constant velocity (K=6)"][key] == pytest.approx(
            own["constant velocity (K=6: speed x yaw rate)"]["k6"][key], rel=1e-12)
    ends = rows[ms.LABELS["endpoint"]]
    assert np.isfinite(ends["min_fde"]) and ends != rows[ms.LABELS["trajectory"]]
    oracle = rows["best of the L proposals (oracle)"]
    assert 0 <= oracle["min_fde"] and 0 <= oracle["miss"] <= 1 and result["n_scenes"] == 6


def test_main_writes_mean_and_sd_over_runs(tiny_run, tmp_path):
    ms = _script()
    data, run = tiny_run
    assert ms.main(["--data", str(data), "--runs", str(run), str(run), "--out", str(tmp_path), "--splits", "val"]) == 0
    report = json.loads((tmp_path / "mode_selection.json").read_text())
    row = report["tables"]["val"][ms.LABELS["trajectory"]]["minFDE6"]
    assert row["std"] == 0.0                                   # the same run twice: no spread
    assert row["mean"] == pytest.approx(report["per_run"][str(run)]["val"][ms.LABELS["trajectory"]]["min_fde"])
    assert "| GoIRL, K-means on the endpoints |" in (tmp_path / "mode_selection.md").read_text()
