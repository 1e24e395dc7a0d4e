"""Benchmark: the MaxEnt IRL inner loop in NumPy (goirl_ref.irl) vs the same algorithm in torch.

Value iteration + expected SVF + plan sampling at the paper's sizes (Sec. 4.1): B = 16 scenarios,
a 25 x 25 grid, n_iters = horizon = 25, L = 600 plans per scenario. The torch side is the same
algorithm written with torch ops (CPU, float64, inference mode, torch's default thread count): the
action-major flat layout (``goirl_ref.irl.mdp``), the transition as slab adds into a preallocated Q, a
max-shifted log-sum-exp over the 9 actions, the forward SVF with the same slabs, inverse-CDF sampling
with one uniform draw per plan and step (torch's own ``cumsum`` / ``index_select`` / compare-and-sum,
its fastest spelling).
Both sides run in the same process, interleaved (the order rotates every repetition), torch once with
1 thread and once with its default thread count; the median is reported and the ratio is taken
against the faster torch setting.

    pip install -e . && python benchmarks/bench_irl.py [--reps 9] [--time-dependent] [--quick] [--json PATH]
        [--doc docs/benchmarks.md]
    python benchmarks/bench_irl.py --render benchmarks/results/bench_irl.json [--doc docs/benchmarks.md]

Prints the NumPy / torch time ratio per part and in total (wall time against the faster torch setting,
and CPU time of the calling thread against single-threaded torch, which is the stable figure on a
loaded machine) and writes benchmarks/results/bench_irl.json (``--json``) with the command, date, CPU
model, cores and load average at the start and end. ``--doc FILE`` also writes the tables and that line
between ``<!-- bench:irl -->`` and ``<!-- /bench:irl -->`` of FILE; ``--render JSON`` measures nothing and
writes the block of a saved result. ``--quick`` (one rep) is a check that the script runs, and its block
says so.
"""
import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from goirl_ref.irl import END, expected_svf, sample_plans, shift_maps, soft_value_iteration
from goirl_ref.irl.mdp import flat_shift

from bench_common import add_result_args, measure_or_load, provenance_line, publish

RESULTS = Path(__file__).resolve().parent / "results" / "bench_irl.json"


# ---------------------------------------------------------------------------------------------
# the torch twin (same algorithm as goirl_ref.irl, written with torch ops)
# ---------------------------------------------------------------------------------------------

def make_torch_side(torch):
    """The torch twin: value_iteration, svf, sample with the same algorithm and the same action-major
    flat layout as goirl_ref.irl (``mdp`` docstring), written with torch ops."""

    def slabs_for(batch, height, width):
        maps = shift_maps(height, width)
        size = batch * height * width
        return [flat_shift(o, size) + (r, c) for o, r, c in zip(maps.offset, maps.edge_row, maps.edge_col)]

    def soft_max_over_actions(q, exp_out, normalise=True):
        q_max = q.amax(dim=0)
        torch.sub(q, q_max, out=exp_out)
        exp_out.exp_()
        total = exp_out.sum(dim=0)
        if normalise:
            exp_out.div_(total)
        return q_max + total.log()

    def value_iteration(reward, goal_reward, n_iters, time_dependent):
        batch, height, width = reward.shape
        slabs = slabs_for(batch, height, width)
        reward = reward.reshape(-1)
        goal_reward = goal_reward.reshape(-1)
        size = reward.numel()

        def backup(v_next, q_out):
            for a, (src, dst, row, col) in enumerate(slabs):
                torch.add(reward[src], v_next[dst], out=q_out[a, src])
                plane = q_out[a].view(batch, height, width)
                if row is not None:
                    plane[:, row, :] = -float("inf")
                if col is not None:
                    plane[:, :, col] = -float("inf")

        if time_dependent:
            q = torch.full((n_iters, 9, size), -float("inf"), dtype=torch.float64)
            v = torch.empty((n_iters, size), dtype=torch.float64)
            policy = torch.empty_like(q)
            q[:, END] = goal_reward
            v[-1] = goal_reward
            policy[-1] = 0.0
            policy[-1, END] = 1.0
            for t in range(n_iters - 2, -1, -1):
                backup(v[t + 1], q[t])
                v[t] = soft_max_over_actions(q[t], policy[t])
            grids = (n_iters, 9, batch, height, width)
            return q.view(grids).movedim(1, 2), v.view(n_iters, batch, height, width), policy.view(grids).movedim(1, 2)
        q = torch.full((9, size), -float("inf"), dtype=torch.float64)
        q[END] = goal_reward
        policy = torch.empty_like(q)
        v = None
        for i in range(n_iters):
            if v is not None:
                backup(v, q)
            v = soft_max_over_actions(q, policy, normalise=(i == n_iters - 1))
        grids = (9, batch, height, width)
        return q.view(grids).movedim(0, 1), v.view(batch, height, width), policy.view(grids).movedim(0, 1)

    def flat(policy):
        moved = policy.movedim(-3, -4).contiguous()                       # no copy for our own views
        return moved.reshape(moved.shape[:-3] + (-1,))

    def svf(policy, start, horizon):
        time_dependent = policy.dim() == 5
        batch, height, width = policy.shape[-4], policy.shape[-2], policy.shape[-1]
        size = batch * height * width
        slabs = slabs_for(batch, height, width)
        flat_policy = flat(policy)
        visits = torch.zeros(size, dtype=torch.float64)
        goal_visits = torch.zeros_like(visits)
        moving_total = torch.zeros_like(visits)
        mass = torch.zeros_like(visits)
        mass[(torch.arange(batch) * height + start[:, 0]) * width + start[:, 1]] = 1.0
        flow = torch.empty((9, size), dtype=torch.float64)
        for t in range(horizon - 1):
            pi = flat_policy[t] if time_dependent else flat_policy
            torch.mul(pi, mass, out=flow)
            if time_dependent:
                goal_visits += flow[END]
                visits += mass - flow[END]
            else:
                moving_total += mass
            mass.zero_()
            for a, (src, dst, _, _) in enumerate(slabs):
                mass[dst] += flow[a, src]
        if not time_dependent:
            visits = moving_total * flat_policy[:END].sum(dim=0)
            goal_visits = moving_total * flat_policy[END]
        goal_visits += mass
        return visits.view(batch, height, width), goal_visits.view(batch, height, width)

    def sample(policy, start, horizon, n_samples, generator):
        time_dependent = policy.dim() == 5
        batch, height, width = policy.shape[-4], policy.shape[-2], policy.shape[-1]
        next_index = torch.from_numpy(shift_maps(height, width).next_index.copy())
        flat_policy = flat(policy)
        n_plans = batch * n_samples
        row_offset = torch.repeat_interleave(torch.arange(batch) * (height * width), n_samples)
        state = torch.repeat_interleave(start[:, 0] * width + start[:, 1], n_samples)
        plan = torch.empty((n_plans, horizon), dtype=torch.int64)
        plan[:, 0] = state
        lengths = torch.ones(n_plans, dtype=torch.int64)
        ended = torch.zeros(n_plans, dtype=torch.bool)
        cdf = None if time_dependent else torch.cumsum(flat_policy[:END].T, dim=1)
        for t in range(horizon - 1):
            if time_dependent:
                cdf = torch.cumsum(flat_policy[t, :END].T, dim=1)
            u = torch.rand(n_plans, generator=generator, dtype=torch.float64)
            action = (cdf.index_select(0, row_offset + state) <= u[:, None]).sum(dim=1)
            action = torch.where(ended, END, action)
            ended |= action == END
            state = next_index[state, action]
            lengths += ~ended
            plan[:, t + 1] = state
        plan = plan.view(batch, n_samples, horizon)
        return torch.stack([plan // width, plan % width], dim=-1), lengths.view(batch, n_samples)

    return value_iteration, svf, sample


# ---------------------------------------------------------------------------------------------

def timed(fn, *args):
    """(output, (wall seconds, CPU seconds of this thread)). On a shared machine the thread's CPU time
    is the robust figure: it does not count time the process waited for a core."""
    wall, cpu = time.perf_counter(), time.thread_time()
    out = fn(*args)
    return out, (time.perf_counter() - wall, time.thread_time() - cpu)


def run(reps=9, batch=16, size=25, horizon=25, n_samples=600, time_dependent=False, seed=0):
    """Time the three parts on both sides; returns the JSON-able result dict."""
    import torch

    rng = np.random.default_rng(seed)
    reward = -3.0 * rng.random((batch, size, size))     # logsigmoid-style rewards (<= 0)
    goal_reward = -1.0 * rng.random((batch, size, size))
    start = np.full((batch, 2), size // 2, dtype=np.int64)
    t_reward, t_goal, t_start = torch.from_numpy(reward), torch.from_numpy(goal_reward), torch.from_numpy(start)
    t_vi, t_svf, t_sample = make_torch_side(torch)
    generator = torch.Generator().manual_seed(seed)
    default_threads = torch.get_num_threads()

    # the two sides compute the same policy and SVF
    with torch.inference_mode():
        vi = soft_value_iteration(reward, goal_reward, horizon, time_dependent=time_dependent)
        _, _, t_policy = t_vi(t_reward, t_goal, horizon, time_dependent)
        np.testing.assert_allclose(vi.policy, t_policy.numpy(), rtol=1e-12, atol=1e-300)
        svf = expected_svf(vi.policy, start, horizon)
        t_svf_out = t_svf(t_policy, t_start, horizon)
        np.testing.assert_allclose(svf[0], t_svf_out[0].numpy(), rtol=1e-10, atol=1e-14)

    def numpy_side():
        vi, a = timed(lambda: soft_value_iteration(reward, goal_reward, horizon, time_dependent=time_dependent))
        _, b = timed(expected_svf, vi.policy, start, horizon)
        _, c = timed(sample_plans, vi.policy, start, horizon, n_samples, rng)
        return a, b, c

    def torch_side(threads):
        def side():
            torch.set_num_threads(threads)
            (_, _, policy), a = timed(t_vi, t_reward, t_goal, horizon, time_dependent)
            _, b = timed(t_svf, policy, t_start, horizon)
            _, c = timed(t_sample, policy, t_start, horizon, n_samples, generator)
            return a, b, c
        return side

    sides = {"numpy": numpy_side, "torch_1_thread": torch_side(1)}
    if default_threads > 1:
        sides[f"torch_{default_threads}_threads"] = torch_side(default_threads)
    parts = ("value_iteration", "svf", "sampling")
    times = {name: [] for name in sides}
    with torch.inference_mode():
        for rep in range(reps + 1):                      # the first repetition is a warm-up
            names = list(sides)
            for name in names[rep % len(names):] + names[:rep % len(names)]:   # rotate the order
                times[name].append(sides[name]())
    torch.set_num_threads(default_threads)

    result = {"setting": {"batch": batch, "grid": [size, size], "n_iters": horizon, "horizon": horizon,
                          "n_samples": n_samples, "time_dependent": time_dependent, "reps": reps,
                          "dtype": "float64",
                          "statistic": "median over reps (after 1 warm-up) of wall time and of the "
                                       "calling thread's CPU time"},
              "machine": {"python": platform.python_version(), "numpy": np.__version__,
                          "torch": torch.__version__, "torch_default_threads": default_threads,
                          "cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                          "load_average_1min": os.getloadavg()[0]},
              "median_ms": {}, "median_cpu_ms": {}}
    for name, rows in times.items():
        rows = np.array(rows[1:]) * 1e3                                     # reps, 3 parts, (wall, cpu)
        for key, k in (("median_ms", 0), ("median_cpu_ms", 1)):
            if k == 1 and name.startswith("torch_") and not name.startswith("torch_1_"):
                continue                                    # worker threads' CPU is not in thread_time
            result[key][name] = {**{p: float(np.median(rows[:, i, k])) for i, p in enumerate(parts)},
                                 "total": float(np.median(rows[:, :, k].sum(axis=1)))}
    # the ratio is taken against the faster torch configuration (by total wall time)
    torch_names = [n for n in times if n != "numpy"]
    best = min(torch_names, key=lambda n: result["median_ms"][n]["total"])
    result["torch_reference"] = best
    result["ratio_numpy_over_torch"] = {p: result["median_ms"]["numpy"][p] / result["median_ms"][best][p]
                                        for p in parts + ("total",)}
    result["cpu_ratio_numpy_over_torch_1_thread"] = {
        p: result["median_cpu_ms"]["numpy"][p] / result["median_cpu_ms"]["torch_1_thread"][p]
        for p in parts + ("total",)}
    return result


BLOCK = "irl"               # docs/benchmarks.md: <!-- bench:irl --> ... <!-- /bench:irl -->
VARIANTS = ("stationary", "time_dependent")
PARTS = ("value_iteration", "svf", "sampling", "total")


def markdown(results: dict) -> str:
    """The block of docs/benchmarks.md: per variant, each part's wall time on every side, the NumPy / torch
    wall ratio (against the faster torch setting) and the CPU-time ratio against torch on 1 thread; and
    the provenance line. From ``main``'s result (or a saved bench_irl.json)."""
    lines = [provenance_line(results.get("provenance"))]
    for name in (v for v in VARIANTS if v in results):
        result = results[name]
        st, wall, cpu = result["setting"], result["median_ms"], result["median_cpu_ms"]
        sides = list(wall)
        lines += ["", f"{name.replace('_', '-')} value iteration: B = {st['batch']}, "
                      f"{st['grid'][0]} x {st['grid'][1]}, n_iters = horizon = {st['horizon']}, "
                      f"L = {st['n_samples']} plans per scene, median of {st['reps']}; wall ratio against {result['torch_reference'].replace('_', ' ')} (the faster "
                      "torch setting), CPU time of the calling thread against torch on 1 thread:", "",
                  "| part | " + " | ".join(f"{'NumPy' if s == 'numpy' else s.replace('_', ' ')}, wall (ms)"
                                           for s in sides)
                  + " | NumPy / torch, wall | NumPy, CPU (ms) | torch 1 thread, CPU (ms) | NumPy / torch, CPU |",
                  "|---|" + "---:|" * (len(sides) + 4)]
        for part in PARTS:
            lines.append(f"| {part.replace('_', ' ')} | " + " | ".join(f"{wall[s][part]:.2f}" for s in sides)
                         + f" | {result['ratio_numpy_over_torch'][part]:.2f} | {cpu['numpy'][part]:.2f} | "
                           f"{cpu['torch_1_thread'][part]:.2f} | "
                           f"{result['cpu_ratio_numpy_over_torch_1_thread'][part]:.2f} |")
    return "\n".join(lines) + "\n"


def report(results: dict) -> None:
    """Print the result as the script always has."""
    for name in (v for v in VARIANTS if v in results):
        result = results[name]
        setting = result["setting"]
        print(f"{name}: B={setting['batch']}, {setting['grid'][0]}x{setting['grid'][1]}, "
              f"n_iters = horizon = {setting['horizon']}, L={setting['n_samples']}, median of {setting['reps']}, "
              f"load average {result['machine']['load_average_1min']:.1f} on {result['machine']['cpu_count']} cores")
        sides = list(result["median_ms"])
        print("  " + f"{'wall ms':16s}" + "".join(f"{s:>20s}" for s in sides) + f"{'numpy/torch':>14s}"
              + f"{'| CPU ms: numpy':>16s}{'torch_1_thread':>16s}{'ratio':>8s}")
        for p, ratio in result["ratio_numpy_over_torch"].items():
            cpu = result["median_cpu_ms"]
            print("  " + f"{p:16s}" + "".join(f"{result['median_ms'][s][p]:20.2f}" for s in sides)
                  + f"{ratio:14.2f}" + f"{cpu['numpy'][p]:16.2f}{cpu['torch_1_thread'][p]:16.2f}"
                  + f"{result['cpu_ratio_numpy_over_torch_1_thread'][p]:8.2f}")
        print(f"  wall-time ratio against {result['torch_reference']} (the faster torch setting)")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=9)
    parser.add_argument("--time-dependent", action="store_true", help="also time the exact finite-horizon variant")
    parser.add_argument("--quick", action="store_true", help="--reps 1: a check that the script runs")
    add_result_args(parser, RESULTS, BLOCK)
    args = parser.parse_args(argv)
    reps = 1 if args.quick else args.reps

    def measure():
        results = {"stationary": run(reps=reps)}
        if args.time_dependent:
            results["time_dependent"] = run(reps=reps, time_dependent=True)
        return results
    results = measure_or_load(args, "bench_irl.py", argv, measure, report)
    publish(args, BLOCK, markdown(results))


if __name__ == "__main__":
    main()
