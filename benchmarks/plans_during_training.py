"""How many plans to sample per scene while training stage 2 (the paper uses L = 600 throughout).

The decoder back-propagates through every plan, so a training step costs about linearly in L. This
script trains the stage-2 decoder from the same frozen stage 1 and the same initial parameters with
several L_train, evaluates each at L = 600 on the validation split, and reports the time per step and
the validation metrics side by side; written to ``benchmarks/results/plans_during_training.{json,md}``.

    python benchmarks/plans_during_training.py --data data/synthetic --run runs/dataset [--steps 200]

(needs a trained stage 1 in ``<run>/stage1/best.npz``, e.g. from ``python -m goirl_ref run``).
"""
import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from goirl_ref import experiments as ex, model, nn
from goirl_ref.commands import _config_for
from goirl_ref.train import epoch_order


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/synthetic")
    parser.add_argument("--run", default="runs/dataset")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--n-train", type=int, default=400)
    parser.add_argument("--n-val", type=int, default=100)
    parser.add_argument("--plans", default="16,32,64,128")
    args = parser.parse_args()
    run = Path(args.run)
    config = _config_for(run)
    train, _, _ = ex.prepare(ex.load_split_scenarios(args.data, "train", limit=args.n_train), config)
    val, _, _ = ex.prepare(ex.load_split_scenarios(args.data, "val", limit=args.n_val), config)
    params1 = ex.load_best(run / "stage1")
    rows = {}
    with threadpool_limits(1):
        cache, val_cache = ex.Stage1Memo(params1, train, config).fill(), ex.Stage1Memo(params1, val, config)
        gt, _ = model.focal_future(train, config.stage2.t_f)
        val_gt, _ = model.focal_future(val, config.stage2.t_f)
        grids = ex.data._grids(train)
        for n_plans in [int(x) for x in args.plans.split(",")]:
            cfg = replace(config, stage2=replace(config.stage2, n_plans_train=n_plans))
            params = model.init_goirl(np.random.default_rng([0, 2]), cfg)[1]
            opt = nn.AdamW(params, lr=ex.RunSettings().lr, weight_decay=ex.RunSettings().weight_decay)
            t0 = time.perf_counter()
            for step in range(args.steps):
                idx = epoch_order(len(train), step, 4, 2)
                _, _, grads = model.stage2_loss_and_grads(params, cache.rows(idx), gt[idx], grids, cfg,
                                                          np.random.default_rng([0, 20, step]))
                opt.step(grads)
            per_step = (time.perf_counter() - t0) / args.steps
            pred, prob = ex.goirl_predict_all(params, val_cache, val, cfg)
            rows[n_plans] = {"seconds_per_step": per_step, **ex.training._val_metrics(pred, prob, val_gt)}
            print(n_plans, rows[n_plans], flush=True)
    out = Path(__file__).resolve().parent / "results"
    out.mkdir(exist_ok=True)
    (out / "plans_during_training.json").write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))
    lines = ["| L_train | s / step (B = 4) | val minADE6 | val minFDE6 | val MR6 | val brier-minFDE6 |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {n} | {r['seconds_per_step']:.3f} | {r['min_ade6']:.3f} | {r['min_fde6']:.3f} | {r['mr6']:.3f} | "
              f"{r['brier_min_fde6']:.3f} |" for n, r in rows.items()]
    (out / "plans_during_training.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
