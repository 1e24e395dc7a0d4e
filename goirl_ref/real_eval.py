"""Evaluation on real traffic: a trained run folder scored on Argoverse 2 sensor-log windows.

No new maths: the main table's metrics (``metrics.forecasting_metrics``, Argoverse definitions: minADE6,
minFDE6, MR6 at 2 m, brier-minFDE6, Brier6, minFDE1) of the methods ``experiments.evaluate_all``
scores (GoIRL from ``<run>/stage1`` + ``<run>/stage2_<ablation>/best.npz``, the two BCs named as in
``experiments.BC_NAMES`` from ``<run>/bc`` and ``<run>/bc_grid``, nearest neighbour and the CV-6 grid
fit on the run's training split, lane routes on each window's map, CV-6 and CV-1), on the windows that
``scene.av2_sensor.load_sensor_log`` cuts from real logs. Windows of one log overlap (stride < window
length) and share agents, so they are correlated: the number of windows overstates the evidence. The
"GoIRL - method" intervals therefore resample vehicles (``metrics.cluster_of``: log + track), not windows.

The report covers all windows, then subsets defined from the observed history only (a subset defined by
the future would move a car that starts from rest into "moving" and a car that brakes out of it), then
each log on its own.

    python -m goirl_ref evaluate-real --run RUN_DIR --logs IN_DIR --out OUT [--data DATA] [--stride 10]
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from goirl_ref import experiments as ex, model, viz
from goirl_ref.metrics import (cluster_of, difference_table, forecasting_metrics, metric_table, save_per_scene,
                               summarize)
from goirl_ref.model import GoIRLConfig
from goirl_ref.scene.av2_sensor import load_sensor_log, log_folders

# Subsets of the windows by the focal agent's observed history (metres, m/s). The present speed is the
# displacement over the last PRESENT_SPEED_STEPS steps divided by their duration: 0.5 s at 10 Hz averages
# out the jitter of tracked positions, which alone reaches ~0.5 m/s on one 0.1 s step (the 99th percentile
# for parked focal cars of the two Argoverse 2 sensor logs of the tests). On those logs the present speeds
# of the 986 windows cluster below 0.5 m/s (704) and above 2 m/s (228), with 54 in between.
PRESENT_SPEED_STEPS = 5
STATIONARY_DISTANCE = 1.0  # history displacement (first -> present) below it, and ...
STATIONARY_SPEED = 0.5     # ... present speed below it: parked or waiting
MOVING_SPEED = 2.0         # present speed at or above it (7 km/h, faster than walking): "moving"
SUBSET_RULES = {
    "stationary": f"history displacement < {STATIONARY_DISTANCE:g} m and present speed < {STATIONARY_SPEED:g} m/s",
    "moving": f"present speed >= {MOVING_SPEED:g} m/s",
}


def history_subsets(hist, valid, dt) -> dict:
    """Boolean masks ``{"stationary": (N,), "moving": (N,)}`` of the windows, from the observed history only.

    ``displacement = || x_present - x_first ||`` (first observed step), ``speed = || x_present -
    x_{present - PRESENT_SPEED_STEPS} || / (PRESENT_SPEED_STEPS dt)``; the rules are ``SUBSET_RULES``.
    A window whose present step or step ``present - PRESENT_SPEED_STEPS`` is unobserved is in neither.
    So is a window with a present speed in [0.5, 2) m/s, or below 0.5 m/s after a displacement of 1 m or more.

    Inputs: hist (N, T_obs, 2) focal history (metres, any frame), valid (N, T_obs) bool, dt (N,) or scalar
    seconds per step. Returns: dict of (N,) bool.
    """
    hist, valid = np.asarray(hist, dtype=np.float64), np.asarray(valid, dtype=bool)
    n, t_obs = valid.shape if valid.ndim == 2 else (0, 0)
    if hist.shape != (n, t_obs, 2) or n == 0:
        raise ValueError(f"history_subsets: hist must be (N, T_obs, 2) and valid (N, T_obs), got {hist.shape}, "
                         f"{valid.shape}")
    if t_obs <= PRESENT_SPEED_STEPS:
        raise ValueError(f"history_subsets: need more than {PRESENT_SPEED_STEPS} history steps, got {t_obs}")
    dt = np.broadcast_to(np.asarray(dt, dtype=np.float64), (n,))
    if not (np.all(np.isfinite(hist[valid])) and np.all(np.isfinite(dt)) and np.all(dt > 0)):
        raise ValueError("history_subsets: hist holds NaN / inf at observed steps or dt is not positive")
    present, before = hist[:, -1], hist[:, -1 - PRESENT_SPEED_STEPS]
    known = valid[:, -1] & valid[:, -1 - PRESENT_SPEED_STEPS]
    first = hist[np.arange(n), np.argmax(valid, axis=1)]                                  # first observed step
    speed = np.linalg.norm(present - before, axis=1) / (PRESENT_SPEED_STEPS * dt)
    displacement = np.linalg.norm(present - first, axis=1)
    return {"stationary": known & (displacement < STATIONARY_DISTANCE) & (speed < STATIONARY_SPEED),
            "moving": known & (speed >= MOVING_SPEED)}


def _subset_report(preds: dict, gt: np.ndarray, ids: list, per_scene: dict, index: np.ndarray) -> dict:
    """Metrics and "GoIRL - method" bootstrap over vehicles of the windows ``index``: {n, n_vehicles, index,
    metrics, differences}."""
    rows = {name: {f"k{k}": summarize(forecasting_metrics(pred[index], prob[index], gt[index], k=k)) for k in (6, 1)}
            for name, (pred, prob) in preds.items()}
    sub_ids = [ids[i] for i in index]
    differences = ex.bootstrap_differences({m: {k: v[index] for k, v in values.items()}
                                            for m, values in per_scene.items()}, sub_ids)
    return {"n": int(len(index)), "n_vehicles": len({cluster_of(i) for i in sub_ids}), "index": index.tolist(),
            "metrics": rows, "differences": differences}


def evaluate_real(run_dir, logs_dir, out_dir, data_dir=None, n_observed=20, n_future=30, stride=10, seed=0,
                  progress=True, command="") -> dict:
    """Score a trained run on real sensor-log windows; write ``results.json``, ``results.md`` and
    ``figures/predictions.png`` (``viz.write_figures``: windows of each manoeuvre, titled by log, sweep and
    track) to ``out_dir``.

    Inputs: ``run_dir`` a run folder (``config.json``, ``stage1/``, ``stage2_*/``, ``bc/``, ``bc_grid/``);
    ``logs_dir`` one sensor log or a folder of them; ``data_dir`` the run's generated data (its
    ``train/`` split fits the nearest neighbour; default ``<run>/data`` as ``demo`` writes it).
    Returns the result dict: meta (window counts per log, kept / skipped, subset rules), and for all
    windows (``metrics``, ``differences``), each ``history_subsets`` subset (``subsets``) and each log
    (``per_log``) the metric rows and the "GoIRL - method" paired bootstrap over vehicles; ``subsets`` and
    ``per_log`` entries also hold ``index`` (into ``per_scene.npz``, written beside results.json).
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
    windows, per_log, log_of = [], {}, {}
    for folder in log_folders(logs_dir):
        scenarios = load_sensor_log(folder, n_observed, n_future, stride)
        per_log[folder.name] = len(scenarios)
        log_of.update({s.scenario_id: folder.name for s in scenarios})
        windows += scenarios
    scenes, kept, skipped = ex.prepare(windows, config)
    if not scenes:
        raise ValueError(f"{logs_dir}: no usable window (skipped: {skipped})")
    train, _, _ = ex.prepare(ex.load_split_scenarios(data_dir, "train"), config)
    rows, preds = ex.evaluate_all(run_dir, config, train, scenes, settings, progress=progress, test_scenarios=kept)
    rows, ids, per_scene = ex.split_per_scene(rows)
    gt, _ = model.focal_future(scenes, config.stage2.t_f)
    dt = np.array([s.timestamps[1] - s.timestamps[0] for s in kept])
    masks = history_subsets(model.focal_history(scenes), np.stack([s.agent_history_valid[0] for s in scenes]), dt)
    logs = np.array([log_of[i] for i in ids])
    differences = ex.bootstrap_differences(per_scene, ids)
    subsets = {name: _subset_report(preds, gt, ids, per_scene, np.flatnonzero(mask)) for name, mask in masks.items()
               if mask.any()}
    by_log = {log: _subset_report(preds, gt, ids, per_scene, np.flatnonzero(logs == log)) for log in per_log
              if np.any(logs == log)}
    meta = {"command": command, "run": str(run_dir), "logs": str(logs_dir), "windows_per_log": per_log,
            "n_windows": len(windows), "n_evaluated": len(scenes), "skipped": skipped,
            "n_vehicles": len({cluster_of(i) for i in ids}), "subset_rules": SUBSET_RULES,
            "n_subset": {name: int(mask.sum()) for name, mask in masks.items()},
            "n_observed": n_observed, "n_future": n_future, "stride": stride,
            "n_train": len(train), "seed": seed, "seconds": round(time.time() - t0, 1)}
    result = {"meta": meta, "metrics": rows, "differences": differences, "subsets": subsets, "per_log": by_log}
    out_dir.mkdir(parents=True, exist_ok=True)
    save_per_scene(out_dir / "per_scene.npz", ids, per_scene)
    (out_dir / "results.json").write_text(json.dumps(result, indent=1))
    (out_dir / "results.md").write_text(results_markdown(result))
    viz.write_figures(out_dir, scenes, preds, None, methods=ex.FIGURE_METHODS)
    return result


def _differences_lines(differences: dict, n: int, n_vehicles: int) -> list:
    """Markdown lines: the ``difference_table`` of ``n`` windows and what its bootstrap resampled ([] if none)."""
    if not differences:
        return []
    return [difference_table(differences), f"Mean per-window difference over {n} windows and its 95 % interval: "
            f"paired bootstrap over the {n_vehicles} vehicles (all windows of a drawn vehicle; "
            f"{ex.BOOTSTRAP_RESAMPLES} resamples). Negative: GoIRL's error is lower.", ""]


def results_markdown(result: dict) -> str:
    """The markdown report of ``evaluate_real``'s result dict: all windows, the history subsets, each log."""
    m = result["meta"]
    logs = ", ".join(f"{k[:8]}: {v}" for k, v in m["windows_per_log"].items())
    length = m["n_observed"] + m["n_future"]
    overlap = (f"consecutive windows of one log share {length - m['stride']} of their {length} steps and their agents;"
               if m["stride"] < length else "windows of one log share their agents (not their time steps) and")
    md = ["# goirl-ref on real traffic (Argoverse 2 sensor logs)", "", f"Command: `{m['command']}`", "",
          f"Run: `{m['run']}` (nearest neighbour fit on its {m['n_train']} training scenes); logs: `{m['logs']}`.", "",
          f"Windows: {m['n_windows']} ({logs}; {m['n_observed']} observed + {m['n_future']} future steps at 10 Hz, "
          f"a new window every {m['stride']} sweeps), of which {m['n_evaluated']} are evaluated"
          + (f" (skipped: {m['skipped']})" if m["skipped"] else "") + f", of {m['n_vehicles']} focal vehicles.",
          "", ("**Overlapping windows are correlated**: " if m["stride"] < length else "**The windows are correlated**: ")
          + overlap + " every focal track is the focal agent of "
          "several windows, so the effective sample size is far smaller than the number of windows; the "
          "intervals below resample vehicles.", "",
          "## All windows", "", metric_table(result["metrics"]),
          *_differences_lines(result.get("differences", {}), m["n_evaluated"], m["n_vehicles"])]
    if m.get("subset_rules"):
        md += ["## Subsets by the observed history", "",
               f"Present speed: the displacement over the last {PRESENT_SPEED_STEPS} history steps divided by "
               "their duration. "
               + "; ".join(f"{name}: {rule} ({m['n_subset'].get(name, 0)} of {m['n_evaluated']} windows)"
                           for name, rule in m["subset_rules"].items()) + ".", ""]
    for name, report in result.get("subsets", {}).items():
        md += [f"### {name} ({report['n']} windows, {report['n_vehicles']} vehicles)", "",
               metric_table(report["metrics"]),
               *_differences_lines(report["differences"], report["n"], report["n_vehicles"])]
    if result.get("per_log"):
        md += ["## Per log", ""]
    for log, report in result.get("per_log", {}).items():
        md += [f"### log {log} ({report['n']} windows, {report['n_vehicles']} vehicles)", "",
               metric_table(report["metrics"]), *_differences_lines(report["differences"], report["n"],
                                                                    report["n_vehicles"])]
    return "\n".join(md)
