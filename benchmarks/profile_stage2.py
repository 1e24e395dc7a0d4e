"""Profile: where the time of a stage-2 training step and of stage-2 inference at L = 600 goes.

Same setting as ``bench_stage2.py``: ``Stage2Config()`` (paper widths), training step = forward + loss +
backward for B = 2 scenes with L = 64 plans, inference = ``predict`` for one scene with L = 600 plans,
random stage-1 maps and plans from the torch twin's helpers (``tests/twin_stage2.py``), BLAS pinned to
``--threads`` (default 1). One warm-up, then ``--reps`` profiled runs (times are per run).

    python benchmarks/profile_stage2.py [--reps 2] [--threads 1]

Prints the tables and writes benchmarks/results/profile_stage2.md.
"""
import argparse
import os
import platform

import numpy as np
from threadpoolctl import threadpool_limits

from goirl_ref.decoder import Stage2Config, init_stage2, predict

from bench_stage2 import load_twin, make_inputs, numpy_step
from profile_common import ROOT, profile, table, write


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    twin, config, rng = load_twin(), Stage2Config(), np.random.default_rng(0)
    train_inputs = make_inputs(rng, twin, 2, config.n_plans_train)
    eval_inputs = make_inputs(rng, twin, 1, config.n_plans_eval)
    params = init_stage2(rng, config, 128, 32, 32)
    gt = twin.random_gt(rng, 2, config.t_f)
    with threadpool_limits(limits=args.threads):
        numpy_step(params, train_inputs, gt, config)                               # warm-up
        predict(params, eval_inputs, config)
        train = profile(lambda: numpy_step(params, train_inputs, gt, config), args.reps)
        infer = profile(lambda: predict(params, eval_inputs, config), args.reps)
    header = (f"# Stage-2 profile\n\n`python benchmarks/profile_stage2.py --reps {args.reps} --threads "
              f"{args.threads}`: Stage2Config() (paper widths), {args.threads} BLAS thread(s), numpy "
              f"{np.__version__}, {platform.machine()}, load average {os.getloadavg()[0]:.2f} at the end (a "
              f"loaded machine inflates every row alike).\n")
    body = (table(*train, f"training step, B = 2, L = {config.n_plans_train} (forward + loss + backward)") + "\n"
            + table(*infer, f"inference, B = 1, L = {config.n_plans_eval} (predict)"))
    print(header + "\n" + body)
    write(ROOT / "benchmarks" / "results" / "profile_stage2.md", header, body)


if __name__ == "__main__":
    main()
