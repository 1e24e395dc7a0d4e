"""evaluate-real: the report says how many windows and that they are correlated; subsets come from the
history; bad run folders are named."""
from dataclasses import replace
import json
from pathlib import Path
import re

import numpy as np
import pytest

from goirl_ref import commands, experiments as ex, model, real_eval, viz
from goirl_ref.metrics import load_per_scene
from goirl_ref.scene.synthetic.dataset import generate_dataset
from helpers import TINY_RUN_CONFIG
from goirl_ref.real_eval import (MOVING_SPEED, PRESENT_SPEED_STEPS, STATIONARY_DISTANCE, evaluate_real,
                                 history_subsets, results_markdown)

ROW = {"k6": {"min_ade": 1.0, "min_fde": 2.0, "miss": 0.5, "brier_min_fde": 2.5, "brier": 0.5},
       "k1": {"min_ade": 3.0, "min_fde": 4.0, "miss": 1.0, "brier_min_fde": 4.0, "brier": 0.0}}
DIFF = {"min_fde6": {"mean": -0.5, "low": -0.9, "high": -0.1}, "mr6": {"mean": 0.0, "low": -0.2, "high": 0.1},
        "brier_min_fde6": {"mean": -0.25, "low": -0.5, "high": 0.05}}


def _track(speeds, dt=0.1):
    """(T, 2) positions along +x of a car with these per-step speeds (m/s), starting at x = 0."""
    return np.stack([np.concatenate([[0.0], np.cumsum(np.asarray(speeds) * dt)]), np.zeros(len(speeds) + 1)], -1)


def test_history_subsets_classify_by_the_history_not_the_future():
    rng = np.random.default_rng(0)
    parked = _track(np.zeros(49)) + rng.normal(0.0, 0.03, (50, 2))          # 3 cm tracker jitter
    starting = _track(np.r_[np.zeros(19), np.linspace(0.5, 6.0, 30)])        # at rest for 2 s, then drives off
    braking = _track(np.r_[np.full(19, 8.0), np.linspace(7.0, 0.0, 10), np.zeros(20)])   # 8 m/s, stops in 3.5 m
    slow = _track(np.full(49, 1.0))                                          # 1 m/s: neither subset
    tracks = np.stack([parked, starting, braking, slow])                     # N, 50, 2: 20 observed + 30 future
    hist, future = tracks[:, :20] - tracks[:, 19:20], tracks[:, 20:] - tracks[:, 19:20]
    masks = history_subsets(hist, np.ones((4, 20), bool), 0.1)
    np.testing.assert_array_equal(masks["stationary"], [True, True, False, False])
    np.testing.assert_array_equal(masks["moving"], [False, False, True, False])
    # a rule on the future (> 5 m from the present to the last future step) calls the car starting from
    # rest "moving" and drops the braking car
    np.testing.assert_allclose(np.linalg.norm(future[:, -1], axis=1)[1:3], [9.75, 3.5], rtol=1e-12)
    np.testing.assert_array_equal(np.linalg.norm(future[:, -1], axis=1) > 5.0, [False, True, False, False])
    # the thresholds: present speed from the last PRESENT_SPEED_STEPS steps, displacement from the first step
    edge = _track(np.r_[np.zeros(19 - PRESENT_SPEED_STEPS), np.full(PRESENT_SPEED_STEPS, MOVING_SPEED)])
    creep = _track(np.full(19, 0.99 * STATIONARY_DISTANCE / 1.9))            # 0.99 m in 1.9 s, 0.52 m/s
    masks = history_subsets(np.stack([edge, creep]), np.ones((2, 20), bool), np.array([0.1, 0.1]))
    np.testing.assert_array_equal(masks["moving"], [True, False])
    np.testing.assert_array_equal(masks["stationary"], [False, False])       # creep: speed above 0.5 m/s
    # an unobserved step at present - PRESENT_SPEED_STEPS: in neither subset
    valid = np.ones((1, 20), bool)
    valid[0, -1 - PRESENT_SPEED_STEPS] = False
    assert not any(m[0] for m in history_subsets(braking[None, :20], valid, 0.1).values())


@pytest.mark.parametrize("hist, valid, dt, msg", [
    (np.zeros((2, 20, 3)), np.ones((2, 20), bool), 0.1, "must be"),
    (np.zeros((2, 4, 2)), np.ones((2, 4), bool), 0.1, "more than"),
    (np.full((2, 20, 2), np.nan), np.ones((2, 20), bool), 0.1, "NaN"),
    (np.zeros((2, 20, 2)), np.ones((2, 20), bool), 0.0, "dt"),
])
def test_history_subsets_bad_input(hist, valid, dt, msg):
    with pytest.raises(ValueError, match=msg):
        history_subsets(hist, valid, dt)


def test_results_markdown_states_counts_correlation_subsets_and_logs():
    meta = {"command": "python -m goirl_ref evaluate-real", "run": "r", "logs": "l", "n_train": 96,
            "windows_per_log": {"3bffdcff-c3a7": 678, "adcf7d18-0510": 308}, "n_windows": 986, "n_evaluated": 980,
            "skipped": {"focal off the grid": 6}, "n_observed": 20, "n_future": 30, "stride": 10, "n_vehicles": 61,
            "subset_rules": {"stationary": "rule s", "moving": "rule m"},
            "n_subset": {"stationary": 500, "moving": 230}}
    report = {"n": 230, "n_vehicles": 20, "index": [], "metrics": {"GoIRL": ROW, "CV-1": ROW},
              "differences": {"CV-1": DIFF}}
    md = results_markdown({"meta": meta, "metrics": {"GoIRL": ROW, "CV-1": ROW}, "differences": {"CV-1": DIFF},
                           "subsets": {"moving": report}, "per_log": {"3bffdcff-c3a7": {**report, "n": 678}}})
    assert "Windows: 986 (3bffdcff: 678, adcf7d18: 308;" in md and "980 are evaluated" in md and "61 focal" in md
    assert "**Overlapping windows are correlated**: consecutive windows of one log share 40 of their 50 steps" in md
    assert "stationary: rule s (500 of 980 windows); moving: rule m (230 of 980 windows)" in md
    assert "### moving (230 windows, 20 vehicles)" in md and "### log 3bffdcff-c3a7 (678 windows" in md
    assert md.count("| CV-1 | 1.000 | 2.000 | 0.500 | 2.500 | 0.500 | 4.000 |") == 3
    assert md.count("| CV-1 | -0.500 [-0.900, -0.100] | +0.000 [-0.200, +0.100] | -0.250 [-0.500, +0.050] |") == 3
    assert "over the 61 vehicles" in md and "over the 20 vehicles" in md
    assert md.index("## All windows") < md.index("## Subsets") < md.index("## Per log")
    md = results_markdown({"meta": {**meta, "stride": 50}, "metrics": {"CV-1": ROW}})
    assert "windows of one log share their agents (not their time steps)" in md and "### moving" not in md


def test_evaluate_real_names_a_folder_that_is_not_a_run(tmp_path):
    with pytest.raises(ValueError, match="not a run folder"):
        evaluate_real(tmp_path, tmp_path, tmp_path / "out")
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(ValueError, match="no train/ split"):
        evaluate_real(tmp_path, tmp_path, tmp_path / "out")


def test_evaluate_real_end_to_end_on_windows_named_like_sensor_logs(tmp_path, monkeypatch):
    """A tiny run scored on six generated scenes renamed ``<log>_<start>_<track>``: two logs, four vehicles."""
    data = tmp_path / "data"
    generate_dataset(data, n_train=8, n_val=4, n_test=6, seed=5, progress=False, report=False)
    settings = ex.RunSettings(stage1_steps=2, stage2_steps=2, bc_steps=2, batch_size=2, validate_every=2,
                              n_val=2, n_barricade=2, ablations=("full",))
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(TINY_RUN_CONFIG.to_json())
    commands.dataset_run(run, settings, data_dir=data)                   # resumes the hand-written config
    names = ["logA_000_t1", "logA_010_t1", "logA_010_t2", "logB_000_t3", "logB_010_t3", "logB_020_t4"]
    windows = [replace(s, scenario_id=n) for s, n in zip(ex.load_split_scenarios(data, "test"), names)]
    fake = {"logA": windows[:3], "logB": windows[3:]}
    monkeypatch.setattr(real_eval, "log_folders", lambda logs: [Path("logA"), Path("logB")])
    monkeypatch.setattr(real_eval, "load_sensor_log", lambda folder, *args: fake[folder.name])
    titles = []
    plot = viz.plot_prediction_scene
    monkeypatch.setattr(viz, "plot_prediction_scene", lambda *a, **kw: titles.append(plot(*a, **kw).get_title()))
    result = evaluate_real(run, tmp_path, tmp_path / "out", data_dir=data, progress=False)
    ids, per_scene = load_per_scene(tmp_path / "out" / "per_scene.npz")
    n = result["meta"]["n_evaluated"]
    assert ids == [i for i in names if i in ids] and len(ids) == n > 0
    vehicles = {i.split("_")[0] + "_" + i.split("_")[2] for i in ids}
    assert result["meta"]["n_vehicles"] == len(vehicles)
    assert result["differences"][ex.BC_NAMES["bc"]]["min_fde6"]["n_clusters"] == len(vehicles)
    assert json.loads((tmp_path / "out" / "results.json").read_text()) == result
    scenes, kept, _ = ex.prepare(windows, TINY_RUN_CONFIG)
    masks = history_subsets(model.focal_history(scenes), np.stack([s.agent_history_valid[0] for s in scenes]), 0.1)
    assert result["meta"]["n_subset"] == {k: int(v.sum()) for k, v in masks.items()}
    reports = {**result["subsets"], **result["per_log"]}
    assert set(result["subsets"]) == {k for k, v in masks.items() if v.any()}
    assert {k: r["n"] for k, r in result["per_log"].items()} == {
        log: sum(i.startswith(log) for i in ids) for log in ("logA", "logB") if any(i.startswith(log) for i in ids)}
    for name, report in reports.items():                       # each subset's table is its windows' mean
        for method, values in per_scene.items():
            assert np.mean(values["min_fde6"][report["index"]]) == pytest.approx(
                report["metrics"][method]["k6"]["min_fde"], rel=1e-12), (name, method)
    md = (tmp_path / "out" / "results.md").read_text()
    assert "## All windows" in md and "## Per log" in md and "### log logA" in md
    assert f"paired bootstrap over the {len(vehicles)} vehicles" in md
    assert (tmp_path / "out" / "figures" / "predictions.png").stat().st_size > 1000
    methods = [m for m in ex.FIGURE_METHODS if m in per_scene]
    assert len(titles) == len(methods) * min(4, n) and methods[0] == "GoIRL"
    # a title: the method (wrapped at 40 characters), the log, the sweep and track, the manoeuvre
    assert [" ".join(t.split("\n")[:-3]) for t in titles[::min(4, n)]] == methods
    assert all(t.split("\n")[-3] in ("Argoverse 2 log logA", "Argoverse 2 log logB") for t in titles)
    assert all(re.fullmatch(r"sweep 0[012]0, track t[1-4]", t.split("\n")[-2]) for t in titles)
