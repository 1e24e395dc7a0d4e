"""Benchmark: one stage-1 training step in NumPy (goirl_ref.encoder) vs its torch twin (tests/twin_stage1.py).

A training step is forward + MaxEnt NLL + backward for a mini-batch of B = 4 synthetic scenes
(``scene.synthetic.make_scenarios``, AV1-style 20 + 30 steps, the default ``PreprocessConfig``: 100 x 100
fine grid, 25 x 25 coarse grid, horizon 25, lane dilations 1..32, DA dilations 1, 2, 4, 8) with the
``SMALL`` config (F = 32, F_d = 16, exact time-dependent value iteration). The torch side is the twin
(``F.conv1d``, ``F.conv2d``, ``F.layer_norm``, ``index_add``, ``scatter_reduce``, value iteration unrolled,
autograd); both sides build the fusion edges with the same cKDTree queries (``build_fusion_graph``), so
only the differentiable part differs. Both run in the same process, alternating, with the same BLAS /
torch thread count (``--threads``, default 1, as bench_stage2: on a shared 2-core machine threaded
BLAS on these small matrices is slower than one thread); the median of ``--reps`` runs is reported.

Training throughput, side by side in the same run: the whole step (``collate`` + forward + NLL +
backward) single-process float64, single-process float32 (``Stage1Config.dtype``), and data-parallel
over ``--jobs`` processes (``parallel.parallel_loss_and_grads``: shard 0 in this process, the others in
``--jobs`` - 1 worker processes, 1 BLAS thread each, the scenes pickled to the workers every step: all
included) in float64 and float32. The NumPy / torch
ratios compare the same thread count and dtype (the float32 twin runs with ``torch.float32`` tensors;
its unrolled value iteration then runs in float32 too, ours in float64). The multi-process figures need
an otherwise idle machine. The same four throughput figures are measured again on the same scenes
preprocessed on the 2-m drivable-area lattice of ``run``'s default model (``model.COARSE_DA``,
``small_da2``), against the same 1-m single-process float64 baseline: under Linux's autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled``)
the workers share their session's CPU share with the parent, so on a busy machine they gain nothing.

    pip install -e . && python benchmarks/bench_stage1.py [--reps 5] [--threads 1] [--batch 4] [--jobs 2] [--quick]
        [--json PATH] [--doc docs/benchmarks.md]
    python benchmarks/bench_stage1.py --render benchmarks/results/bench_stage1.json [--doc docs/benchmarks.md]

Prints the NumPy / torch time ratio and scenes/s and writes benchmarks/results/bench_stage1.json (``--json``)
with the command, date, CPU model, cores and load average at the start and end. ``--doc FILE`` also writes
the tables and that line between ``<!-- bench:stage1 -->`` and ``<!-- /bench:stage1 -->`` of FILE;
``--render JSON`` measures nothing and writes the block of a saved result. ``--quick`` (one rep, B = 2) is a
check that the script runs, and its block says so.
"""
import argparse
import importlib.util
import os
import platform
import sys
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np

from goirl_ref.encoder import SMALL, collate, count_parameters, init_stage1
from goirl_ref.model import COARSE_DA, stage1_loss
from goirl_ref.encoder.fusion import build_fusion_graph
from goirl_ref.scene.preprocess import PreprocessConfig, preprocess
from goirl_ref.scene.synthetic import make_scenarios
from goirl_ref.parallel import parallel_loss_and_grads

from bench_common import Float32Torch, add_result_args, measure_or_load, provenance_line, publish

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "bench_stage1.json"


def load_twin():
    spec = importlib.util.spec_from_file_location("twin_stage1", ROOT / "tests" / "twin_stage1.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def torch_step(twin, torch, P, batch, config):
    """Twin forward + NLL + backward; the fusion edges from the same cKDTree code as the NumPy side."""
    graph = build_fusion_graph(batch.agent_positions, batch.agent_batch, batch.lane_nodes, batch.lane_batch,
                               batch.da_nodes, batch.da_batch, [], None, None, config.radii)
    for p in P.values():
        p.grad = None
    loss, _ = twin.stage1_loss(P, batch, config, torch, edges=graph.edges)
    loss.backward()
    return loss.item()


def as_float32_batch(batch):
    return batch._replace(**{k: getattr(batch, k).astype(np.float32) for k in
                             ("agent_features", "agent_positions", "lane_nodes", "lane_dv", "da_nodes")})


def whole_step(params, config, scenes):
    """One training step's work on a list of scenes: collate + stage1_loss -> (loss, parts, grads)."""
    loss, grads, _ = stage1_loss(params, collate(scenes), config)
    return loss, {}, grads


def throughput(params, config, scenes, reps, jobs):
    """Median scenes/s of the whole step: 1 process float64 / float32, ``jobs`` processes float64 / float32."""
    out = {}
    for dtype in ("float64", "float32"):
        fn = partial(whole_step, params, replace(config, dtype=dtype))
        for n_jobs in (1, jobs):
            step = (lambda: fn(scenes)) if n_jobs == 1 else (lambda: parallel_loss_and_grads(fn, scenes, n_jobs))
            step()                                                                   # warm-up (worker start)
            walls = [timed(step)[0] for _ in range(reps)]
            out[f"{n_jobs}proc_{dtype}"] = len(scenes) / float(np.median(walls))
    return out


def timed(fn):
    """(wall seconds, CPU seconds of this process) of one call."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def run(reps, threads, n_scenes, jobs=2):
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(threads)
    twin = load_twin()
    config = SMALL
    rng = np.random.default_rng(0)
    scenarios = make_scenarios(rng, n_scenes)
    scenes = [preprocess(s, PreprocessConfig()) for s in scenarios]
    scenes_da2 = [preprocess(s, PreprocessConfig(**COARSE_DA)) for s in scenarios]      # run's default lattice
    batch = collate(scenes)
    params = init_stage1(rng, config)
    P = twin.to_torch(params, torch)
    times = {"numpy": [], "torch": [], "numpy_cpu": [], "torch_cpu": []}
    with threadpool_limits(limits=threads):
        loss_np, _, _ = stage1_loss(params, batch, config)                        # warm-up + agreement
        loss_t = torch_step(twin, torch, P, batch, config)
        assert abs(loss_np - loss_t) <= 1e-8 * abs(loss_t), (loss_np, loss_t)
        for _ in range(reps):
            for side, fn in (("numpy", lambda: stage1_loss(params, batch, config)),
                             ("torch", lambda: torch_step(twin, torch, P, batch, config))):
                wall, cpu = timed(fn)
                times[side].append(wall)
                times[side + "_cpu"].append(cpu)
        # float32, same thread count: NumPy (Stage1Config.dtype) vs the twin on float32 tensors
        config32, t32 = replace(config, dtype="float32"), Float32Torch(torch)
        P32 = {k: torch.tensor(np.asarray(v), dtype=torch.float32, requires_grad=True) for k, v in params.items()}
        batch32 = as_float32_batch(batch)
        for side in ("numpy32", "torch32", "numpy32_cpu", "torch32_cpu"):
            times[side] = []
        stage1_loss(params, batch, config32)
        torch_step(twin, t32, P32, batch32, config)
        for _ in range(reps):
            for side, fn in (("numpy32", lambda: stage1_loss(params, batch, config32)),
                             ("torch32", lambda: torch_step(twin, t32, P32, batch32, config))):
                wall, cpu = timed(fn)
                times[side].append(wall)
                times[side + "_cpu"].append(cpu)
        scenes_per_s = throughput(params, config, scenes, reps, jobs)    # workers pin themselves to 1 thread
        scenes_per_s.update({f"{k}_da2": v for k, v in throughput(params, config, scenes_da2, reps, jobs).items()})
    med = {k: float(np.median(v)) * 1e3 for k, v in times.items()}
    return {
        "throughput_scenes_per_s": scenes_per_s,
        "jobs": jobs,
        "load_average": os.getloadavg(),
        "ratio_numpy_over_torch_float32": med["numpy32"] / med["torch32"],
        "setting": {"batch": n_scenes, "reps": reps, "dtype": "float64", "preprocess": "PreprocessConfig()",
                    "sizes": {"agents": int(len(batch.agent_features)), "lane_nodes": int(len(batch.lane_nodes)),
                              "da_nodes": int(len(batch.da_nodes)), "da_edges": int(batch.da_edges.shape[1])},
                    "config": {k: getattr(config, k) for k in config.__dataclass_fields__}},
        "machine": {"python": platform.python_version(), "numpy": np.__version__, "torch": torch.__version__,
                    "threads": threads, "processor": platform.machine()},
        "median_ms": med,
        "ratio_numpy_over_torch": med["numpy"] / med["torch"],
        "ratio_cpu_time": med["numpy_cpu"] / med["torch_cpu"],
        "scenes_per_s": {"numpy": n_scenes / med["numpy"] * 1e3, "torch": n_scenes / med["torch"] * 1e3},
        "loss": loss_np,
        "n_params": count_parameters(params),
    }


BLOCK = "stage1"            # docs/benchmarks.md: <!-- bench:stage1 --> ... <!-- /bench:stage1 -->
THROUGHPUT_ROWS = (("1proc_float64", "1 process float64"), ("1proc_float32", "1 process float32"),
                   ("{j}proc_float64", "{j} processes float64"), ("{j}proc_float32", "{j} processes float32"))
LATTICES = (("1-m DA lattice (the paper's)", ""), ("2-m DA lattice (run's default, small_da2)", "_da2"))


def markdown(result: dict) -> str:
    """The block of docs/benchmarks.md: the training-step table (NumPy / torch side by side), the throughput
    table and the provenance line, from a ``run`` result (or a saved bench_stage1.json)."""
    med, sizes, setting = result["median_ms"], result["setting"]["sizes"], result["setting"]
    tp, j = result["throughput_scenes_per_s"], result["jobs"]
    base = tp["1proc_float64"]
    lines = [f"Stage 1, SMALL config ({result['n_params']:,} parameters), B = {setting['batch']} synthetic scenes "
             f"({sizes['agents']} agents, {sizes['lane_nodes']:,} lane nodes, {sizes['da_nodes']:,} DA nodes, "
             f"{sizes['da_edges']:,} DA edges on the 1-m lattice), {result['machine']['threads']} thread(s) per "
             f"side, median of {setting['reps']}:", "",
             "| training step (forward + NLL + backward) | NumPy (ms) | torch (ms) | NumPy / torch |",
             "|---|---:|---:|---:|",
             f"| float64, wall | {med['numpy']:.1f} | {med['torch']:.1f} | {result['ratio_numpy_over_torch']:.2f} |",
             f"| float64, CPU time | {med['numpy_cpu']:.1f} | {med['torch_cpu']:.1f} | "
             f"{result['ratio_cpu_time']:.2f} |",
             f"| float32, wall | {med['numpy32']:.1f} | {med['torch32']:.1f} | "
             f"{result['ratio_numpy_over_torch_float32']:.2f} |", "",
             "Training throughput (collate + step), scenes/s, and in brackets against 1 process float64 on the 1-m "
             "lattice:", "",
             "| lattice | " + " | ".join(label.format(j=j) for _, label in THROUGHPUT_ROWS) + " |",
             "|---|" + "---:|" * len(THROUGHPUT_ROWS)]
    for lattice, suffix in LATTICES:
        lines.append(f"| {lattice} | " + " | ".join(f"{tp[key.format(j=j) + suffix]:.2f} "
                                                   f"(x{tp[key.format(j=j) + suffix] / base:.2f})"
                                                   for key, _ in THROUGHPUT_ROWS) + " |")
    return "\n".join([provenance_line(result.get("provenance")), ""] + lines) + "\n"


def report(result: dict) -> None:
    """Print the result as the script always has."""
    med, sizes, setting = result["median_ms"], result["setting"]["sizes"], result["setting"]
    threads, reps = result["machine"]["threads"], setting["reps"]
    print(f"stage 1 (SMALL, {result['n_params']} parameters), B = {setting['batch']} synthetic scenes "
          f"({sizes['agents']} agents, {sizes['lane_nodes']} lane nodes, {sizes['da_nodes']} DA nodes, "
          f"{sizes['da_edges']} DA edges), {threads} thread(s), median of {reps}")
    print(f"  train step  numpy {med['numpy']:8.1f} ms  torch {med['torch']:8.1f} ms  "
          f"ratio {result['ratio_numpy_over_torch']:.2f}  ({result['scenes_per_s']['numpy']:.1f} scenes/s numpy, "
          f"{result['scenes_per_s']['torch']:.1f} torch)")
    print(f"  CPU time    numpy {med['numpy_cpu']:8.1f} ms  torch {med['torch_cpu']:8.1f} ms  "
          f"ratio {result['ratio_cpu_time']:.2f}  (less sensitive to other load on the machine)")
    print(f"  float32     numpy {med['numpy32']:8.1f} ms  torch {med['torch32']:8.1f} ms  "
          f"ratio {result['ratio_numpy_over_torch_float32']:.2f}  (same threads, both float32)")
    tp, j = result["throughput_scenes_per_s"], result["jobs"]
    base = tp["1proc_float64"]
    print(f"  throughput (collate + step, scenes/s; x = vs 1 process float64), load average "
          f"{result['load_average'][0]:.2f}:")
    for lattice, suffix in LATTICES:
        print(f"   {lattice}:")
        for key, label in THROUGHPUT_ROWS:
            key = key.format(j=j) + suffix
            print(f"    {label.format(j=j):22s} {tp[key]:6.2f}  x{tp[key] / base:.2f}")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="--reps 1 --batch 2: a check that the script runs")
    add_result_args(parser, RESULTS, BLOCK)
    args = parser.parse_args(argv)
    reps, batch = (1, 2) if args.quick else (args.reps, args.batch)
    result = measure_or_load(args, "bench_stage1.py", argv, lambda: run(reps, args.threads, batch, args.jobs), report)
    publish(args, BLOCK, markdown(result))


if __name__ == "__main__":
    main()
