"""Where the best mode misses: its endpoint error along and across the true direction of travel.

    python benchmarks/lateral_error.py --run RUN --data DATA --out OUT [--split val] [--seed 0]
    python benchmarks/lateral_error.py --run RUN --data DATA --out OUT --logs LOGS [--stride 50]

For every method of ``experiments.evaluate_all`` (GoIRL, its modes snapped to lane routes, the lane
routes, the BCs, constant velocity, nearest neighbour) on one split of a trained run, the best of the six
modes (lowest final displacement, as minFDE6 picks it) is split into

    e     = pred[k*, -1] - gt[-1]                          (2,) endpoint error, agent frame
    u     = unit(gt[-1] - gt[-1 - LAG])                    the true direction at the end of the future
    along = e . u,   across = e . n,   n = u rotated by +90 degrees

(``u`` is the agent's heading, +x in the agent frame, when the truth moves less than ``MIN_MOTION`` m over
the last ``LAG`` steps). ``mean |along|`` says how well a method gets *how far* the agent goes (speed);
``mean |across|`` how well it gets *where sideways* (route choice and path precision). A learned
map-based model that ties a map-geometry rule on ``along`` but not on ``across`` is losing on path
precision, not on speed. ``mean along`` < 0: the best mode falls short (too slow). Every table is given
for all scenes and for the ``real_eval.history_subsets`` (stationary, moving: from the observed history).
Writes ``OUT/lateral_error.json`` and ``OUT/lateral_error.md``; the validation split is the default (this
is a diagnosis to choose by, not a test-split report). ``--logs`` diagnoses the windows of real Argoverse
2 sensor logs instead, cut as ``evaluate-real`` cuts them (a report on real test vehicles, not a split
to choose on).
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from goirl_ref import commands, experiments as ex, model
from goirl_ref.real_eval import history_subsets

LAG = 5                # steps (0.5 s) over which the true direction at the end is taken
MIN_MOTION = 0.5       # m: below it over LAG steps the direction is the agent's heading


def decompose(pred, gt) -> dict:
    """pred (N, K, T, 2), gt (N, T, 2) in the agent frame -> {"along": (N,), "across": (N,), "fde": (N,)}
    of the best mode (lowest final displacement) against the true direction at the end of the future."""
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if pred.ndim != 4 or gt.ndim != 3 or pred.shape[0] != gt.shape[0] or pred.shape[2:] != gt.shape[1:]:
        raise ValueError(f"decompose: pred must be (N, K, T, 2) and gt (N, T, 2), got {pred.shape}, {gt.shape}")
    final = pred[:, :, -1] - gt[:, None, -1]                                      # N, K, 2
    best = np.argmin(np.linalg.norm(final, axis=-1), axis=1)                      # N
    e = final[np.arange(len(best)), best]                                         # N, 2
    step = gt[:, -1] - gt[:, -1 - LAG]                                            # N, 2
    length = np.linalg.norm(step, axis=-1, keepdims=True)
    u = np.where(length >= MIN_MOTION, step / np.maximum(length, 1e-12), np.array([1.0, 0.0]))
    n = np.stack([-u[:, 1], u[:, 0]], axis=-1)
    return {"along": np.sum(e * u, axis=-1), "across": np.sum(e * n, axis=-1), "fde": np.linalg.norm(e, axis=-1)}


def summary(parts: dict) -> dict:
    return {"minFDE6": float(parts["fde"].mean()), "mean |along|": float(np.abs(parts["along"]).mean()),
            "mean |across|": float(np.abs(parts["across"]).mean()), "mean along": float(parts["along"].mean())}


def subset_tables(preds: dict, gt, masks: dict) -> dict:
    """{"all" and each subset with a window: {method: summary}} of the six-mode methods of ``preds``."""
    n = len(gt)
    tables = {}
    for name, mask in {"all": np.ones(n, dtype=bool), **masks}.items():
        if mask.any():
            tables[name] = {m: {"n": int(mask.sum()), **summary(decompose(pred[mask], gt[mask]))}
                            for m, (pred, _) in preds.items() if pred.shape[1] == 6}
    return tables


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a trained run folder (run / demo)")
    parser.add_argument("--data", required=True, help="its generated data folder (its train split fits the "
                        "nearest neighbour)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--split", default="val", choices=("val", "test"), help="split to diagnose (default val)")
    parser.add_argument("--logs", default=None, help="diagnose the windows of these Argoverse 2 sensor logs "
                        "instead of a split")
    parser.add_argument("--stride", type=int, default=50, help="with --logs: a new window every N sweeps "
                        "(evaluate-real's --stride, default 50)")
    parser.add_argument("--seed", type=int, default=0, help="plan-sampling seed")
    args = parser.parse_args(argv)
    t0 = time.time()
    run_dir = Path(args.run)
    config = commands._config_for(run_dir)
    data = commands._splits(args.data, None, config, ("train",) if args.logs else ("train", args.split))
    train, _ = data["train"]
    if args.logs:
        from goirl_ref.scene.av2_sensor import load_sensor_log, log_folders
        windows = [w for folder in log_folders(args.logs) for w in load_sensor_log(folder, 20, 30, args.stride)]
        scenes, scenarios, _ = ex.prepare(windows, config)
        where = f"windows of the sensor logs in {args.logs}"
    else:
        scenes, scenarios = data[args.split]
        where = f"{args.split} split"
    settings = ex.RunSettings(seed=args.seed)
    with threadpool_limits(1):
        _, preds = ex.evaluate_all(run_dir, config, train, scenes, settings, test_scenarios=scenarios)
    gt, _ = model.focal_future(scenes, config.stage2.t_f)
    dt = np.array([s.timestamps[1] - s.timestamps[0] for s in scenarios])
    masks = history_subsets(model.focal_history(scenes), np.stack([s.agent_history_valid[0] for s in scenes]), dt)
    tables = subset_tables(preds, gt, masks)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(command="python benchmarks/lateral_error.py " + " ".join(sys.argv[1:] if argv is None else argv),
                split=args.split if not args.logs else None, logs=args.logs, n_scenes=len(scenes),
                seconds=round(time.time() - t0, 1), lag=LAG, min_motion=MIN_MOTION)
    (out / "lateral_error.json").write_text(json.dumps(dict(meta=meta, tables=tables), indent=1) + "\n")
    columns = ("minFDE6", "mean |along|", "mean |across|", "mean along")
    lines = [f"# Best-mode endpoint error along / across the true direction ({where}, {len(scenes)} scenes)", "",
             f"Made by `{meta['command']}`. along > 0: the best mode ends ahead of the truth."]
    for subset, table in tables.items():
        n = next(iter(table.values()))["n"]
        lines += ["", f"## {subset} ({n} scenes)", "", "| method | " + " | ".join(columns) + " |",
                  "|---" * (len(columns) + 1) + "|"]
        lines += [f"| {name} | " + " | ".join(f"{row[c]:.3f}" for c in columns) + " |" for name, row in table.items()]
    (out / "lateral_error.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
