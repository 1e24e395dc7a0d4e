"""docs/results.md's tables from an empty folder: one `generate`, one `run` per training seed, mean +- spread.

The data is generated once, `run` trains and evaluates once per training seed, and every metric of
every method is aggregated over the seeds.

    python benchmarks/readme_results.py --out DIR [--seeds 0 1 2] [--data-seed 0] [--jobs 3] [--fast]
        [--focal-mix real] [--real-maps PATH --real-map-share F] [--real-logs DIR]

Steps (each is the documented command, run in this process or, with ``--jobs``, in a child process; the
run folders are DIR/runs/seed_<k>):

    python -m goirl_ref generate --out DIR/data --seed <data seed> [--focal-mix ...] [--real-maps ...]
    python -m goirl_ref run --data DIR/data --run DIR/runs/seed_<k> --seed <k>      for every seed k

The data seed is one setting: every training seed trains on the same generated data, so the spread is
the spread over training seeds (initialisation, batch order, plan sampling) alone. Resumable: a seed
whose ``results/results.json`` exists is not rerun (its wall time is kept from when it ran, in
DIR/readme_results_steps.json), and ``generate`` resumes (refusing a folder made by other code).
``--jobs N`` runs up to N seeds at once, each as its own ``python -m goirl_ref run`` process (one BLAS
thread each; its output goes to DIR/runs/seed_<k>.log), so a 2-core machine trains two or three seeds
side by side; each seed's wall time and load are recorded as measured, under the load the others make.
``--real-logs DIR`` adds ``python -m goirl_ref evaluate-real`` of every seed's run on those Argoverse 2
sensor logs and the real-track tables.

``--synthetic-reference`` (for a run whose traffic is not the generator's default, e.g. ``--focal-mix
real``) adds the model the mix has to stay level with: the same data seed generated with the default
traffic (every focal car moving, the six synthetic layouts), on which every training seed trains GoIRL
alone and both that synthetic-only model and the seed's README model are scored on its test split:

    python -m goirl_ref generate --out DIR/data_synthetic --seed <data seed>
    python -m goirl_ref train --stage 1 --data DIR/data_synthetic --run DIR/runs_synthetic/seed_<k> --seed <k>
    python -m goirl_ref train --stage 2 --data DIR/data_synthetic --run DIR/runs_synthetic/seed_<k> --seed <k>
    python -m goirl_ref evaluate --data DIR/data_synthetic --run DIR/runs_synthetic/seed_<k> --seed <k>
    python -m goirl_ref evaluate --data DIR/data_synthetic --run DIR/runs/seed_<k> --out DIR/runs/seed_<k>/results_synthetic --seed <k>

The test split of the README run is also split by the focal car's observed history
(``real_eval.history_subsets``, the rule of the real-track tables: moving / stationary windows).

With ``--docs`` the results go into README.md's headline block and docs/results.md's dataset-run block,
and the generated data's realism comparison (test split beside the real logs) into docs/data.md's
realism block and docs/figures/realism.png.

Writes DIR/readme_results.md (the markdown for docs/results.md: data fingerprints, commands, git commit,
package versions, CPU, cores, load average, wall time per step, the main and barricade tables with
mean +- sample standard deviation and min-max over the seeds) and DIR/readme_results.json (the same
numbers, plus every per-seed value). ``--fast`` uses the demo's sizes (96 / 16 / 32 scenes, 20 steps
per training): a check of the tooling, not the documented numbers.

The +- over seeds says nothing about the sampling error of the test scenes, so beside it stands a
"GoIRL - method" table: each scene's metric (minFDE6, MR6, brier-minFDE6, from every seed's
``per_scene.npz``) is averaged over the seeds, then ``metrics.paired_bootstrap`` resamples clusters of
scenes (``metrics.cluster_of``: the synthetic traffic run, the real vehicle) for the mean difference and
its 95 % interval; printed beside it, the sample standard deviation over the seeds of each seed's own
mean difference. The real-track tables get the same for all windows and each history subset.
"""
import argparse
import json
import os
import platform
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np

from goirl_ref.experiments import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED
from goirl_ref.metrics import PER_SCENE_KEYS, cluster_of, interval_cell, load_per_scene, paired_differences
from goirl_ref.real_eval import SUBSET_RULES, history_subsets
from goirl_ref.scene.npz import load_generated_split

from bench_common import cpu_model, load_average, write_doc_block

REPO = Path(__file__).resolve().parents[1]
MAIN_COLUMNS = (("minADE6", "k6", "min_ade"), ("minFDE6", "k6", "min_fde"), ("MR6", "k6", "miss"),
                ("brier-minFDE6", "k6", "brier_min_fde"), ("Brier6", "k6", "brier"), ("minFDE1", "k1", "min_fde"),
                ("spread6", "k6", "spread"))
BARRICADE_COLUMNS = (("mass entering, before", "mass_before"), ("mass entering, after", "mass_after"),
                     ("relative drop", "relative_drop"), ("mass on free routes, before", "mass_remaining_before"),
                     ("mass on free routes, after", "mass_remaining_after"))
FAST = dict(n_train=96, n_val=16, n_test=32, steps=20)
PACKAGES = ("numpy", "scipy", "scikit-learn", "matplotlib", "pyarrow", "threadpoolctl")


# ------------------------------------------------------------------------------------ the machine

def git_commit() -> str:
    def git(*args):
        return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True).stdout.strip()
    commit = git("rev-parse", "HEAD") or "unknown"
    return commit + (" (with uncommitted changes)" if git("status", "--porcelain", "--untracked-files=no") else "")


def versions() -> dict:
    import goirl_ref
    out = {"goirl-ref": goirl_ref.__version__, "python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


# -------------------------------------------------------------------------------------- the steps

def run_step(name: str, argv: list, steps: dict, steps_file: Path, extra=None) -> None:
    """Run ``python -m goirl_ref <argv>`` in this process; record wall time and load in ``steps`` (and
    ``extra(name)``, a dict, when given)."""
    from goirl_ref.__main__ import main as goirl_main
    print(f"== {name}: python -m goirl_ref {' '.join(argv)}", flush=True)
    load0, t0, commit0 = load_average(), time.time(), git_commit()
    code = goirl_main(argv)
    if code:
        raise SystemExit(f"readme_results: step {name} (python -m goirl_ref {' '.join(argv)}) failed with exit "
                         f"code {code}")
    record = dict(command="python -m goirl_ref " + " ".join(argv), seconds=round(time.time() - t0, 1),
                  load_start=load0, load_end=load_average(), finished=time.strftime("%Y-%m-%d %H:%M:%S"),
                  git_commit=commit0,
                  **(extra(name) if extra else {}))
    if argv[0] == "generate" and record.get("written") == 0 and name in steps:
        steps[name]["resume_check_seconds"] = record["seconds"]           # keep the time of the real work
    else:
        steps[name] = record
    steps_file.write_text(json.dumps(steps, indent=1) + "\n")


def run_subprocess(name: str, argv: list, steps: dict, steps_file: Path, log: Path, lock, extra=None) -> None:
    """``run_step`` in a child process (``python -m goirl_ref <argv>``, output to ``log``), for ``--jobs``."""
    command = "python -m goirl_ref " + " ".join(argv)
    print(f"== {name}: {command}  (output: {log})", flush=True)
    load0, t0, commit0 = load_average(), time.time(), git_commit()
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as handle:
        code = subprocess.run([sys.executable, "-m", "goirl_ref", *argv], stdout=handle, stderr=subprocess.STDOUT,
                              cwd=REPO).returncode
    if code:
        raise SystemExit(f"readme_results: step {name} ({command}) failed with exit code {code}; see {log}")
    record = dict(command=command, seconds=round(time.time() - t0, 1), load_start=load0, load_end=load_average(),
                  finished=time.strftime("%Y-%m-%d %H:%M:%S"), parallel_jobs=True, git_commit=commit0,
                  **(extra(name) if extra else {}))
    with lock:
        steps[name] = record
        steps_file.write_text(json.dumps(steps, indent=1) + "\n")
    print(f"== {name}: finished in {record['seconds'] / 60:.1f} min", flush=True)


def run_all(todo, jobs: int, steps: dict, steps_file: Path, extra=None) -> None:
    """Run every ``(name, argv, log)`` of ``todo``: in this process one after the other (``jobs == 1`` or
    a single step), else up to ``jobs`` at once, each in its own child process writing to ``log``."""
    if jobs > 1 and len(todo) > 1:
        import threading
        from concurrent.futures import ThreadPoolExecutor
        lock = threading.Lock()
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(run_subprocess, name, argv, steps, steps_file, log, lock, extra)
                       for name, argv, log in todo]
            for future in futures:
                future.result()
    else:
        for name, argv, _ in todo:
            run_step(name, argv, steps, steps_file, extra=extra)


def stats(values) -> dict:
    """mean, sample standard deviation (None for one value), min, max, n and the values."""
    x = np.asarray(values, dtype=np.float64)
    return dict(mean=float(x.mean()), std=float(x.std(ddof=1)) if len(x) > 1 else None,
                min=float(x.min()), max=float(x.max()), n=len(x), values=x.tolist())


def aggregate_metrics(tables: list) -> dict:
    """{method: {column: stats}} over a list of metric tables ({method: row}; methods in first-seen order)."""
    out = {}
    for method in dict.fromkeys(m for t in tables for m in t):
        rows = [t[method] for t in tables if method in t]
        out[method] = {col: stats([row[k][kk] for row in rows]) for col, k, kk in MAIN_COLUMNS
                       if all(kk in row[k] for row in rows)}
    return out


def aggregate(per_seed: dict) -> dict:
    """``{seed: results.json dict}`` -> {"main": {method: {column: stats}}, "barricade": {...}}."""
    results = list(per_seed.values())
    main, barricade = {}, {}
    for method in dict.fromkeys(m for r in results for m in r["metrics"]):
        rows = [r["metrics"][method] for r in results if method in r["metrics"]]
        main[method] = {col: stats([row[k][key] for row in rows]) for col, k, key in MAIN_COLUMNS}
    for method in dict.fromkeys(m for r in results for m, v in r["barricade"].items()
                                if isinstance(v, dict) and "mass_before" in v):      # the methods' rows
        rows = [r["barricade"][method] for r in results if method in r["barricade"]]
        barricade[method] = {col: stats([row[key] for row in rows]) for col, key in BARRICADE_COLUMNS}
    scenes = stats([r["barricade"].get("n_scenes", 0) for r in results])
    removed = stats([r["barricade"].get("da_nodes_removed_mean", 0.0) for r in results])
    return dict(main=main, barricade=barricade, barricade_scenes=scenes, barricade_removed_nodes=removed)


def seed_bootstrap(paths: list, index=None) -> dict:
    """"GoIRL - method" over the seeds: ``{method: {key: paired_bootstrap dict + seed_std, seed_values}}``.

    ``paths``: one ``per_scene.npz`` per seed (the same scenes in the same order); ``index`` the scenes
    used (default all). Each scene's value is averaged over the seeds, then ``paired_differences`` over
    ``cluster_of`` clusters; ``seed_values`` are the seeds' own mean differences, ``seed_std`` their sample
    standard deviation (None for one seed). Methods missing from a seed are left out; {} without GoIRL.
    """
    loaded = [load_per_scene(p) for p in paths]
    ids = loaded[0][0]
    for path, (other, _) in zip(paths, loaded):
        if other != ids:
            raise ValueError(f"seed_bootstrap: {path} holds other scenes than {paths[0]}")
    idx = np.arange(len(ids)) if index is None else np.asarray(index, dtype=int)
    methods = [m for m in loaded[0][1] if all(m in values for _, values in loaded)]
    stacked = {m: {key: np.stack([values[m][key][idx] for _, values in loaded]) for _, key in PER_SCENE_KEYS}
               for m in methods}                                                    # method -> key -> S, N
    mean = {m: {key: v.mean(axis=0) for key, v in by_key.items()} for m, by_key in stacked.items()}
    differences = paired_differences(mean, [cluster_of(ids[i]) for i in idx], n_boot=BOOTSTRAP_RESAMPLES,
                                     seed=BOOTSTRAP_SEED)
    for method, by_key in differences.items():
        for key, d in by_key.items():
            per_seed = (stacked["GoIRL"][key] - stacked[method][key]).mean(axis=1)            # S
            d.update(seed_values=per_seed.tolist(), seed_std=float(per_seed.std(ddof=1)) if len(per_seed) > 1
                     else None)
    return differences


def history_subset_ids(data: Path) -> dict:
    """``{subset: [scenario ids]}`` of a generated test split by its focal cars' observed history
    (``real_eval.history_subsets``: ``moving`` / ``stationary``; the real-track tables' rule)."""
    ids, hist, valid, dts = [], [], [], []
    for scenario in load_generated_split(data / "test"):
        f, t = scenario.focal_index, scenario.n_observed
        ids.append(scenario.scenario_id)
        hist.append(scenario.positions[f, :t])
        valid.append(scenario.valid[f, :t])
        dts.append(float(np.median(np.diff(scenario.timestamps))))
    masks = history_subsets(np.stack(hist), np.stack(valid), np.array(dts))
    return {name: [i for i, keep in zip(ids, mask) if keep] for name, mask in masks.items()}


def subset_tables(paths: list, subsets: dict) -> tuple:
    """Per history subset, every method's per-scene metrics (``PER_SCENE_KEYS``) averaged over the
    subset's scenes, then ``stats`` over the seeds (``paths``: one ``per_scene.npz`` per seed), and the
    ``seed_bootstrap`` of the subset. Returns ({subset: {"n": scenes, "rows": {method: {column: stats}}}},
    {subset: bootstrap}); subset scenes the runs did not score (dropped by preprocessing) are left out."""
    loaded = [load_per_scene(p) for p in paths]
    order = {i: k for k, i in enumerate(loaded[0][0])}
    values = [v for _, v in loaded]
    methods = [m for m in values[0] if all(m in v for v in values)]
    tables, boot = {}, {}
    for name, members in subsets.items():
        index = np.array([order[i] for i in members if i in order], dtype=int)
        if not len(index):
            continue
        tables[name] = {"n": int(len(index)), "rows": {
            m: {col: stats([v[m][key][index].mean() for v in values]) for col, key in PER_SCENE_KEYS} for m in methods}}
        boot[name] = seed_bootstrap(paths, index)
    return tables, boot


def reference_comparison(mix_paths: list, reference_paths: list, mix_results: list, reference_results: list) -> dict:
    """The README model against the synthetic-only model on the synthetic-only test split: each seed's
    ``results_synthetic`` (the README model) and ``runs_synthetic`` results (the synthetic-only model).

    Returns {"table": {row: {column: stats}} (the two GoIRL rows, then the baselines of the reference's
    results), "difference": paired bootstrap of README GoIRL - synthetic-only GoIRL on the per-scene
    metrics averaged over the seeds (clusters: traffic runs), "reference_sd": the synthetic-only model's
    sample sd over the seeds of minFDE6}."""
    table = {"GoIRL (README model)": aggregate_metrics([{"m": r["metrics"]["GoIRL"]} for r in mix_results])["m"],
             "GoIRL (synthetic-only model)":
                 aggregate_metrics([{"m": r["metrics"]["GoIRL"]} for r in reference_results])["m"]}
    baselines = aggregate_metrics([{k: v for k, v in r["metrics"].items() if not k.startswith(("GoIRL", "BC"))}
                                   for r in reference_results])
    table.update(baselines)
    mix, ref = [load_per_scene(p) for p in mix_paths], [load_per_scene(p) for p in reference_paths]
    ids = mix[0][0]
    for path, (other, _) in zip(mix_paths + reference_paths, mix + ref):
        if other != ids:
            raise ValueError(f"reference_comparison: {path} holds other scenes than {mix_paths[0]}")
    per_scene = {name: {key: np.mean([v["GoIRL"][key] for _, v in runs], axis=0) for _, key in PER_SCENE_KEYS}
                 for name, runs in (("GoIRL", mix), ("GoIRL (synthetic-only model)", ref))}
    difference = paired_differences(per_scene, [cluster_of(i) for i in ids], n_boot=BOOTSTRAP_RESAMPLES,
                                    seed=BOOTSTRAP_SEED)["GoIRL (synthetic-only model)"]
    return dict(table=table, difference=difference, n_scenes=len(ids),
                reference_sd=table["GoIRL (synthetic-only model)"]["minFDE6"]["std"])


def reference_reading(ref: dict) -> str:
    """One sentence: is the README model no worse than the synthetic-only model beyond its seed spread?"""
    a, b = ref["table"]["GoIRL (README model)"]["minFDE6"], ref["table"]["GoIRL (synthetic-only model)"]["minFDE6"]
    gap, sd = a["mean"] - b["mean"], ref["reference_sd"]
    if sd is None:
        return f"README model - synthetic-only model: {gap:+.3f} m minFDE6 (one seed: no spread to hold it to)"
    verdict = "within" if gap <= sd else "beyond"
    return (f"README model - synthetic-only model: {gap:+.3f} m minFDE6 ({interval_cell(ref['difference']['min_fde6'])} "
            f"over traffic runs), {verdict} the synthetic-only model's seed spread ({sd:.3f} m)")


def bootstrap_markdown(differences: dict, unit: str) -> list:
    """The "GoIRL - method" table of ``seed_bootstrap`` and what it resampled (``unit``: the clusters)."""
    if not differences:
        return []
    first = next(iter(next(iter(differences.values())).values()))
    show = lambda d: interval_cell(d) + (f" ± {d['seed_std']:.3f}" if d["seed_std"] is not None  # noqa: E731
                                         else " (1 seed)")
    lines = ["| GoIRL - method | " + " | ".join(c for c, _ in PER_SCENE_KEYS) + " |",
             "|---" * (len(PER_SCENE_KEYS) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(show(row[key]) for _, key in PER_SCENE_KEYS) + " |"
              for name, row in differences.items()]
    return lines + ["", f"Mean difference [95 % interval] of the per-scene metric averaged over the "
                    f"{len(first['seed_values'])} seeds: paired bootstrap over {first['n_clusters']} {unit} "
                    f"({first['n_scenes']} scenes; {first['n_boot']} resamples of the clusters, all scenes of a drawn "
                    f"one); ± the sample standard deviation over the seeds of each seed's mean difference. "
                    f"Negative: GoIRL's error is lower.", ""]


DIAGNOSTICS = ("stage 1: kept step / last", "stage 2: kept step / last", "val demo FDE", "val demo FDE, proposal",
               "test demo FDE", "test demo FDE, proposal", "test demo plan end", "plans entering, before",
               "plans entering, after", "R demonstrated", "R road ahead", "R off road",
               "R blocked, before -> after")                                   # diagnostics() columns


def diagnostics(out: Path, per_seed: dict) -> dict:
    """{variant: {seed: {column: value}}} for every GoIRL variant of every seed's run: the steps the
    stages kept (validation), the decoded-demonstration FDE (plan-following: on validation at the kept
    step, on test; refined and as the proposal before refinement; and the demonstration's last cell,
    what a perfect decoder could reach) and, for ``full``, the barricade's share of sampled plans
    entering the block and the stage-1 reward by cell class (``reward_probe.reward_ordering``).
    Missing figures are None."""
    from goirl_ref.experiments import kept_validation
    table = {}
    for seed, result in per_seed.items():
        run = out / "runs" / f"seed_{seed}"
        s1 = kept_validation(run / "stage1")
        for name, row in result["metrics"].items():
            if "demo" not in row:                                  # not a GoIRL variant
                continue
            ablation = "full" if name == "GoIRL" else name[len("GoIRL ("):-1].replace(" ", "_")
            s2 = kept_validation(run / f"stage2_{ablation}")
            values = dict.fromkeys(DIAGNOSTICS)
            values.update({"stage 1: kept step / last": f"{s1['kept_step']} / {s1['last_step']}",
                           "stage 2: kept step / last": f"{s2['kept_step']} / {s2['last_step']}",
                           "val demo FDE": s2.get("demo_fde"), "val demo FDE, proposal": s2.get("demo_fde_proposal"),
                           "test demo FDE": row["demo"]["demo_fde"],
                           "test demo FDE, proposal": row["demo"].get("demo_fde_proposal"),
                           "test demo plan end": row["demo"]["demo_plan_end"]})
            barricade = result["barricade"].get("GoIRL", {})
            ordering = result["barricade"].get("reward_ordering")
            if ablation == "full" and "plan_share_before" in barricade:
                values["plans entering, before"] = barricade["plan_share_before"]
                values["plans entering, after"] = barricade["plan_share_after"]
            if ablation == "full" and ordering:
                before, after = ordering["before"], ordering.get("after", {})
                values.update({"R demonstrated": before["demonstrated"], "R road ahead": before["road_ahead"],
                               "R off road": before["off_road"],
                               "R blocked, before -> after": f"{before['blocked']:.3f} -> "
                                                             f"{after.get('blocked', float('nan')):.3f}"})
            table.setdefault(name, {})[str(seed)] = values
    return table


def diagnostics_markdown(table: dict) -> list:
    lines = ["Per seed, from the run folders (kept step: picked on validation; demo FDE: the final error of "
             "the decoded demonstration plan, m, after refinement and, 'proposal', before it; demo plan end: "
             "that plan's last cell centre; R: mean stage-1 reward per coarse cell class on the barricade "
             "scenes):", "", "| variant | seed | " + " | ".join(DIAGNOSTICS) + " |",
             "|---" * (len(DIAGNOSTICS) + 2) + "|"]
    show = lambda v: "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))  # noqa: E731
    for name, rows in table.items():
        for seed, values in rows.items():
            lines.append(f"| {name} | {seed} | " + " | ".join(show(values[c]) for c in DIAGNOSTICS) + " |")
    return lines + [""]


def training_markdown(per_seed: dict) -> list:
    """Per seed, every trained method's budget and pick (``experiments.training_record`` in its results
    row): GoIRL's decoder, the agent BC from scratch and the grid BC on the frozen stage 1."""
    lines = ["Per seed, how each trained model was picked (steps trained; kept step: lowest validation "
             "brier-minFDE6; the validation curve):", "",
             "| method | seed | steps trained | kept step / last | val brier-minFDE6 at the kept step | "
             "val brier-minFDE6 by step |", "|---|---|---|---|---|---|"]
    for seed, result in per_seed.items():
        for name, row in result["metrics"].items():
            if "training" in row:
                t = row["training"]
                curve = ", ".join(f"{step}: {value:.3f}" for step, value in t["curve"])
                lines.append(f"| {name} | {seed} | {t['steps']} | {t['kept_step']} / {t['last_step']} | "
                             f"{t['val_brier_min_fde6']:.3f} | {curve} |")
    return lines + [""] if len(lines) > 4 else []


def cell(s: dict, percent=False) -> str:
    f = (lambda v: f"{100 * v:.1f}%") if percent else (lambda v: f"{v:.3f}")
    if s["std"] is None:
        return f"{f(s['mean'])} (1 seed)"
    return f"{f(s['mean'])} ± {f(s['std'])} ({f(s['min'])}-{f(s['max'])})"


def markdown(report: dict) -> str:
    meta, agg = report["meta"], report["tables"]
    fps = meta["data"]["content_fingerprints"]
    n_seeds = len(meta["seeds"])
    lines = ["# README results", "", f"Made by `{meta['command']}`" + (" (--fast: smoke-test sizes, NOT the "
             "README's settings)" if meta["fast"] else "") + ", which ran:", "", "```"]
    lines += [step["command"] for step in meta["steps"].values()] + ["```", ""]
    counts = meta["data"]["counts"]
    lines += [f"- data: seed {meta['data_seed']} for every training seed (only the training seed varies); "
              f"{counts.get('train')} / {counts.get('val')} / {counts.get('test')} train / val / test scenes; "
              "content fingerprints " + ", ".join(f"{k} `{v}`" for k, v in fps.items())
              + f"; generator code `{meta['data']['code_fingerprint']}`",
              f"- training seeds: {', '.join(str(s) for s in meta['seeds'])}",
              f"- code: git commit `{meta['git_commit']}`; " + ", ".join(f"{k} {v}" for k, v in meta["versions"].items()),
              f"- machine: {meta['cpu']}, {meta['cores']} cores; load average (1 / 5 / 15 min) "
              f"{' / '.join(map(str, meta['load_start']))} at the start, {' / '.join(map(str, meta['load_end']))} "
              "at the end", "", "| step | wall time (min) | load at start | load at end | git commit |", "|---|---|---|---|---|"]
    for name, step in meta["steps"].items():
        minutes = f"{step['seconds'] / 60:.1f}" if "seconds" in step else "not recorded"
        lines.append(f"| {name} | {minutes} | {step.get('load_start', ['?'])[0]} | {step.get('load_end', ['?'])[0]} | "
                     f"{step.get('git_commit', 'not recorded')[:12]} |")
    jobs = meta.get("jobs", 1)
    lines += ["", f"Whole command: {meta['seconds'] / 60:.1f} min wall in this invocation (steps resumed from an "
              "earlier one count above, not here); " + ("one seed at a time." if jobs == 1 else
              f"up to {jobs} seeds at a time, each its own single-threaded process, so every seed's time above "
              "was measured while the others ran.")]
    spread = (f"mean ± sample standard deviation (min-max) over {n_seeds} training seeds" if n_seeds > 1
              else "one training seed: no spread")
    used = " / ".join("/".join(map(str, meta["scenes_used"][k])) + f" {k}" for k in ("train", "test"))
    used += " scenes kept by preprocessing"
    lines += ["", f"Metrics on the test split ({used}; {spread}; Argoverse 1 definitions, miss = minFDE > 2 m):", "",
              "| method | " + " | ".join(c[0] for c in MAIN_COLUMNS) + " |", "|---" * (len(MAIN_COLUMNS) + 1) + "|"]
    for method, row in agg["main"].items():
        lines.append(f"| {method} | " + " | ".join(cell(row[c[0]]) for c in MAIN_COLUMNS) + " |")
    if report.get("bootstrap"):
        lines += ["", "Differences on the test scenes:", ""] + bootstrap_markdown(report["bootstrap"], "traffic runs")
    elif report.get("bootstrap_missing"):
        lines += ["", f"No GoIRL - method table: no per_scene.npz in {', '.join(report['bootstrap_missing'])} "
                  "(rerun `python -m goirl_ref evaluate --run` on those runs)."]
    for name, table in agg.get("synthetic_subsets", {}).items():
        lines += ["", f"*Test split, {name} focal cars* ({table['n']} scenes: {SUBSET_RULES[name]}; {spread}):", "",
                  "| method | " + " | ".join(c for c, _ in PER_SCENE_KEYS) + " |", "|---" * (len(PER_SCENE_KEYS) + 1) + "|"]
        lines += [f"| {m} | " + " | ".join(cell(row[c]) for c, _ in PER_SCENE_KEYS) + " |"
                  for m, row in table["rows"].items()]
        lines += [""] + bootstrap_markdown(report.get("synthetic_subset_bootstrap", {}).get(name, {}), "traffic runs")
    ref = report.get("synthetic_reference")
    if ref:
        lines += ["", f"Synthetic-only test split (data seed {meta['data_seed']} with the generator's default traffic, "
                  f"{ref['n_scenes']} scenes; `--synthetic-reference`): the README model against GoIRL trained on that "
                  f"traffic alone ({spread}):", "",
                  "| method | " + " | ".join(c[0] for c in MAIN_COLUMNS) + " |", "|---" * (len(MAIN_COLUMNS) + 1) + "|"]
        lines += [f"| {m} | " + " | ".join(cell(row[c[0]]) if c[0] in row else "-" for c in MAIN_COLUMNS) + " |"
                  for m, row in ref["table"].items()]
        lines += ["", reference_reading(ref) + ".", ""]
    lines += ["", f"Barricade: probability mass entering the blocked region ({spread}):", "",
              "| method | " + " | ".join(c[0] for c in BARRICADE_COLUMNS) + " |", "|---" * (len(BARRICADE_COLUMNS) + 1) + "|"]
    for method, row in agg["barricade"].items():
        lines.append(f"| {method} | " + " | ".join(cell(row[c[0]], percent=c[1] == "relative_drop")
                                                   for c in BARRICADE_COLUMNS) + " |")
    counts = next(iter(report.get("per_seed", {}).values()), {}).get("barricade", {}).get("counts", {})
    made = (f" ({counts.get('own', 0)} qualifying test scenes + {counts.get('generated', 0)} generated junction "
            "scenes)") if counts else ""
    lines += ["", f"{agg['barricade_scenes']['mean']:.0f} scenes whose ground truth enters a junction arm{made}; "
              f"the barricade removes {agg['barricade_removed_nodes']['mean']:.0f} drivable-area nodes on average.", ""]
    if report.get("diagnostics"):
        lines += diagnostics_markdown(report["diagnostics"])
    lines += training_markdown(report.get("per_seed", {}))
    if agg.get("real"):
        real = meta["real"]
        lines += [f"Real tracks (`evaluate-real` of every seed's run on {real['n_evaluated']} windows of the "
                  f"Argoverse 2 sensor logs in `{real['logs']}`, stride {real['stride']}: {real['windows_per_log']}; "
                  f"{spread}; the windows overlap and share agents, so they are correlated):", ""]
        subsets = [(f"{name} ({real['n_subset'][name]} windows: {rule})", name)
                   for name, rule in (real.get("subset_rules") or {}).items() if name in agg["real_subsets"]]
        for title, key in [("all windows", None)] + subsets:
            lines += [f"*{title}*", "", "| method | " + " | ".join(c[0] for c in MAIN_COLUMNS) + " |",
                      "|---" * (len(MAIN_COLUMNS) + 1) + "|"]
            for method, row in (agg["real"] if key is None else agg["real_subsets"][key]).items():
                lines.append(f"| {method} | " + " | ".join(cell(row[c[0]]) if c[0] in row else "-"
                                                           for c in MAIN_COLUMNS) + " |")
            lines.append("")
            lines += bootstrap_markdown(report.get("real_bootstrap", {}).get(key or "all", {}), "vehicles")
    return "\n".join(lines)


HEADLINE_KEYS = (("minFDE6", "min_fde"), ("MR6", "miss"), ("brier-minFDE6", "brier_min_fde"))
REAL_CV = "constant velocity (K=6: speed x yaw rate)"   # the real-track comparison the README reads out
README_BLOCK = "headline"                    # README.md: <!-- results:headline --> ... <!-- /results:headline -->
RESULTS_BLOCK = "dataset-run"                # docs/results.md: the same markers around the whole output


def _short(s: dict) -> str:
    return f"{s['mean']:.3f}" + ("" if s["std"] is None else f" ± {s['std']:.3f}")


def _verdict(d: dict) -> str:
    """Where GoIRL stands by a ``paired_bootstrap`` interval of GoIRL - method: "ahead", "behind" or "level"."""
    return "ahead" if d["high"] < 0 else "behind" if d["low"] > 0 else "level"


def _reading(name: str, d: dict) -> str:
    """One sentence on GoIRL - ``name`` in minFDE6 (``d``: a ``paired_bootstrap`` dict), from the interval."""
    where = {"ahead": "ahead of", "behind": "behind", "level": "level with (the interval holds 0)"}[_verdict(d)]
    return f"GoIRL is {where} {name}: {interval_cell(d)} m"


def headline_markdown(report: dict) -> str:
    """The README's results block: the synthetic test table (mean ± sd over the seeds) with the paired
    cluster-bootstrap interval of GoIRL - method on minFDE6, the real-track all-windows and moving
    rows, the barricade's mass, and where GoIRL stands by each interval (ahead / level / behind, the
    synthetic table's last column; a generated sentence for the subsets and the real tracks): no figure in
    it is typed by hand."""
    meta, agg, boot = report["meta"], report["tables"], report.get("bootstrap", {})
    n_seeds, counts = len(meta["seeds"]), meta["data"]["counts"]
    lines = [f"Test split of data seed {meta['data_seed']} ({counts.get('test')} synthetic scenes; no choice was made "
             f"on this seed), {n_seeds} training seeds: mean ± sample standard deviation over the seeds, and the "
             "95 % interval of GoIRL - method on minFDE6 by a paired bootstrap over traffic runs (negative: GoIRL "
             "is closer; level: the interval holds 0). Written by `benchmarks/readme_results.py --docs`.", "",
             "| method | " + " | ".join(c for c, _ in HEADLINE_KEYS) + " | GoIRL - method, minFDE6 |",
             "|---" * (len(HEADLINE_KEYS) + 2) + "|"]
    for method, row in agg["main"].items():
        d = boot.get(method, {}).get("min_fde6")
        lines.append(f"| {method} | " + " | ".join(_short(row[c]) for c, _ in HEADLINE_KEYS) + " | "
                     + (f"{interval_cell(d)} {_verdict(d)}" if d else "-") + " |")
    subsets = agg.get("synthetic_subsets", {})
    if subsets:
        methods = list(agg["main"])
        lines += ["", "The same test split by the focal car's observed history (the real-track rule), minFDE6:", "",
                  "| subset | " + " | ".join(methods) + " |", "|---" * (len(methods) + 1) + "|"]
        for name, table in subsets.items():
            lines.append(f"| {name} ({table['n']} scenes) | " + " | ".join(
                _short(table["rows"][m]["minFDE6"]) if m in table["rows"] else "-" for m in methods) + " |")
        sub_boot = report.get("synthetic_subset_bootstrap", {})
        lines += [""] + [f"- {name} focal cars: {_reading(REAL_CV, d)}." for name in subsets
                         if (d := sub_boot.get(name, {}).get(REAL_CV, {}).get("min_fde6"))]
    ref = report.get("synthetic_reference")
    if ref:
        lines += ["", f"On the synthetic-only test split (the generator's default traffic, every focal car moving), "
                  "minFDE6: GoIRL trained on that traffic alone "
                  f"{_short(ref['table']['GoIRL (synthetic-only model)']['minFDE6'])}, the README model "
                  f"{_short(ref['table']['GoIRL (README model)']['minFDE6'])}, CV-6 "
                  f"{_short(ref['table'][REAL_CV]['minFDE6'])}: {reference_reading(ref)}."]
    real = agg.get("real")
    if real and "GoIRL" in real:
        real_boot = report.get("real_bootstrap", {})
        lines += ["", f"Real Argoverse 2 tracks ({meta['real']['n_evaluated']} windows of "
                  f"{meta['real'].get('n_vehicles')} vehicles in the two vendored sensor logs; interval over vehicles), "
                  "minFDE6:", "", "| subset | " + " | ".join(m for m in real) + " |", "|---" * (len(real) + 1) + "|"]
        for title, key in [("all windows", None)] + [(k, k) for k in agg.get("real_subsets", {})]:
            table = real if key is None else agg["real_subsets"][key]
            lines.append(f"| {title} | " + " | ".join(_short(table[m]["minFDE6"]) if m in table else "-"
                                                     for m in real) + " |")
        readings = [f"- {label}: {_reading(method, d)}." for key, label in (("all", "all windows"),
                                                                            ("moving", "moving windows"))
                    for method in (REAL_CV, ) if (d := real_boot.get(key, {}).get(method, {}).get("min_fde6"))]
        lines += [""] + readings if readings else []
    bar = agg.get("barricade", {})
    if "GoIRL" in bar:
        lines += ["", "Barricade (a junction arm the ground truth enters becomes undrivable), probability mass "
                  "entering it, before -> after: " + "; ".join(
                      f"{m} {_short(r['mass entering, before'])} -> {_short(r['mass entering, after'])}"
                      for m, r in bar.items()) + "."]
    return "\n".join(lines)


def write_block(path: Path, name: str, text: str) -> None:
    """Replace what stands between ``<!-- results:NAME -->`` and ``<!-- /results:NAME -->`` in ``path``."""
    write_doc_block(path, name, text, tag="results")


REALISM_BLOCK = "realism"                    # docs/data.md: the data's realism comparison
REALISM_FIGURE = REPO / "docs" / "figures" / "realism.png"


def realism_markdown(data: Path, command: str) -> str:
    """docs/data.md's realism block: ``generate``'s ``realism_comparison.md`` of ``data`` (its test split
    beside the real logs' windows) without its title and figure link, under a line naming the command;
    the figure is linked as ``figures/realism.png`` (``main`` copies it there)."""
    lines = (data / "realism_comparison.md").read_text().splitlines()
    table = [line for line in lines[1:] if not line.startswith("![")]
    head = (f"The test split of the README's run (`{command}`, step `generate`) beside every focal window of "
            "the two vendored sensor logs, by `realism.realism_comparison`:")
    return "\n".join([head, *table]).rstrip() + "\n\n![realism: synthetic test split and real logs](figures/realism.png)\n"


REFERENCE_STEPS = ("generate synthetic-only", "synthetic-only ")    # step names of --synthetic-reference


def _reference_todo(out: Path, reference: Path, seeds, sizes: dict, steps: dict, which: slice) -> list:
    """``run_all`` items of the ``--synthetic-reference`` steps ``which`` (of: stage 1, stage 2, the two
    evaluations on the synthetic-only test split) for every seed. A step whose output exists and that
    ``steps`` recorded is left out (a resumed command keeps the time it was measured in)."""
    return [(name, argv, log) for seed in seeds
            for name, argv, log, done in _reference_steps(out, reference, seed, sizes)[which]
            if not (done.exists() and name in steps)]


def _reference_steps(out: Path, reference: Path, seed: int, sizes: dict) -> list:
    """The four ``--synthetic-reference`` steps of one seed: (name, argv, log, file that exists when done)."""
    run_dir, readme_run = out / "runs_synthetic" / f"seed_{seed}", out / "runs" / f"seed_{seed}"
    train_steps = ["--steps", str(sizes["steps"])] if sizes["steps"] is not None else []
    items = [(f"synthetic-only stage 1 seed {seed}", ["train", "--stage", "1", "--data", str(reference), "--run",
                                                     str(run_dir), "--seed", str(seed), *train_steps],
              run_dir / "stage1" / "best.npz"),
             (f"synthetic-only stage 2 seed {seed}", ["train", "--stage", "2", "--data", str(reference), "--run",
                                                     str(run_dir), "--seed", str(seed), *train_steps],
              run_dir / "stage2_full" / "best.npz"),
             (f"synthetic-only evaluate seed {seed}", ["evaluate", "--data", str(reference), "--run", str(run_dir),
                                                      "--seed", str(seed)], run_dir / "results" / "results.json"),
             (f"synthetic-only evaluate README model seed {seed}",
              ["evaluate", "--data", str(reference), "--run", str(readme_run), "--out",
               str(readme_run / "results_synthetic"), "--seed", str(seed)],
              readme_run / "results_synthetic" / "results.json")]
    return [(name, argv, run_dir.parent / f"{run_dir.name}_{k}.log", done) for k, (name, argv, done) in enumerate(items)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="output folder (data/, runs/seed_<k>/, readme_results.*)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    parser.add_argument("--data-seed", type=int, default=0, help="seed of the generated data")
    parser.add_argument("--jobs", type=int, default=1, help="seeds trained at once (separate processes)")
    parser.add_argument("--ablations", nargs="+", default=None,
                        help="stage-2 variants, passed to `run --ablations` (default: run's default)")
    parser.add_argument("--real-logs", default=None, help="also score every seed's run on these Argoverse 2 "
                        "sensor logs (evaluate-real) and add the real-track tables")
    parser.add_argument("--real-stride", type=int, default=50, help="evaluate-real --stride (default 50)")
    parser.add_argument("--focal-mix", choices=("synthetic", "real"), default="synthetic",
                        help="generate --focal-mix: moving focal cars only, or the kinematic shares of real logs")
    parser.add_argument("--real-maps", default=None, help="generate --real-maps: Argoverse 2 map archives whose "
                        "crops join the layout mix")
    parser.add_argument("--real-map-share", type=float, default=0.0, help="generate --real-map-share (default 0)")
    parser.add_argument("--synthetic-reference", action="store_true",
                        help="also train GoIRL on the same data seed with the default traffic and score it and "
                        "the README models on that synthetic-only test split (module docstring)")
    parser.add_argument("--fast", action="store_true", help=f"small sizes {FAST}: a check, not README numbers")
    parser.add_argument("--docs", action="store_true", help="also write the results into README.md's headline "
                        "block and docs/results.md's dataset-run block (refused with --fast)")
    for name in ("n-train", "n-val", "n-test", "steps"):
        parser.add_argument(f"--{name}", type=int, default=None, help="override (default: the README's)")
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    args = parser.parse_args(argv)
    if args.docs and args.fast:
        parser.error("--docs writes README.md and docs/results.md: not from --fast sizes")
    sizes = {k: getattr(args, k) if getattr(args, k) is not None else (FAST[k] if args.fast else None) for k in FAST}
    out = Path(args.out)
    data = out / "data"
    out.mkdir(parents=True, exist_ok=True)
    steps_file = out / "readme_results_steps.json"
    steps = json.loads(steps_file.read_text()) if steps_file.exists() else {}
    load_start, t0 = load_average(), time.time()

    def manifest(folder=data):
        return json.loads((folder / "manifest.json").read_text())

    size_flags = [a for k in ("n_train", "n_val", "n_test") if sizes[k] is not None
                  for a in (f"--{k.replace('_', '-')}", str(sizes[k]))]
    generate = ["generate", "--out", str(data), "--seed", str(args.data_seed)] + size_flags
    generate += ["--focal-mix", args.focal_mix] if args.focal_mix != "synthetic" else []
    generate += ["--real-maps", str(args.real_maps), "--real-map-share", str(args.real_map_share)] \
        if args.real_maps else []
    run_step("generate", generate, steps, steps_file, extra=lambda _: dict(written=manifest()["written"]))
    fingerprints = manifest()["content_fingerprints"]
    per_seed, todo = {}, []
    for seed in args.seeds:
        name, run_dir = f"run seed {seed}", out / "runs" / f"seed_{seed}"
        results = run_dir / "results" / "results.json"
        if results.exists():
            made_on = steps.get(name, {}).get("data_fingerprints")
            if made_on is not None and made_on != fingerprints:
                raise ValueError(f"{results}: made on other data ({made_on}, now {fingerprints}); delete {run_dir}")
            print(f"== {name}: {results} exists, not rerun", flush=True)
            steps.setdefault(name, dict(command=f"python -m goirl_ref run --data {data} --run {run_dir} --seed {seed}"))
            continue
        run = ["run", "--data", str(data), "--run", str(run_dir), "--seed", str(seed)]
        run += ["--steps", str(sizes["steps"])] if sizes["steps"] is not None else []
        run += ["--ablations", *args.ablations] if args.ablations else []
        todo.append((name, run, run_dir.with_suffix(".log")))
    reference = out / "data_synthetic"
    if args.synthetic_reference:
        run_step("generate synthetic-only", ["generate", "--out", str(reference), "--seed", str(args.data_seed)]
                 + size_flags, steps, steps_file,
                 extra=lambda _: dict(written=manifest(reference)["written"]))
        # the synthetic-only model's stage 1 trains beside the README runs (one pool of --jobs processes)
        todo += _reference_todo(out, reference, args.seeds, sizes, steps, slice(0, 1))
    run_all(todo, args.jobs, steps, steps_file,
            extra=lambda name: dict(data_fingerprints=fingerprints) if name.startswith("run seed") else {})
    if args.synthetic_reference:                     # then stage 2; the evaluations last
        run_all(_reference_todo(out, reference, args.seeds, sizes, steps, slice(1, 2)), args.jobs, steps, steps_file)
        run_all(_reference_todo(out, reference, args.seeds, sizes, steps, slice(2, 4)), args.jobs, steps, steps_file)
    for seed in args.seeds:
        per_seed[seed] = json.loads((out / "runs" / f"seed_{seed}" / "results" / "results.json").read_text())
    real_meta, real_results = None, []
    if args.real_logs:
        todo = []
        for seed in args.seeds:
            run_dir = out / "runs" / f"seed_{seed}"
            if (run_dir / "results_real" / "results.json").exists():
                print(f"== real seed {seed}: {run_dir / 'results_real' / 'results.json'} exists, not rerun", flush=True)
                continue
            todo.append((f"real seed {seed}", ["evaluate-real", "--run", str(run_dir), "--data", str(data), "--logs",
                                               str(args.real_logs), "--out", str(run_dir / "results_real"),
                                               "--stride", str(args.real_stride), "--seed", str(seed)],
                         run_dir.parent / f"{run_dir.name}_real.log"))
        run_all(todo, args.jobs, steps, steps_file)
        real_results = [json.loads((out / "runs" / f"seed_{s}" / "results_real" / "results.json").read_text())
                        for s in args.seeds]
        first = real_results[0]["meta"]
        real_meta = {k: first.get(k) for k in ("logs", "stride", "windows_per_log", "n_windows", "n_evaluated",
                                               "n_vehicles", "n_subset", "subset_rules")}
    m = manifest()
    meta = dict(command="python benchmarks/readme_results.py " + " ".join(argv), fast=args.fast, seeds=args.seeds,
                jobs=args.jobs,
                data_seed=args.data_seed, sizes=sizes, git_commit=git_commit(), versions=versions(),
                cpu=cpu_model(), cores=os.cpu_count(), load_start=load_start, load_end=load_average(),
                seconds=round(time.time() - t0, 1),
                scenes_used={k: sorted({r["meta"].get(f"n_{k}") for r in per_seed.values()}) for k in ("train", "test")},
                steps={k: v for k, v in steps.items() if k == "generate" or k in {f"{w} seed {s}" for s in args.seeds
                                                                                  for w in ("run", "real")}
                       or (args.synthetic_reference and k.startswith(REFERENCE_STEPS))},
                real=real_meta,
                data={k: m.get(k) for k in ("counts", "content_fingerprints", "code_fingerprint", "package_version",
                                            "settings")})
    tables = aggregate(per_seed)
    per_scene = [out / "runs" / f"seed_{s}" / "results" / "per_scene.npz" for s in args.seeds]
    missing = [str(p.parent) for p in per_scene if not p.exists()]
    bootstrap = seed_bootstrap(per_scene) if not missing else {}
    subset_boot, reference_report = {}, None
    if not missing:
        tables["synthetic_subsets"], subset_boot = subset_tables(per_scene, history_subset_ids(data))
    if args.synthetic_reference:
        runs, refs = out / "runs", out / "runs_synthetic"
        reference_report = reference_comparison(
            [runs / f"seed_{s}" / "results_synthetic" / "per_scene.npz" for s in args.seeds],
            [refs / f"seed_{s}" / "results" / "per_scene.npz" for s in args.seeds],
            [json.loads((runs / f"seed_{s}" / "results_synthetic" / "results.json").read_text()) for s in args.seeds],
            [json.loads((refs / f"seed_{s}" / "results" / "results.json").read_text()) for s in args.seeds])
    real_bootstrap = {}
    if real_results:
        tables["real"] = aggregate_metrics([r["metrics"] for r in real_results])
        tables["real_subsets"] = {name: aggregate_metrics([r["subsets"][name]["metrics"] for r in real_results])
                                  for name in real_results[0].get("subsets", {})}
        paths = [out / "runs" / f"seed_{s}" / "results_real" / "per_scene.npz" for s in args.seeds]
        if all(p.exists() for p in paths):
            real_bootstrap = {"all": seed_bootstrap(paths), **{
                name: seed_bootstrap(paths, report["index"]) for name, report in real_results[0]["subsets"].items()}}
    report = dict(meta=meta, tables=tables, diagnostics=diagnostics(out, per_seed), bootstrap=bootstrap,
                  bootstrap_missing=missing, real_bootstrap=real_bootstrap, synthetic_subset_bootstrap=subset_boot,
                  synthetic_reference=reference_report,
                  per_seed={str(s): dict(metrics=r["metrics"], barricade=r["barricade"]) for s, r in per_seed.items()})
    (out / "readme_results.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "readme_results.md").write_text(markdown(report))
    print((out / "readme_results.md").read_text())
    if args.docs:
        write_block(REPO / "README.md", README_BLOCK, headline_markdown(report))
        body = markdown(report).split("\n", 1)[1]                   # without its "# README results" title
        write_block(REPO / "docs" / "results.md", RESULTS_BLOCK, body)
        write_block(REPO / "docs" / "data.md", REALISM_BLOCK, realism_markdown(data, meta["command"]))
        REALISM_FIGURE.write_bytes((data / "realism_comparison.png").read_bytes())
        print(f"wrote the results into {REPO / 'README.md'}, {REPO / 'docs' / 'results.md'} and "
              f"{REPO / 'docs' / 'data.md'} (figure {REALISM_FIGURE})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
