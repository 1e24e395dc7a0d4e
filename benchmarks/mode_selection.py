"""Which K of the L proposals become the K modes? K-means on the trajectories (the paper's reading) or on
their endpoints (``Stage2Config.predict_cluster_on``), on trained runs, without retraining.

The switch acts at prediction only (training clusters the trajectories either way), so one trained
stage 2 (``full``) per run is scored twice on the same plans: ``predict_cluster_on = "trajectory"`` and
``"endpoint"``. Also printed, from the same predictions: the best of all L proposals (an oracle: how
good the set is before choosing K), and the baselines CV-6 and nearest neighbour on the same scenes.
Choose on the validation split; the test split is reported beside it.

    python benchmarks/mode_selection.py --data DATA --runs RUN_DIR [RUN_DIR ...] --out DIR [--splits val test]
        [--jobs N] [--limit N]

Writes DIR/mode_selection.{json,md}: per run and split, minFDE6 / MR6 / brier-minFDE6 of each rule, and
mean ± sd over the runs (training seeds).
"""
import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from goirl_ref import experiments as ex, model
from goirl_ref.baselines import NearestNeighbour, constant_velocity_multimodal
from goirl_ref.metrics import forecasting_metrics, summarize
from goirl_ref.model import GoIRLConfig
from goirl_ref.scene import provenance

RULES = ("trajectory", "endpoint")
COLUMNS = (("minFDE6", "min_fde"), ("MR6", "miss"), ("brier-minFDE6", "brier_min_fde"))


LABELS = {"trajectory": "GoIRL, K-means on the trajectories (paper)", "endpoint": "GoIRL, K-means on the endpoints"}


def score_run(run_dir, data_dir, split, train=None, limit=None) -> dict:
    """{"n_scenes": N, "rows": {row name: {min_fde, miss, brier_min_fde, ...}}} for one run on one split.
    ``train``: (history, future, valid) of the training split for nearest neighbour, or None."""
    run_dir = Path(run_dir)
    config = GoIRLConfig.from_json((run_dir / "config.json").read_text())
    scenes, _, _ = ex.prepare(ex.load_split_scenarios(data_dir, split, limit=limit), config)
    params1, params2 = ex.load_best(run_dir / "stage1"), ex.load_best(run_dir / "stage2_full")
    memo = ex.Stage1Memo(params1, scenes, config)
    gt, _ = model.focal_future(scenes, config.stage2.t_f)
    seed = json.loads((run_dir / "stage2_full" / "log.json").read_text())["config"]["seed"]   # the run's plan seed
    rows, oracle = {}, []
    for rule in RULES:
        cfg = replace(config, stage2=replace(config.stage2, predict_cluster_on=rule))
        preds, probs = [], []
        for i in range(0, len(scenes), 8):            # the batches and plan seeds of goirl_predict_all
            pred, prob, extras = model.predict_from_stage1(params2, memo.rows(slice(i, i + 8)), ex.data._grids(scenes),
                                                           cfg, np.random.default_rng([seed, i]))
            preds.append(pred)
            probs.append(prob)
            if rule == RULES[0]:
                props = extras["stage2"].proposals
                oracle.append(np.linalg.norm(props[:, :, -1] - gt[i:i + 8, None, -1], axis=-1).min(axis=1))
        rows[LABELS[rule]] = summarize(forecasting_metrics(np.concatenate(preds),
                                                                           np.concatenate(probs), gt, k=6))
    best = np.concatenate(oracle)
    rows["best of the L proposals (oracle)"] = {"min_fde": float(best.mean()), "miss": float((best > 2.0).mean()),
                                                 "brier_min_fde": float("nan")}
    hist = model.focal_history(scenes)
    valid = np.stack([s.agent_history_valid[0] for s in scenes])
    cv_pred, cv_prob = constant_velocity_multimodal(hist, config.stage2.t_f, valid=valid)
    rows["constant velocity (K=6)"] = summarize(forecasting_metrics(cv_pred, cv_prob, gt, k=6))
    if train is not None:                           # as experiments.evaluate_all fits it
        knn = NearestNeighbour().fit(train[0], train[1], valid=train[2])
        nn_pred, nn_prob = knn.predict(hist, config.stage2.t_f, k=6, valid=valid)
        rows["nearest neighbour"] = summarize(forecasting_metrics(nn_pred, nn_prob, gt, k=6))
    return {"n_scenes": len(scenes), "rows": rows}


def _stats(values):
    v = np.asarray(values, dtype=float)
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else None}


def markdown(report) -> str:
    lines = ["# Mode selection: K-means on trajectories or on endpoints", "",
             f"`{report['command']}`; runs {report['runs']}; mean ± sd over the runs (training seeds). "
             "Choose on validation; test reported beside it. The oracle row is the best of all L = 600 "
             "proposals (what a perfect choice of K could keep).", ""]
    for split, table in report["tables"].items():
        lines += [f"## {split} ({report['n_scenes'][split]} scenes)", "",
                  "| method | " + " | ".join(c for c, _ in COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
        for name, cols in table.items():
            cells = []
            for c, _ in COLUMNS:
                s = cols[c]
                if s["mean"] != s["mean"]:             # NaN: not defined for the row
                    cells.append("-")
                else:
                    cells.append(f"{s['mean']:.3f}" + (f" ± {s['std']:.3f}" if s["std"] is not None else ""))
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--runs", nargs="+", required=True, help="finished run folders (one per training seed)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--splits", nargs="+", default=["val", "test"], choices=("val", "test"))
    ap.add_argument("--limit", type=int, default=None, help="scenes per split (default: all)")
    ap.add_argument("--jobs", type=int, default=1, help="(run, split) pairs scored in parallel processes")
    ap.add_argument("--allow-stale", action="store_true")
    args = ap.parse_args(argv)
    provenance.check_data(args.data, allow_stale=args.allow_stale)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    config = GoIRLConfig.from_json((Path(args.runs[0]) / "config.json").read_text())
    with threadpool_limits(1):
        train, _, _ = ex.prepare(ex.load_split_scenarios(args.data, "train"), config)
    train = (model.focal_history(train), model.focal_future(train, config.stage2.t_f)[0],
             np.stack([s.agent_history_valid[0] for s in train]))
    tasks = [(run, split) for run in args.runs for split in args.splits]

    def one(run, split):
        with threadpool_limits(1):
            return score_run(run, args.data, split, train, args.limit)

    if args.jobs > 1:
        from joblib import Parallel, delayed      # installed with scikit-learn
        results = Parallel(n_jobs=args.jobs)(delayed(one)(run, split) for run, split in tasks)
    else:
        results = [one(run, split) for run, split in tasks]
    per_run, n_scenes = {run: {} for run in args.runs}, {}
    for (run, split), result in zip(tasks, results):
        per_run[run][split] = result["rows"]
        n_scenes[split] = result["n_scenes"]
    tables = {split: {name: {c: _stats([per_run[r][split][name][k] for r in args.runs]) for c, k in COLUMNS}
                      for name in per_run[args.runs[0]][split]} for split in args.splits}
    report = dict(command="python benchmarks/mode_selection.py " + " ".join(sys.argv[1:] if argv is None else argv),
                  runs=args.runs, n_scenes=n_scenes, tables=tables, per_run=per_run,
                  seconds=round(time.time() - t0, 1), load_end=[round(x, 2) for x in os.getloadavg()])
    (out / "mode_selection.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "mode_selection.md").write_text(markdown(report))
    print((out / "mode_selection.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
