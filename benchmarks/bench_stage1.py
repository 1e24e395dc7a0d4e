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

    pip install -e . && python benchmarks/bench_stage1.py [--reps 5] [--threads 1] [--batch 4]

Prints the NumPy / torch time ratio and scenes/s and writes benchmarks/results/bench_stage1.json.
"""
import argparse
import importlib.util
import json
import platform
import time
from pathlib import Path

import numpy as np

from goirl_ref.encoder import SMALL, collate, count_parameters, init_stage1
from goirl_ref.model import stage1_loss
from goirl_ref.encoder.fusion import build_fusion_graph
from goirl_ref.scene.preprocess import PreprocessConfig, preprocess
from goirl_ref.scene.synthetic import make_scenarios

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


def timed(fn):
    """(wall seconds, CPU seconds of this process) of one call."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def run(reps, threads, n_scenes):
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(threads)
    twin = load_twin()
    config = SMALL
    rng = np.random.default_rng(0)
    scenes = [preprocess(s, PreprocessConfig()) for s in make_scenarios(rng, n_scenes)]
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
    med = {k: float(np.median(v)) * 1e3 for k, v in times.items()}
    return {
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


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=4)
    args = parser.parse_args()
    result = run(args.reps, args.threads, args.batch)
    med, sizes = result["median_ms"], result["setting"]["sizes"]
    print(f"stage 1 (SMALL, {result['n_params']} parameters), B = {args.batch} synthetic scenes "
          f"({sizes['agents']} agents, {sizes['lane_nodes']} lane nodes, {sizes['da_nodes']} DA nodes, "
          f"{sizes['da_edges']} DA edges), {args.threads} thread(s), median of {args.reps}")
    print(f"  train step  numpy {med['numpy']:8.1f} ms  torch {med['torch']:8.1f} ms  "
          f"ratio {result['ratio_numpy_over_torch']:.2f}  ({result['scenes_per_s']['numpy']:.1f} scenes/s numpy, "
          f"{result['scenes_per_s']['torch']:.1f} torch)")
    print(f"  CPU time    numpy {med['numpy_cpu']:8.1f} ms  torch {med['torch_cpu']:8.1f} ms  "
          f"ratio {result['ratio_cpu_time']:.2f}  (less sensitive to other load on the machine)")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
