"""Evaluation on real traffic: a trained run folder scored on Argoverse 2 sensor-log windows.

No new maths: the main table's metrics (``metrics.forecasting_metrics``, Argoverse definitions: minADE6,
minFDE6, MR6 at 2 m, brier-minFDE6, Brier6, minFDE1) of the methods ``experiments.evaluate_all``
scores (GoIRL from ``<run>/stage1`` + ``<run>/stage2_<ablation>/best.npz``, BC from ``<run>/bc``,
nearest neighbour fit on the run's training split, CV-6 and CV-1), on the windows that
``scene.av2_sensor.load_sensor_log`` cuts from real logs. Windows of one log overlap (stride < window
length) and share agents, so they are correlated: the number of windows overstates the evidence.

    python -m goirl_ref evaluate-real --run RUN_DIR --logs IN_DIR --out OUT [--data DATA] [--stride 10]
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from goirl_ref import experiments as ex
from goirl_ref.metrics import forecasting_metrics, metric_table, summarize
from goirl_ref.model import GoIRLConfig
from goirl_ref.scene.av2_sensor import load_sensor_log, log_folders

MOVING_DISTANCE = 5.0      # metres between the present and the last future position: a "moving" focal agent


def _subset_rows(preds: dict, gt: np.ndarray, index: np.ndarray) -> dict:
    return {name: {f"k{k}": summarize(forecasting_metrics(pred[index], prob[index], gt[index], k=k)) for k in (6, 1)}
            for name, (pred, prob) in preds.items()}


def evaluate_real(run_dir, logs_dir, out_dir, data_dir=None, n_observed=20, n_future=30, stride=10, seed=0,
                  progress=True, command="") -> dict:
    """Score a trained run on real sensor-log windows; write ``results.json`` and ``results.md`` to ``out_dir``.

    Inputs: ``run_dir`` a run folder (``config.json``, ``stage1/``, ``stage2_*/``, ``bc/``);
    ``logs_dir`` one sensor log or a folder of them; ``data_dir`` the run's generated data (its
    ``train/`` split fits the nearest neighbour; default ``<run>/data`` as ``demo`` writes it).
    Returns the result dict: meta (window counts per log, kept / skipped), metrics on all windows and
    on the windows whose focal agent moves more than ``MOVING_DISTANCE`` m.
    """
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    if not (run_dir / "config.json").is_file():
        raise ValueError(f"{run_dir}: not a run folder (no config.json; train one with `python -m goirl_ref demo` "
                         f"or `run`)")
    data_dir = Path(data_dir) if data_dir is not None else run_dir / "data"
    if not (data_dir / "train").is_dir():
        raise ValueError(f"{data_dir}: no train/ split to fit the nearest neighbour on (pass --data)")
    config = GoIRLConfig.from_json((run_dir / "config.json").read_text())
    settings = ex.RunSettings(seed=seed)
    t0 = time.time()
    windows, per_log = [], {}
    for folder in log_folders(logs_dir):
        scenarios = load_sensor_log(folder, n_observed, n_future, stride)
        per_log[folder.name] = len(scenarios)
        windows += scenarios
    scenes, kept, skipped = ex.prepare(windows, config)
    if not scenes:
        raise ValueError(f"{logs_dir}: no usable window (skipped: {skipped})")
    train, _, _ = ex.prepare(ex.load_split_scenarios(data_dir, "train"), config)
    rows, preds = ex.evaluate_all(run_dir, config, train, scenes, settings, progress=progress)
    gt, _ = ex.model.focal_future(scenes, config.stage2.t_f)
    moving = np.flatnonzero(np.linalg.norm(gt[:, -1], axis=1) > MOVING_DISTANCE)
    meta = {"command": command, "run": str(run_dir), "logs": str(logs_dir), "windows_per_log": per_log,
            "n_windows": len(windows), "n_evaluated": len(scenes), "skipped": skipped, "n_moving": int(len(moving)),
            "moving_distance_m": MOVING_DISTANCE, "n_observed": n_observed, "n_future": n_future, "stride": stride,
            "n_train": len(train), "seed": seed, "seconds": round(time.time() - t0, 1)}
    result = {"meta": meta, "metrics": rows, "metrics_moving": _subset_rows(preds, gt, moving) if len(moving) else {}}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "results.json").write_text(json.dumps(result, indent=1))
    (out_dir / "results.md").write_text(results_markdown(result))
    return result


def results_markdown(result: dict) -> str:
    """The markdown report of ``evaluate_real``'s result dict."""
    m = result["meta"]
    logs = ", ".join(f"{k[:8]}: {v}" for k, v in m["windows_per_log"].items())
    length = m["n_observed"] + m["n_future"]
    overlap = (f"consecutive windows of one log share {length - m['stride']} of their {length} steps and their agents;"
               if m["stride"] < length else "windows of one log share their agents (not their time steps) and")
    md = ["# goirl-ref on real traffic (Argoverse 2 sensor logs)", "", f"Command: `{m['command']}`", "",
          f"Run: `{m['run']}` (nearest neighbour fit on its {m['n_train']} training scenes); logs: `{m['logs']}`.", "",
          f"Windows: {m['n_windows']} ({logs}; {m['n_observed']} observed + {m['n_future']} future steps at 10 Hz, "
          f"a new window every {m['stride']} sweeps), of which {m['n_evaluated']} are evaluated"
          + (f" (skipped: {m['skipped']})" if m["skipped"] else "") + ".",
          "", ("**Overlapping windows are correlated**: " if m["stride"] < length else "**The windows are correlated**: ")
          + overlap + " every focal track is the focal agent of "
          "several windows, so the effective sample size is far smaller than the number of windows "
          "(two logs of ~15.5 s).", "",
          "## All windows", "", metric_table(result["metrics"])]
    if result.get("metrics_moving"):
        md += [f"## Moving focal agent (more than {m['moving_distance_m']:g} m from the present to the last "
               f"future step: {m['n_moving']} of {m['n_evaluated']} windows)", "",
               metric_table(result["metrics_moving"])]
    return "\n".join(md)
