"""Choosing the miniature's stage-2 levers on the validation split: does GoIRL follow its plans?

Trains stage 2 once per variant of ``model.ABLATIONS`` on one frozen stage 1 (same data, same
initialisation seed, same steps) and reports, on validation scenes only, minFDE6 / MR6 /
brier-minFDE6, the spread of the six modes (``metrics.mode_spread``) and the plan-faithfulness
diagnostic (``model.demonstration_fde``: the decoded demonstration plan's FDE), and minFDE6 on the
validation scenes whose focal car moves by its observed history (``real_eval.history_subsets``, the
rule of the real-log tables), next to constant velocity (K = 6) and nearest neighbour on the same
scenes. The test split is never read.

    python benchmarks/plan_following.py --data data/synthetic --stage1 runs/dataset --out runs/levers

``--stage1`` is a run folder holding ``stage1/best.npz`` (e.g. from ``python -m goirl_ref train --stage 1``).
Resumable (each variant's stage-2 folder resumes or is reused). Writes ``<out>/plan_following.json`` and
``.md`` (docs/studies.md, "The decoder levers").

    python benchmarks/plan_following.py --combine OUT_1 OUT_2 OUT_3 --out DIR [--doc docs/studies.md]

reads the ``plan_following.json`` of several such folders (one per training seed: each its own stage 1 and
stage-2 seed), writes ``DIR/plan_following_seeds.{md,json}`` (mean +- sd over the folders of every variant
they all hold, and per variant the seeds in which it beats ``GoIRL (full)`` on validation brier-minFDE6)
and, with ``--doc``, the same table between the ``<!-- bench:levers-seeds -->`` markers of that file
(``--block NAME``: the ``<!-- bench:NAME -->`` markers).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from goirl_ref import experiments as ex, model  # noqa: E402
from goirl_ref.baselines import NearestNeighbour, constant_velocity_multimodal  # noqa: E402
from goirl_ref.baselines import DT  # noqa: E402
from goirl_ref.metrics import forecasting_metrics, mode_spread, summarize  # noqa: E402
from goirl_ref.real_eval import history_subsets  # noqa: E402
from bench_common import write_doc_block  # noqa: E402

VARIANTS = ("full", "paper", "no_plan_anchor")


def _row(pred, prob, gt, moving):
    """Validation metrics of one method; ``moving`` (N,) bool: the scenes of the moving column."""
    s = summarize(forecasting_metrics(pred, prob, gt, k=6))
    m = summarize(forecasting_metrics(pred[moving], prob[moving], gt[moving], k=6))
    return {"min_fde6": s["min_fde"], "mr6": s["miss"], "brier_min_fde6": s["brier_min_fde"],
            "min_ade6": s["min_ade"], "spread6": float(mode_spread(pred, prob).mean()),
            "min_fde6_moving": m["min_fde"]}


# the study's run sizes (300 stage-2 steps, validation every 50; docs/studies.md), pinned so the study
# keeps its meaning whatever `run`'s defaults are
STUDY_SETTINGS = ex.STUDY_SETTINGS


COLUMNS = (("min_fde6", "minFDE6"), ("mr6", "MR6"), ("brier_min_fde6", "brier-minFDE6"), ("spread6", "spread6"),
           ("demo_fde", "demo FDE"), ("min_fde6_moving", "minFDE6 moving"))


def combine(reports: list, names: list) -> tuple:
    """``plan_following.json`` dicts of several seeds -> (json dict, markdown): per row that every report
    holds, mean and sample sd over the reports of each column, and for GoIRL variants the seeds whose
    brier-minFDE6 is below that seed's ``GoIRL (full)``."""
    if len(reports) < 2:
        raise ValueError(f"plan_following --combine: need at least two folders, got {len(reports)}")
    rows = [name for name in reports[0]["rows"] if all(name in r["rows"] for r in reports)]
    out = {"folders": names, "rows": {}}
    lines = ["| method (validation split) | " + " | ".join(label for _, label in COLUMNS)
             + " | seeds better than full (brier-minFDE6) |", "|---" * (len(COLUMNS) + 2) + "|"]
    for name in rows:
        stats, cells = {}, []
        for key, _ in COLUMNS:
            values = [r["rows"][name][key] for r in reports if key in r["rows"][name]]
            if len(values) == len(reports):
                stats[key] = {"mean": float(np.mean(values)), "sd": float(np.std(values, ddof=1)), "values": values}
                cells.append(f"{stats[key]['mean']:.3f} ± {stats[key]['sd']:.3f}")
            else:
                cells.append("-")
        better = "-"
        if name.startswith("GoIRL (") and name != "GoIRL (full)" and "GoIRL (full)" in rows:
            wins = [r["rows"][name]["brier_min_fde6"] < r["rows"]["GoIRL (full)"]["brier_min_fde6"] for r in reports]
            stats["seeds_better_than_full"] = int(sum(wins))
            better = f"{sum(wins)} of {len(reports)}"
        out["rows"][name] = stats
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {better} |")
    steps = sorted({r["meta"]["steps"] for r in reports})
    n_val = sorted({r["meta"]["n_val"] for r in reports})
    text = "\n".join(lines) + (f"\n\nMean ± sample sd over {len(reports)} training seeds (each its own stage 1 and "
                               f"stage-2 seed), {'/'.join(map(str, n_val))} validation scenes, "
                               f"{'/'.join(map(str, steps))} stage-2 steps per variant; made by "
                               f"`python benchmarks/plan_following.py --combine {' '.join(names)}`.\n")
    return out, text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--combine", nargs="+", default=None, metavar="FOLDER",
                    help="combine the plan_following.json of these folders (one per seed) instead of training")
    ap.add_argument("--doc", default=None, help="with --combine: also write the table into this markdown file")
    ap.add_argument("--block", default="levers-seeds",
                    help="with --doc: the name of the <!-- bench:NAME --> block it replaces (default levers-seeds)")
    ap.add_argument("--data", default=None)
    ap.add_argument("--stage1", default=None, help="run folder with stage1/best.npz")
    ap.add_argument("--out", required=True)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(model.ABLATIONS))
    ap.add_argument("--steps", type=int, default=STUDY_SETTINGS.stage2_steps)
    ap.add_argument("--n-train", type=int, default=None)
    ap.add_argument("--n-val", type=int, default=150, help="validation scenes scored (64 pick each model's best step)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", default="small", choices=model.CONFIG_NAMES,
                    help="the config the stage-1 folder was trained with (default small)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.combine:
        files = [Path(folder) / "plan_following.json" for folder in args.combine]
        missing = [str(f) for f in files if not f.exists()]
        if missing:
            raise SystemExit(f"plan_following --combine: no plan_following.json in {', '.join(missing)}")
        report, text = combine([json.loads(f.read_text()) for f in files], list(args.combine))
        out.mkdir(parents=True, exist_ok=True)
        (out / "plan_following_seeds.json").write_text(json.dumps(report, indent=1))
        (out / "plan_following_seeds.md").write_text(text)
        if args.doc:
            write_doc_block(args.doc, args.block, text)
        print(text)
        return 0
    if not (args.data and args.stage1):
        ap.error("--data and --stage1 are needed (or --combine)")
    config = model.GoIRLConfig.named(args.config)
    settings = replace(STUDY_SETTINGS, stage2_steps=args.steps, seed=args.seed, ablations=tuple(args.variants))
    t0, load0 = time.time(), os.getloadavg()
    train, _, _ = ex.prepare(ex.load_split_scenarios(args.data, "train", limit=args.n_train), config)
    val, _, _ = ex.prepare(ex.load_split_scenarios(args.data, "val"), config)
    val = val[:args.n_val]
    params1 = ex.load_best(Path(args.stage1) / "stage1")
    gt, _ = model.focal_future(val, config.stage2.t_f)
    hist = model.focal_history(val)
    valid = np.stack([s.agent_history_valid[0] for s in val])
    moving = history_subsets(hist, valid, DT)["moving"]
    if not moving.any():
        raise SystemExit("plan_following: no validation scene has a moving focal car (history rule)")
    rows = {}
    with threadpool_limits(1):
        memo = ex.Stage1Memo(params1, train, config, settings.batch_size)
        val_memo = ex.Stage1Memo(params1, val, config).fill()
        pick = ex.Stage1Memo.of_outputs({k: v[:settings.n_val] for k, v in val_memo.all().items()})
        for variant in args.variants:
            t1 = time.time()
            cfg = config.with_ablation(variant)
            params2 = ex.train_stage2(params1, train, val, config, out, settings, variant, memo, pick)
            pred, prob = ex.goirl_predict_all(params2, val_memo, val, cfg, seed=args.seed)
            rows[f"GoIRL ({variant})"] = {**_row(pred, prob, gt, moving),
                                          **model.demonstration_fde(params2, val_memo.all(), gt, ex.data._grids(val), cfg),
                                          "best_step": json.loads((out / f"stage2_{variant}" / "best.json").read_text())["step"],
                                          "seconds": round(time.time() - t1, 1)}
            print(variant, rows[f"GoIRL ({variant})"], flush=True)
    train_fut, _ = model.focal_future(train, config.stage2.t_f)
    knn = NearestNeighbour().fit(model.focal_history(train), train_fut,
                                 valid=np.stack([s.agent_history_valid[0] for s in train]))
    rows["nearest neighbour"] = _row(*knn.predict(hist, config.stage2.t_f, k=6, valid=valid), gt, moving)
    rows["constant velocity (K=6)"] = _row(*constant_velocity_multimodal(hist, config.stage2.t_f, valid=valid), gt,
                                           moving)
    meta = {"command": "python " + " ".join(sys.argv), "n_val": len(val), "n_val_moving": int(moving.sum()),
            "n_train": len(train), "steps": args.steps,
            "wall_s": round(time.time() - t0, 1), "load_start": load0, "load_end": os.getloadavg(),
            "cpu": next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
                        platform.processor()), "cores": os.cpu_count()}
    lines = ["| method (validation split) | minFDE6 | MR6 | brier-minFDE6 | minADE6 | spread6 | demo FDE "
             f"| minFDE6 moving ({int(moving.sum())}) | best step |", "|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        demo = f"{r['demo_fde']:.3f}" if "demo_fde" in r else "-"
        lines.append(f"| {name} | {r['min_fde6']:.3f} | {r['mr6']:.3f} | {r['brier_min_fde6']:.3f} | {r['min_ade6']:.3f} "
                     f"| {r['spread6']:.3f} | {demo} | {r['min_fde6_moving']:.3f} | {r.get('best_step', '-')} |")
    text = "\n".join(lines) + (f"\n\n{len(val)} validation scenes, {len(train)} training scenes, {args.steps} stage-2 "
                               f"steps per variant, config {args.config}, one seed ({args.seed}); {meta['cpu']}, {meta['cores']} cores, "
                               f"load {load0[0]:.1f} -> {meta['load_end'][0]:.1f}, {meta['wall_s'] / 60:.1f} min.\n")
    out.mkdir(parents=True, exist_ok=True)
    (out / "plan_following.json").write_text(json.dumps({"rows": rows, "meta": meta}, indent=1))
    (out / "plan_following.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
