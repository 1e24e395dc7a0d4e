"""Profile: where the time of one stage-1 training step goes (per goirl_ref function and per C kernel).

Same setting as ``bench_stage1.py``: B = 4 synthetic scenes, default ``PreprocessConfig``, the ``SMALL``
config, forward + MaxEnt NLL + backward (``stage1_loss``), BLAS pinned to ``--threads`` (default 1).
One warm-up step, then ``--reps`` profiled steps (times are per step).

    python benchmarks/profile_stage1.py [--reps 2] [--threads 1] [--batch 4]

Prints the tables and writes benchmarks/results/profile_stage1.md.
"""
import argparse
import os
import platform

import numpy as np
from threadpoolctl import threadpool_limits

from goirl_ref.encoder import SMALL, collate, init_stage1
from goirl_ref.model import stage1_loss
from goirl_ref.scene.preprocess import PreprocessConfig, preprocess
from goirl_ref.scene.synthetic import make_scenarios

from profile_common import ROOT, profile, table, write


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=4)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    scenes = [preprocess(s, PreprocessConfig()) for s in make_scenarios(rng, args.batch)]
    batch = collate(scenes)
    params = init_stage1(rng, SMALL)
    with threadpool_limits(limits=args.threads):
        stage1_loss(params, batch, SMALL)                                          # warm-up
        rows, total = profile(lambda: stage1_loss(params, batch, SMALL), args.reps)
    sizes = (f"{len(batch.agent_features)} agents, {len(batch.lane_nodes)} lane nodes, {len(batch.da_nodes)} DA "
             f"nodes, {batch.da_edges.shape[1]} DA edges")
    header = (f"# Stage-1 training step profile\n\n`python benchmarks/profile_stage1.py --reps {args.reps} "
              f"--threads {args.threads} --batch {args.batch}`: B = {args.batch} synthetic scenes ({sizes}), SMALL "
              f"config, {args.threads} BLAS thread(s), numpy {np.__version__}, {platform.machine()}, load average "
              f"{os.getloadavg()[0]:.2f} at the end (a loaded machine inflates every row alike).\n")
    body = table(rows, total, "stage1_loss (forward + MaxEnt NLL + backward)")
    print(header + "\n" + body)
    write(ROOT / "benchmarks" / "results" / "profile_stage1.md", header, body)


if __name__ == "__main__":
    main()
