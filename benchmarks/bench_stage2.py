"""Benchmark: the stage-2 decoder in NumPy (goirl_ref.decoder) vs its torch twin (tests/twin_stage2.py).

Training step: forward + loss + backward for B = 2 scenes with L = 64 plans (``Stage2Config``
defaults: n = 5, K = 6, t_f = 30, horizon 25 on the 25 x 25 coarse grid, 100 x 100 fine grid,
F = 128, F_c = F_d = 32). Both sides run the same scikit-learn K-means on their own proposals, so
the comparison is like for like. Inference: ``predict`` for one scene with L = 600 plans
(``decoder.inference.stage2_predict``: no backward caches, float32 on the live rows only; torch: the twin
under ``torch.no_grad``). Both sides run in the same process, alternating, with the same
BLAS thread count (``--threads``, default 1: on a shared 2-core machine multi-threaded OpenBLAS on
these small matrices is up to 10x slower than one thread); the median of ``--reps`` runs is reported.

float32, same run: the same step and inference with ``Stage2Config.dtype = "float32"`` against the twin
with float32 tensors (same thread count, same dtype), and their float64 / float32 speed-ups.

Training throughput, same run: the training step on B = 4 scenes in one process vs split over ``--jobs``
worker processes (``parallel.parallel_loss_and_grads``, 1 BLAS thread each; deterministic K-means seed so
both compute the same step).

    pip install -e . && python benchmarks/bench_stage2.py [--reps 5] [--threads 1] [--jobs 2] [--quick]
        [--json PATH] [--doc docs/benchmarks.md]
    python benchmarks/bench_stage2.py --render benchmarks/results/bench_stage2.json [--doc docs/benchmarks.md]

Prints the NumPy / torch time ratios (of the medians, and the range of the per-pair ratios: on a
shared machine a slow spell hits one pair, not the median of each side alike) and scenes/s, and writes
benchmarks/results/bench_stage2.json (``--json``) with the command, date, CPU model, cores and load average
at the start and end. ``--doc FILE`` also writes the tables and that line between ``<!-- bench:stage2 -->``
and ``<!-- /bench:stage2 -->`` of FILE; ``--render JSON`` measures nothing and writes the block of a saved
result. ``--quick`` (one rep) is a check that the script runs, and its block says so.
"""
import argparse
from dataclasses import replace
import importlib.util
import os
import platform
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

from goirl_ref.model import PAPER_SWITCHES
from goirl_ref.decoder import (Stage2Config, Stage2Inputs, init_stage2, kmeans_assign, predict, stage2_backward,
                               stage2_forward, stage2_loss_from_outputs)
from goirl_ref.irl.grid import Grid
from goirl_ref.decoder.stage2 import FLOAT_INPUTS
from goirl_ref.parallel import parallel_loss_and_grads

from bench_common import Float32Torch, add_result_args, measure_or_load, provenance_line, publish

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "bench_stage2.json"


def load_twin():
    spec = importlib.util.spec_from_file_location("twin_stage2", ROOT / "tests" / "twin_stage2.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make_inputs(rng, twin, b, l, horizon=25, f_agent=128, f_coarse=32, f_fine=32, t_obs=20):
    coarse_grid, fine_grid = Grid.centered(25, 4.0), Grid.centered(100, 1.0)
    cells, lengths = twin.random_plans(rng, b, l, horizon, coarse_grid)
    history = np.cumsum(rng.normal(0.8, 0.3, size=(b, t_obs, 2)), axis=1)
    history -= history[:, -1:]
    return Stage2Inputs(cells, lengths, rng.normal(size=(b, f_coarse, 25, 25)), -rng.uniform(0.1, 3, size=(b, 25, 25)),
                        rng.normal(size=(b, f_fine, 100, 100)), rng.normal(size=(b, f_agent)), history,
                        coarse_grid, fine_grid)


def numpy_step(params, inputs, gt, config):
    outputs, cache = stage2_forward(params, inputs, config)
    loss, _, d_outputs = stage2_loss_from_outputs(outputs, gt, config)
    return loss, stage2_backward(d_outputs, cache)[0]


def torch_step(twin, torch, tp, inputs, gt, config):
    """The twin, with K-means run on its own proposals (same sklearn call as the NumPy side)."""
    for v in tp.values():
        v.grad = None
    t = lambda name: torch.from_numpy(np.asarray(getattr(inputs, name)))  # noqa: E731
    E, mask = twin.plan_encoder(twin.sub(tp, "plan_encoder"), inputs.plan_cells, inputs.plan_lengths,
                                t("coarse_features"), t("reward"), inputs.coarse_grid, config.position_scale, torch)
    proposals = twin.proposal(twin.sub(tp, "proposal"), E, mask, t("agent_feature"), config, torch)
    assignments = kmeans_assign(proposals.detach().numpy(), config.n_modes, config.kmeans_seed)
    modes, p_mcmc = twin.cluster_means(proposals, assignments, config.n_modes, torch)
    traj, offsets, p_cls = twin.refine(twin.sub(tp, "refine"), modes, t("history"), t("fine_features"),
                                       inputs.fine_grid, t("agent_feature"), config, torch)
    fused = p_cls * p_mcmc
    out = {"proposals": proposals, "modes": modes, "trajectories": traj, "p_cls": p_cls,
           "p": fused / fused.sum(1, keepdim=True)}
    total = twin.loss(out, gt, config, torch)[0]
    total.backward()
    return total.item()


def torch_predict(twin, torch, tp, inputs, config):
    """Twin inference: proposals, the same K-means, then the whole twin forward with that clustering."""
    t = lambda name: torch.from_numpy(np.asarray(getattr(inputs, name)))  # noqa: E731
    with torch.no_grad():
        E, mask = twin.plan_encoder(twin.sub(tp, "plan_encoder"), inputs.plan_cells, inputs.plan_lengths,
                                    t("coarse_features"), t("reward"), inputs.coarse_grid, config.position_scale, torch)
        proposals = twin.proposal(twin.sub(tp, "proposal"), E, mask, t("agent_feature"), config, torch)
        assignments = kmeans_assign(proposals.numpy(), config.n_modes, config.kmeans_seed)
        modes, p_mcmc = twin.cluster_means(proposals, assignments, config.n_modes, torch)
        traj, _, p_cls = twin.refine(twin.sub(tp, "refine"), modes, t("history"), t("fine_features"),
                                     inputs.fine_grid, t("agent_feature"), config, torch)
        fused = p_cls * p_mcmc
        return traj, fused / fused.sum(1, keepdim=True)


def as_float32(inputs):
    return inputs._replace(**{k: np.asarray(getattr(inputs, k), dtype=np.float32) for k in FLOAT_INPUTS})


def scene_step(params, inputs, gt, config, idx):
    """The training step on the scenes ``idx`` of fixed inputs -> (loss, parts, grads), a mean over them."""
    idx = np.asarray(idx)
    shard = inputs._replace(**{k: getattr(inputs, k)[idx] for k in inputs._fields
                               if not k.endswith("_grid") and getattr(inputs, k) is not None})
    loss, grads = numpy_step(params, shard, gt[idx], config)
    return loss, {}, grads


def timed(fn):
    """(output, wall seconds, CPU seconds of this process) of one call."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def run(reps, threads, jobs=2):
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(threads)
    twin = load_twin()
    config = replace(Stage2Config(), **PAPER_SWITCHES)     # the paper's decoder at its widths (the twin's
    rng = np.random.default_rng(0)                         # step has no plan anchors)
    b, l_train, l_eval = 2, config.n_plans_train, config.n_plans_eval
    train_inputs = make_inputs(rng, twin, b, l_train)
    eval_inputs = make_inputs(rng, twin, 1, l_eval)
    params = init_stage2(rng, config, 128, 32, 32)
    gt = twin.random_gt(rng, b, config.t_f)
    tp = twin.leaves(params, torch)
    times = {k + cpu: [] for k in ("numpy_train", "torch_train", "numpy_infer", "torch_infer") for cpu in ("", "_cpu")}
    with threadpool_limits(limits=threads):
        loss_np, _ = numpy_step(params, train_inputs, gt, config)                  # warm-up + agreement
        loss_t = torch_step(twin, torch, tp, train_inputs, gt, config)
        assert abs(loss_np - loss_t) <= 1e-8 * abs(loss_t), (loss_np, loss_t)
        for _ in range(reps):
            for side, fn in (("numpy_train", lambda: numpy_step(params, train_inputs, gt, config)),
                             ("torch_train", lambda: torch_step(twin, torch, tp, train_inputs, gt, config))):
                _, wall, cpu = timed(fn)
                times[side].append(wall)
                times[side + "_cpu"].append(cpu)
        eval_assign = predict(params, eval_inputs, config).assignments
        for _ in range(reps):
            for side, fn in (("numpy_infer", lambda: predict(params, eval_inputs, config)),
                             ("torch_infer", lambda: torch_predict(twin, torch, tp, eval_inputs, config))):
                _, wall, cpu = timed(fn)
                times[side].append(wall)
                times[side + "_cpu"].append(cpu)
        assert eval_assign.shape == (1, l_eval)
        # float32: Stage2Config.dtype against the twin in float32 tensors, alternating as above
        config32, t32 = replace(config, dtype="float32"), Float32Torch(torch)
        torch.set_default_dtype(torch.float32)             # the twin's unnamed allocations (zeros, modules)
        train32, eval32, gt32 = as_float32(train_inputs), as_float32(eval_inputs), gt.astype(np.float32)
        tp32 = twin.leaves(params, t32)
        loss32 = numpy_step(params, train32, gt32, config32)[0]
        loss32_t = torch_step(twin, t32, tp32, train32, gt32, config32)
        assert abs(loss32 - loss_np) <= 1e-3 * abs(loss_np) and abs(loss32_t - loss_np) <= 1e-3 * abs(loss_np)
        for _ in range(reps):
            for side, fn in (("numpy_train32", lambda: numpy_step(params, train32, gt32, config32)),
                             ("torch_train32", lambda: torch_step(twin, t32, tp32, train32, gt32, config32)),
                             ("numpy_infer32", lambda: predict(params, eval32, config32)),
                             ("torch_infer32", lambda: torch_predict(twin, t32, tp32, eval32, config32))):
                _, wall, cpu = timed(fn)
                times.setdefault(side, []).append(wall)
        torch.set_default_dtype(torch.float64)
        b_tp = 4                                       # throughput: B = 4 scenes, 1 process vs `jobs` workers
        tp_inputs, tp_gt = make_inputs(rng, twin, b_tp, l_train), twin.random_gt(rng, b_tp, config.t_f)
        fn, idx = partial(scene_step, params, tp_inputs, tp_gt, config), np.arange(b_tp)
        throughput = {}
        for n_jobs in (1, jobs):
            step = (lambda: fn(idx)) if n_jobs == 1 else (lambda: parallel_loss_and_grads(fn, idx, n_jobs))
            step()
            throughput[f"{n_jobs}proc_float64"] = b_tp / float(np.median([timed(step)[1] for _ in range(reps)]))
    med = {k: float(np.median(v)) * 1e3 for k, v in times.items()}
    paired = {name: np.array(times["numpy_" + key]) / np.array(times["torch_" + key])   # each NumPy run over
              for name, key in (("train_step", "train"), ("inference", "infer"),     # the torch run right
                                ("train_step_float32", "train32"), ("inference_float32", "infer32"))}   # after it
    return {
        "paired_ratios": {k: {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())}
                          for k, v in paired.items()},
        "throughput_scenes_per_s": throughput, "jobs": jobs, "load_average": os.getloadavg(),
        "setting": {"train": {"batch": b, "n_plans": l_train}, "infer": {"batch": 1, "n_plans": l_eval},
                    "throughput": {"batch": b_tp, "n_plans": l_train},
                    "horizon": 25, "n_bezier": config.n_bezier, "n_modes": config.n_modes, "t_f": config.t_f,
                    "f_agent": 128, "f_coarse": 32, "f_fine": 32, "reps": reps, "dtype": "float64",
                    "config": {k: getattr(config, k) for k in config.__dataclass_fields__}},
        "machine": {"python": platform.python_version(), "numpy": np.__version__, "torch": torch.__version__,
                    "threads": threads, "processor": platform.machine()},
        "median_ms": med,
        "ratio_numpy_over_torch": {"train_step": med["numpy_train"] / med["torch_train"],
                                   "inference": med["numpy_infer"] / med["torch_infer"],
                                   "train_step_cpu": med["numpy_train_cpu"] / med["torch_train_cpu"],
                                   "inference_cpu": med["numpy_infer_cpu"] / med["torch_infer_cpu"],
                                   "train_step_float32": med["numpy_train32"] / med["torch_train32"],
                                   "inference_float32": med["numpy_infer32"] / med["torch_infer32"]},
        "float32_speedup_numpy": {"train_step": med["numpy_train"] / med["numpy_train32"],
                                  "inference": med["numpy_infer"] / med["numpy_infer32"]},
        "scenes_per_s": {"numpy_train": b / med["numpy_train"] * 1e3, "torch_train": b / med["torch_train"] * 1e3,
                         "numpy_infer": 1e3 / med["numpy_infer"], "torch_infer": 1e3 / med["torch_infer"]},
        "n_params": int(sum(v.size for v in params.values())),
    }


BLOCK = "stage2"            # docs/benchmarks.md: <!-- bench:stage2 --> ... <!-- /bench:stage2 -->


def markdown(result: dict) -> str:
    """The block of docs/benchmarks.md: NumPy / torch side by side for the training step and inference in
    float64 and float32 (ratio of the medians and the paired ratios), the CPU-time ratios, NumPy's float32
    speed-up, the 2-process throughput, and the provenance line; from a ``run`` result or a saved JSON."""
    med, ratio, pr, st = (result[k] for k in ("median_ms", "ratio_numpy_over_torch", "paired_ratios", "setting"))
    train, infer = st["train"], st["infer"]
    rows = ((f"training step, B = {train['batch']}, L = {train['n_plans']}, float64", "train", "train_step"),
            ("same, float32", "train32", "train_step_float32"),
            (f"inference, one scene, L = {infer['n_plans']}, float64", "infer", "inference"),
            ("same, float32", "infer32", "inference_float32"))
    lines = [f"Stage-2 decoder, paper widths and switches ({result['n_params']:,} parameters), "
             f"{result['machine']['threads']} thread(s) per side, median of {st['reps']}; the paired ratios are "
             "each NumPy run over the torch run right after it:", "",
             "| | NumPy (ms) | torch (ms) | NumPy / torch (of the medians) | paired: min / median / max |",
             "|---|---:|---:|---:|---:|"]
    for label, key, name in rows:
        p = pr[name]
        lines.append(f"| {label} | {med['numpy_' + key]:.1f} | {med['torch_' + key]:.1f} | {ratio[name]:.2f} | "
                     f"{p['min']:.2f} / {p['median']:.2f} / {p['max']:.2f} |")
    for label, key in (("training step, float64, CPU time", "train"), ("inference, float64, CPU time", "infer")):
        lines.append(f"| {label} | {med[f'numpy_{key}_cpu']:.1f} | {med[f'torch_{key}_cpu']:.1f} | "
                     f"{ratio[('train_step' if key == 'train' else 'inference') + '_cpu']:.2f} | |")
    tp, j = result["throughput_scenes_per_s"], result["jobs"]
    one, many = tp["1proc_float64"], tp[f"{j}proc_float64"]
    sp = result["float32_speedup_numpy"]
    lines += ["", f"NumPy float64 / float32 time: x{sp['train_step']:.2f} (training step), x{sp['inference']:.2f} "
                  "(inference).", "",
              f"| training throughput, B = {st.get('throughput', {}).get('batch', 4)}, float64 | 1 process | "
              f"{j} processes | speed-up |", "|---|---:|---:|---:|",
              f"| scenes/s | {one:.2f} | {many:.2f} | x{many / one:.2f} |"]
    return "\n".join([provenance_line(result.get("provenance")), ""] + lines) + "\n"


def report(result: dict) -> None:
    """Print the result as the script always has."""
    med, ratio = result["median_ms"], result["ratio_numpy_over_torch"]
    threads, reps = result["machine"]["threads"], result["setting"]["reps"]
    print(f"stage 2, {result['n_params']} parameters, {threads} BLAS/torch thread(s), median of {reps}")
    print(f"  train step B=2 L=64  numpy {med['numpy_train']:8.1f} ms  torch {med['torch_train']:8.1f} ms  "
          f"ratio {ratio['train_step']:.2f}  ({result['scenes_per_s']['numpy_train']:.1f} scenes/s numpy)")
    print(f"  inference  L=600     numpy {med['numpy_infer']:8.1f} ms  torch {med['torch_infer']:8.1f} ms  "
          f"ratio {ratio['inference']:.2f}  per scene")
    print(f"  CPU time   train numpy {med['numpy_train_cpu']:8.1f} ms  torch {med['torch_train_cpu']:8.1f} ms  "
          f"ratio {ratio['train_step_cpu']:.2f};  inference numpy {med['numpy_infer_cpu']:8.1f} ms  torch "
          f"{med['torch_infer_cpu']:8.1f} ms  ratio {ratio['inference_cpu']:.2f}  (less sensitive to other load)")
    print(f"  float32    train numpy {med['numpy_train32']:8.1f} ms  torch {med['torch_train32']:8.1f} ms  "
          f"ratio {ratio['train_step_float32']:.2f};  inference numpy {med['numpy_infer32']:8.1f} ms  torch "
          f"{med['torch_infer32']:8.1f} ms  ratio {ratio['inference_float32']:.2f};  numpy float64 / float32 "
          f"x{result['float32_speedup_numpy']['train_step']:.2f} (train), "
          f"x{result['float32_speedup_numpy']['inference']:.2f} (inference)")
    pr = result["paired_ratios"]
    print("  paired ratios (each NumPy run / the torch run right after it; min / median / max): "
          + ";  ".join(f"{k} {v['min']:.2f} / {v['median']:.2f} / {v['max']:.2f}" for k, v in pr.items()))
    tp, j = result["throughput_scenes_per_s"], result["jobs"]
    one, many = tp["1proc_float64"], tp[f"{j}proc_float64"]
    print(f"  train throughput B=4 float64: 1 process {one:.2f} scenes/s, {j} processes {many:.2f} "
          f"scenes/s (x{many / one:.2f}), load average {result['load_average'][0]:.2f}")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="--reps 1: a check that the script runs")
    add_result_args(parser, RESULTS, BLOCK)
    args = parser.parse_args(argv)
    result = measure_or_load(args, "bench_stage2.py", argv,
                             lambda: run(1 if args.quick else args.reps, args.threads, args.jobs), report)
    publish(args, BLOCK, markdown(result))


if __name__ == "__main__":
    main()
