"""Benchmark: what a training step costs per config, and how training spreads over processes and machines.

For each config of ``GoIRLConfig.named`` (``small_da2``, ``small``, ``paper``), each stage in a child
process of its own (so the peak resident memory, ``ru_maxrss``, is that stage's alone):

* stage 1: a training step, ``collate`` + ``stage1_loss`` (forward, MaxEnt NLL, backward) on B synthetic
  scenes (``scene.synthetic.make_scenarios``, preprocessed with the config's ``PreprocessConfig``);
* stage 2: a training step, ``model.stage2_loss_and_grads`` (L = the config's ``n_plans_train`` plans
  sampled from the stage-1 policy, forward, Eq. 12, backward) on the same scenes' frozen stage-1 outputs;

the median of ``--reps`` steps after a warm-up (wall and CPU seconds), and the peak RSS after setup
(imports, scenes, parameters) and after the steps. Then, side by side in this process, the training
throughput of stage 1 (the stage ``--workers`` shares) on 2 B scenes per step, per config: in one
process (``parallel_loss_and_grads`` with 1 worker), over 2 loky workers (this machine), and over a
``distributed.LocalCluster`` on the loopback with 1 and with 2 worker processes (1 thread each) through
joblib's dask backend, the path of ``--backend dask --scheduler ...``; efficiency at 2 workers =
throughput(2) / (2 throughput(1)). BLAS is pinned to one thread everywhere.

From those figures, the wall time of the paper's training run (205,942 Argoverse training sequences,
batch 256, Sec. 4.1; ``--epochs`` per stage: the paper states none, 36 is LaneGCN's schedule) on one
2-core machine and on N such machines, under the model printed with the table (docs/scale.md).

    python benchmarks/bench_scale.py --out benchmarks/results [--quick] [--doc docs/scale.md]

``--quick``: B = 1, one rep, the throughput on 2 scenes, for a check that the script works (minutes).
Writes OUT/bench_scale.json and OUT/bench_scale.md; ``--doc FILE`` also puts the markdown between the
markers ``<!-- bench_scale:begin -->`` and ``<!-- bench_scale:end -->`` of FILE. ``--render JSON`` measures
nothing and writes the markdown of a saved bench_scale.json.
"""
import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import textwrap
import time
import warnings
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ("small_da2", "small", "paper")
PAPER_RUN = {"train_sequences": 205_942, "batch": 256}      # Argoverse 1 training split and batch, Sec. 4.1
MARKERS = ("<!-- bench_scale:begin -->", "<!-- bench_scale:end -->")
GBIT = 1e9 / 8                                             # bytes per second of a 1 Gbit/s link


# ------------------------------------------------------------------------------------ shared set-up

def make_scenes(config_name: str, n_scenes: int, seed: int = 0):
    """(GoIRLConfig, n_scenes SceneInputs) preprocessed with the config's PreprocessConfig."""
    from goirl_ref.model import GoIRLConfig
    from goirl_ref.scene.preprocess import preprocess
    from goirl_ref.scene.synthetic import make_scenarios
    config = GoIRLConfig.named(config_name)
    scenarios = make_scenarios(np.random.default_rng(seed), n_scenes)
    return config, [preprocess(s, config.preprocess) for s in scenarios]


def peak_rss_mb() -> float:
    """This process's peak resident set size so far, MB (Linux reports ``ru_maxrss`` in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timed(fn):
    """(wall seconds, CPU seconds of this process) of one call."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


# ------------------------------------------------------------------------------------ one stage, one child

def stage_child(config_name: str, stage: int, batch: int, reps: int) -> dict:
    """A training step of ``stage`` (1 or 2) on ``batch`` scenes: median wall / CPU s, peak RSS (MB) after
    set-up and after the steps, parameter count. Runs in a fresh process (``--child``)."""
    from threadpoolctl import threadpool_limits
    from goirl_ref import model
    from goirl_ref.encoder import count_parameters
    config, scenes = make_scenes(config_name, batch)
    params1, params2 = model.init_goirl(np.random.default_rng(0), config)
    grids = (scenes[0].coarse_grid, scenes[0].fine_grid)
    with threadpool_limits(1):
        if stage == 1:
            def step():
                return model.stage1_loss(params1, model.collate(scenes), config.stage1)
            n_params = count_parameters(params1)
        else:
            s1out = model.stage1_outputs(params1, scenes, config)
            gt = model.focal_future(scenes, config.stage2.t_f)[0]
            rng = np.random.default_rng(1)

            def step():
                return model.stage2_loss_and_grads(params2, s1out, gt, grids, config, rng)
            n_params = count_parameters(params2)
        setup_mb = peak_rss_mb()
        step()                                                            # warm-up
        walls, cpus = zip(*(timed(step) for _ in range(reps)))
    return {"config": config_name, "stage": stage, "batch": batch, "reps": reps,
            "step_s": float(np.median(walls)), "step_cpu_s": float(np.median(cpus)),
            "per_scene_s": float(np.median(walls)) / batch, "n_params": int(n_params),
            "peak_rss_setup_mb": setup_mb, "peak_rss_mb": peak_rss_mb(),
            "n_plans_train": config.stage2.n_plans_train}


def run_child(config_name: str, stage: int, batch: int, reps: int) -> dict:
    """``stage_child`` in a fresh Python process (the worktree's package first on the path)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + os.environ.get("PYTHONPATH", "").split(os.pathsep)),
               OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", config_name, str(stage), str(batch), str(reps)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"bench_scale child {config_name} stage {stage} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------ throughput

def stage1_step(params, config, scenes):
    """What a worker computes for its shard: (mean NLL, parts, grads) of stage 1 on ``scenes``."""
    from goirl_ref import model
    loss, grads, _ = model.stage1_loss(params, model.collate(scenes), config)
    return loss, {}, grads


def scenes_per_s(step, n_scenes: int, reps: int) -> float:
    """Median scenes/s of ``step()`` over ``reps`` calls after one warm-up (pool start, imports)."""
    step()
    return n_scenes / float(np.median([timed(step)[0] for _ in range(reps)]))


def local_cluster(n_workers: int):
    """A ``distributed.LocalCluster`` of ``n_workers`` processes, 1 thread each, on 127.0.0.1, no dashboard."""
    import distributed
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Port 8787 is already in use")
        return distributed.LocalCluster(n_workers=n_workers, processes=True, threads_per_worker=1, host="127.0.0.1",
                                        dashboard_address=None, timeout=120)


def throughput(config_name: str, n_scenes: int, reps: int) -> dict:
    """Stage-1 training throughput (scenes/s) on ``n_scenes`` per step: 1 process, 2 loky workers, a local
    Dask cluster of 1 and of 2 workers (dask: every shard on the cluster)."""
    from threadpoolctl import threadpool_limits
    from goirl_ref import model
    from goirl_ref.parallel import joblib_backend, parallel_loss_and_grads
    config, scenes = make_scenes(config_name, n_scenes)
    params = model.init_goirl(np.random.default_rng(0), config)[0]
    fn = partial(stage1_step, params, config.stage1)
    out = {}
    with threadpool_limits(1):
        out["one_process"] = scenes_per_s(lambda: parallel_loss_and_grads(fn, scenes, 1), n_scenes, reps)
        out["loky_2"] = scenes_per_s(lambda: parallel_loss_and_grads(fn, scenes, 2), n_scenes, reps)
        for n_workers in (1, 2):
            with local_cluster(n_workers) as cluster, joblib_backend("dask", cluster.scheduler_address) as backend:
                out[f"dask_{n_workers}"] = scenes_per_s(
                    lambda: parallel_loss_and_grads(fn, scenes, 2, backend=backend), n_scenes, reps)
    out["efficiency_loky_2"] = out["loky_2"] / (2 * out["one_process"])
    out["efficiency_dask_2"] = out["dask_2"] / (2 * out["dask_1"])
    return out


# ------------------------------------------------------------------------------------ the wall-time model

def wall_time_model(stages: dict, tp: dict, epochs: int, machines, bandwidth: float) -> dict:
    """Hours of the paper's run per config: on one 2-core machine (2 loky workers) and on N machines of 2
    workers each (Dask), from the measured per-scene step costs and the 2-worker efficiency.

    Per stage s (1, 2) with per-scene cost c_s (one process) and P_s parameters, per step of b = 256 scenes:
        compute  = b c_s / (W e)               W = 2 N workers, e = Dask efficiency at 2 workers
        exchange = W * 2 * 8 P_s / bandwidth    parameters out to, float64 gradients back from, every worker
                                                through the client's link (one machine: loky, e measured)
    and steps = epochs * ceil(205942 / 256) per stage. The step time is smallest at
    W* = sqrt(b c_s bandwidth / (16 P_s e)) workers ("best W")."""
    steps = epochs * -(-PAPER_RUN["train_sequences"] // PAPER_RUN["batch"])
    b = PAPER_RUN["batch"]
    out = {}
    for name in stages:
        cost = {s: stages[name][s]["per_scene_s"] for s in (1, 2)}
        n_par = {s: stages[name][s]["n_params"] for s in (1, 2)}
        e_loky, e_dask = tp[name]["efficiency_loky_2"], tp[name]["efficiency_dask_2"]
        row = {"one_process_h": steps * b * sum(cost.values()) / 3600,
               "one_machine_h": steps * b * sum(cost.values()) / (2 * e_loky) / 3600}
        for n in machines:
            workers = 2 * n
            per_step = sum(b * cost[s] / (workers * e_dask) + workers * 2 * 8 * n_par[s] / bandwidth for s in (1, 2))
            row[f"machines_{n}_h"] = steps * per_step / 3600
            row[f"machines_{n}_exchange_share"] = sum(workers * 16 * n_par[s] / bandwidth for s in (1, 2)) / per_step
        row["best_workers"] = {s: float(np.sqrt(b * cost[s] * bandwidth / (16 * n_par[s] * e_dask))) for s in (1, 2)}
        out[name] = row
    return {"steps_per_stage": steps, "epochs": epochs, "bandwidth_bytes_per_s": bandwidth, "rows": out}


def wrap(text: str) -> str:
    """A paragraph in lines of at most 110 characters (the tables stay one row a line)."""
    return textwrap.fill(text, width=110, break_on_hyphens=False, break_long_words=False)


def load_result(path) -> dict:
    """A bench_scale.json back as ``run`` made it (JSON turned the stage numbers into strings)."""
    result = json.loads(Path(path).read_text())
    result["stages"] = {name: {int(st): row for st, row in rows.items()} for name, rows in result["stages"].items()}
    result["model"]["rows"] = {name: {**row, "best_workers": {int(st): w for st, w in row["best_workers"].items()}}
                               for name, row in result["model"]["rows"].items()}
    return result


def markdown(result: dict) -> str:
    """The tables docs/scale.md includes: step costs, throughput, the paper run's wall time."""
    s, tp, m = result["stages"], result["throughput"], result["model"]
    machine = result["machine"]
    quick = " (**--quick**: B = 1, one rep; a check that the script runs, not a measurement)" if result["quick"] else ""
    lines = [wrap(f"Measured by `{result['command']}` on {machine['cpus']} CPUs ({machine['processor']}, numpy "
                  f"{machine['numpy']}), load average {result['load_average'][0]:.2f} at the start and "
                  f"{result['load_average_end'][0]:.2f} at the end{quick}."), "",
             "| config | stage | params | B | step s (wall) | step s (CPU) | s / scene | peak RSS MB (set-up / step) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name in s:
        for st in (1, 2):
            r = s[name][st]
            lines.append(f"| {name} | {st}{' (L = ' + str(r['n_plans_train']) + ')' if st == 2 else ''} | "
                         f"{r['n_params']:,} | {r['batch']} | {r['step_s']:.2f} | {r['step_cpu_s']:.2f} | "
                         f"{r['per_scene_s']:.3f} | {r['peak_rss_setup_mb']:.0f} / {r['peak_rss_mb']:.0f} |")
    lines += ["", wrap(f"Stage-1 training throughput, scenes/s ({result['throughput_scenes']} scenes per step, 2 "
                       "shards on the pools; efficiency = throughput(2) / (2 throughput(1))):"), "",
              "| config | 1 process | loky 2 workers | efficiency | Dask 1 worker | Dask 2 workers | efficiency |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for name, r in tp.items():
        lines.append(f"| {name} | {r['one_process']:.2f} | {r['loky_2']:.2f} | {r['efficiency_loky_2']:.2f} | "
                     f"{r['dask_1']:.2f} | {r['dask_2']:.2f} | {r['efficiency_dask_2']:.2f} |")
    machines = result["machines"]
    lines += ["", wrap(f"The paper's run ({PAPER_RUN['train_sequences']:,} sequences, batch {PAPER_RUN['batch']}, "
                       f"{m['epochs']} epochs per stage = {m['steps_per_stage']:,} steps per stage), hours, from the "
                       f"rows above (link {m['bandwidth_bytes_per_s'] * 8 / 1e9:g} Gbit/s; in brackets the share of a "
                       "step spent exchanging parameters and gradients):"), "",
              "| config | 1 process | 1 machine, 2 loky workers | "
              + " | ".join(f"Dask, {n} x 2 workers" for n in machines) + " | best W (stage 1 / 2) |",
              "|---|---:|---:|" + "---:|" * len(machines) + "---:|"]
    for name, r in m["rows"].items():
        lines.append(f"| {name} | {r['one_process_h']:,.0f} | {r['one_machine_h']:,.0f} | "
                     + " | ".join(f"{r[f'machines_{n}_h']:,.0f} ({100 * r[f'machines_{n}_exchange_share']:.0f} %)"
                                  for n in machines)
                     + f" | {r['best_workers'][1]:.0f} / {r['best_workers'][2]:.0f} |")
    return "\n".join(lines) + "\n"


def put_in_doc(doc: Path, text: str) -> None:
    """Replace what lies between the two MARKERS of ``doc`` with ``text``."""
    body = doc.read_text()
    begin, end = body.find(MARKERS[0]), body.find(MARKERS[1])
    if begin < 0 or end < begin:
        raise ValueError(f"bench_scale: {doc} has no {MARKERS[0]} ... {MARKERS[1]} block")
    doc.write_text(body[:begin + len(MARKERS[0])] + "\n" + text + body[end:])


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        name, stage, batch, reps = sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
        print(json.dumps(stage_child(name, stage, batch, reps)))
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for bench_scale.json / bench_scale.md")
    parser.add_argument("--quick", action="store_true", help="B = 1, one rep: a check that the script runs")
    parser.add_argument("--batch", type=int, default=4, help="scenes per timed step (default 4, RunSettings')")
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=CONFIGS)
    parser.add_argument("--epochs", type=int, default=36, help="epochs per stage of the paper's run (it states none)")
    parser.add_argument("--machines", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--bandwidth-gbit", type=float, default=1.0, help="link of the client to the workers")
    parser.add_argument("--doc", type=Path, default=None, help="a markdown file with the bench_scale markers")
    parser.add_argument("--render", type=Path, default=None, metavar="JSON",
                        help="measure nothing: write the markdown of a saved bench_scale.json (to --out, --doc)")
    args = parser.parse_args()
    if args.render is not None:
        write(markdown(load_result(args.render)), None, args.out, args.doc)
        return
    batch, reps = (1, 1) if args.quick else (args.batch, args.reps)
    tp_scenes = 2 if args.quick else 2 * args.batch
    load_start = os.getloadavg()
    stages = {name: {st: run_child(name, st, batch, reps) for st in (1, 2)} for name in args.configs}
    for name in args.configs:
        print(f"{name}: " + ";  ".join(f"stage {st} {stages[name][st]['step_s']:.2f} s / step of {batch}, peak "
                                       f"{stages[name][st]['peak_rss_mb']:.0f} MB" for st in (1, 2)), flush=True)
    tp = {name: throughput(name, tp_scenes, reps) for name in args.configs}
    result = {"command": "python benchmarks/bench_scale.py " + " ".join(sys.argv[1:]), "quick": args.quick,
              "load_average": load_start, "stages": stages, "throughput": tp, "throughput_scenes": tp_scenes,
              "machines": args.machines,
              "model": wall_time_model(stages, tp, args.epochs, args.machines, args.bandwidth_gbit * GBIT),
              "machine": {"python": platform.python_version(), "numpy": np.__version__, "cpus": os.cpu_count(),
                          "processor": platform.processor() or platform.machine()}}
    result["load_average_end"] = os.getloadavg()
    write(markdown(result), result, args.out, args.doc)


def write(text: str, result, out: Path, doc) -> None:
    """Print the markdown; write OUT/bench_scale.md (and OUT/bench_scale.json of a new ``result``) and the
    block of ``doc``."""
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    if result is not None:
        (out / "bench_scale.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "bench_scale.md").write_text(text)
    print(f"wrote {out / 'bench_scale.md'}")
    if doc is not None:
        put_in_doc(doc, text)
        print(f"updated {doc}")


if __name__ == "__main__":
    main()
