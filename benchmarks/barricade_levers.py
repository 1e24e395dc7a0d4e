"""Grid levers of stage 1 against the barricade experiment: one row per variant, on the same data.

The variants change the grids (``GRID_VARIANTS``) against ``default`` (the ``small`` config):
``fine_mdp`` (2-m MDP cells) and ``coarse_da`` (a 2-m drivable-area lattice, a cheaper preprocessing;
it makes a stage-1 step about 4 x faster). For every variant this script trains stage 1, stage 2
(``full``) on top, and measures on the same scenes what ``run`` measures: the test metrics and the
barricade experiment (mass entering the blocked arm before / after, the mass on the free routes, the
share of plans entering, the stage-1 reward by cell class). No BC, so a variant costs a `run` minus BC.

    python benchmarks/barricade_levers.py --data DATA --out DIR [--variants coarse_da ...]
        [--seed 0] [--reuse default=RUN_DIR] [--steps N [--validate-every N]] [--n-barricade N]

``--reuse NAME=RUN_DIR`` reads an already finished ``run`` folder as the row NAME instead of training
it (e.g. the default row from a dataset run of the same data, seed and sizes: its config must equal the
variant's). Resumable (each stage resumes from its checkpoint). Writes DIR/barricade_levers.{json,md}.

Every row also carries its **validation** scores (the stage-1 NLL of the kept stage 1, the stage-2
``full`` minFDE6 / MR6 / brier-minFDE6 at its kept step, on the first ``n_val`` validation scenes): a
lever is chosen on those, never on the test columns. ``--combine DIR ...`` reads the outputs of several
seeds (one DIR per seed) and writes mean ± sd per variant and column to ``--out``:

    python benchmarks/barricade_levers.py --combine DIR_SEED0 DIR_SEED1 DIR_SEED2 --out DIR
"""
import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from goirl_ref import experiments as ex
from goirl_ref.barricade_experiment import barricade_experiment
from goirl_ref.model import COARSE_DA, GoIRLConfig
from goirl_ref.scene import provenance

METRICS = (("minFDE6", "min_fde"), ("MR6", "miss"), ("brier-minFDE6", "brier_min_fde"))
MEASURES = (("mass entering, before", "mass_before"), ("mass entering, after", "mass_after"),
            ("mass on free routes, before", "mass_remaining_before"),
            ("mass on free routes, after", "mass_remaining_after"),
            ("plans entering, before", "plan_share_before"), ("plans entering, after", "plan_share_after"))


# variants that change the MDP grid itself: preprocessing and the stage-1 sizes that follow from it
GRID_VARIANTS = {
    # a finer (2 m) MDP grid: 50 x 50 coarse cells of 2 m over the same 100-m window (the reward
    # head halves the 100 x 100 fine grid once instead of twice), plans of up to 30 cells (60 m)
    "fine_mdp": ({"coarse_factor": 2, "horizon": 30}, {"coarse_size": 50, "horizon": 30, "n_iters": 30}),
    # a coarser drivable-area lattice: 2-m lattice instead of 1 m (about a quarter of the nodes,
    # the edge offsets 1, 2, 4, 8 span 2-16 m); the adaptor reaches 1.5 m so every fine cell on the
    # road still finds a node (a 1-m cell centre lies up to 1.41 m from the nearest 2-m lattice node)
    "coarse_da": (COARSE_DA, {}),
}
VARIANTS = ("default", *GRID_VARIANTS)     # "default": the small config, the row every variant is read against

# the study's run sizes (docs/studies.md), pinned so the study keeps its meaning whatever `run`'s defaults are
LEVER_SETTINGS = ex.STUDY_SETTINGS
STEP_KEYS = {"stage1": "stage1_steps", "stage2_full": "stage2_steps"}


def reused_steps(folder) -> dict:
    """{settings field: value} of a finished run's stage 1 and stage 2 ``full``, from their log.json."""
    out = {}
    for stage, key in STEP_KEYS.items():
        log = Path(folder) / stage / "log.json"
        if log.exists():
            recorded = json.loads(log.read_text()).get("config", {})
            out.update({k: recorded[k] for k in (key, "validate_every") if k in recorded})
    return out


def variant_config(name: str) -> GoIRLConfig:
    base = GoIRLConfig.named("small")
    pre, grid = GRID_VARIANTS.get(name, ({}, {}))
    return replace(base, preprocess=replace(base.preprocess, **pre), stage1=replace(base.stage1, **grid))


def describe(name: str) -> str:
    """The variant's changes from the small config, for the table."""
    pre, grid = GRID_VARIANTS.get(name, ({}, {}))
    items = {**pre, **{f"stage1.{k}": v for k, v in grid.items()}}
    return ", ".join(f"{k}={v}" for k, v in items.items()) or "none (the paper)"


def run_variant(name, data_dir, run_dir, settings, data) -> dict:
    """Train (or resume) stage 1 + stage 2 ``full`` of one variant and score it; returns results.json's dict."""
    config = variant_config(name)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "config.json"
    if path.exists() and GoIRLConfig.from_json(path.read_text()) != config:
        raise ValueError(f"{path}: another config than variant {name!r}; use another --out")
    path.write_text(config.to_json())
    (train, _), (val, _), (test, test_scenarios) = data["train"], data["val"], data["test"]
    t0 = time.time()
    with threadpool_limits(1):
        params1 = ex.train_stage1(train, val, config, run_dir, settings)
        ex.train_stage2(params1, train, val, config, run_dir, settings, "full")
        rows, _ = ex.evaluate_all(run_dir, config, train, test, replace(settings, ablations=("full",)),
                                  test_scenarios=test_scenarios)
        barricade, _ = barricade_experiment(run_dir, config, test_scenarios, test, settings, limit=settings.n_barricade,
                                            train_scenes=train)
    meta = {"variant": name, "changes": describe(name), "seconds": round(time.time() - t0, 1),
            "load_end": [round(x, 2) for x in os.getloadavg()]}
    return ex.write_results(run_dir / "results", rows, barricade, meta)


VALIDATION = (("val stage-1 NLL", "nll"), ("val minFDE6", "min_fde6"), ("val MR6", "mr6"),
              ("val brier-minFDE6", "brier_min_fde6"))


def validation_of(run_dir) -> dict:
    """The validation scores a run kept: stage 1's best NLL and stage 2 ``full``'s scores at its best step
    (``best.json`` names the step; ``log.json`` holds that validation)."""
    out = {}
    for stage, keys in (("stage1", ("nll",)), ("stage2_full", ("min_fde6", "mr6", "brier_min_fde6"))):
        kept = ex.kept_validation(Path(run_dir) / stage)
        out.update({k: float(kept[k]) for k in keys})
    return out


def markdown(rows: dict, meta: dict) -> str:
    lines = ["# Grid levers (stage 1) and the barricade experiment", "",
             f"`{meta['command']}`; data `{meta['data']}`, seed {meta['seed']}, one training seed (an anecdote, "
             "not a spread); GoIRL = stage 2 `full` on each variant's stage 1. Validation columns: the kept "
             "models' scores on the validation split (choose on these); the others: test split.", "",
             "| variant | changes from the small config | " + " | ".join(c for c, _ in VALIDATION + METRICS + MEASURES) + " | mean R, blocked "
             "cells, before -> after | mean R, off-road |",
             "|---" * (len(VALIDATION) + len(METRICS) + len(MEASURES) + 4) + "|"]
    for name, r in rows.items():
        g, b = r["metrics"]["GoIRL"]["k6"], r["barricade"].get("GoIRL", {})
        ro = r["barricade"].get("reward_ordering", {})
        val = r.get("validation", {})
        cells = [f"{val[k]:.3f}" if k in val else "-" for _, k in VALIDATION] + [f"{g[k]:.3f}" for _, k in METRICS] + [f"{b[k]:.3f}" if k in b else "-" for _, k in MEASURES]
        rb, ra = ro.get("before", {}), ro.get("after", {})
        blocked = f"{rb['blocked']:.2f} -> {ra['blocked']:.2f}" if "blocked" in rb and "blocked" in ra else "-"
        offroad = f"{rb['off_road']:.2f}" if "off_road" in rb else "-"
        lines.append(f"| {name} | {describe(name)} | " + " | ".join(cells) + f" | {blocked} | {offroad} |")
    n = {name: r["barricade"].get("n_scenes", 0) for name, r in rows.items()}
    lines += ["", f"Barricade scenes per row: {n}. CV-6 (cannot react) and the per-variant details: "
              "each variant's `results/results.md`.", ""]
    return "\n".join(lines)


def _mean_sd(values) -> str:
    v = np.asarray(values, dtype=float)
    return f"{v.mean():.3f} ± {v.std(ddof=1):.3f}" if len(v) > 1 else f"{v.mean():.3f} (1 seed)"


def combine(dirs, out) -> str:
    """Mean ± sd over seeds (one ``barricade_levers`` output folder per seed) of every variant's
    validation, test and barricade columns; writes ``out``/barricade_levers_seeds.{json,md}."""
    reports = [json.loads((Path(d) / "barricade_levers.json").read_text()) for d in dirs]
    seeds = [r["meta"]["seed"] for r in reports]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--combine: every folder must hold another seed, got seeds {seeds}")
    names = [n for n in VARIANTS if all(n in r["rows"] for r in reports)]
    table = {}
    for name in names:
        rows = [r["rows"][name] for r in reports]
        cols = {c: [row["validation"][k] for row in rows] for c, k in VALIDATION}
        cols.update({c: [row["metrics"]["GoIRL"]["k6"][k] for row in rows] for c, k in METRICS})
        cols.update({c: [row["barricade"]["GoIRL"][k] for row in rows] for c, k in MEASURES[:2]})
        cols["relative drop"] = [1 - row["barricade"]["GoIRL"]["mass_after"] / row["barricade"]["GoIRL"]["mass_before"]
                                 for row in rows]
        table[name] = cols
    columns = list(next(iter(table.values()))) if table else []
    lines = ["# Grid levers over training seeds", "",
             f"Seeds {seeds}, same data; mean ± sd over the seeds. Choose on the `val` columns (validation split); "
             "the others are the test split and the barricade experiment.", "",
             "| variant | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(_mean_sd(v) for v in cols.values()) + " |" for name, cols in table.items()]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "barricade_levers_seeds.json").write_text(json.dumps(dict(seeds=seeds, dirs=[str(d) for d in dirs],
                                                                     table=table), indent=1) + "\n")
    text = "\n".join(lines) + "\n"
    (out / "barricade_levers_seeds.md").write_text(text)
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data")
    ap.add_argument("--out", required=True)
    ap.add_argument("--combine", nargs="+", metavar="DIR", help="per-seed output folders to summarise")
    ap.add_argument("--variants", nargs="+", default=None, choices=VARIANTS,
                    help="variants to train (default: coarse_da, or none when --reuse is given)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reuse", nargs="*", default=[], help="NAME=RUN_DIR: a finished run read as row NAME")
    ap.add_argument("--steps", type=int, default=None,
                    help="stage-1 and stage-2 steps (default: LEVER_SETTINGS, 250 / 300)")
    ap.add_argument("--validate-every", type=int, default=None,
                    help="steps between validations (default: LEVER_SETTINGS, 50; with --steps alone: at the end)")
    ap.add_argument("--n-barricade", type=int, default=None, help="barricade scenes (default: LEVER_SETTINGS)")
    ap.add_argument("--allow-stale", action="store_true")
    args = ap.parse_args(argv)
    if args.combine:
        print(combine(args.combine, args.out))
        return 0
    if not args.data:
        ap.error("--data is required unless --combine is given")
    provenance.check_data(args.data, allow_stale=args.allow_stale)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    settings = replace(LEVER_SETTINGS, seed=args.seed)
    if args.steps:
        settings = replace(settings, stage1_steps=args.steps, stage2_steps=args.steps, validate_every=args.steps)
    if args.validate_every:
        settings = replace(settings, validate_every=args.validate_every)
    if args.n_barricade:
        settings = replace(settings, n_barricade=args.n_barricade)
    rows = {}
    for item in args.reuse:
        name, _, folder = item.partition("=")
        if name not in VARIANTS or not folder:
            raise SystemExit(f"--reuse expects NAME=RUN_DIR with NAME in {VARIANTS}, got {item!r}")
        config = GoIRLConfig.from_json((Path(folder) / "config.json").read_text())
        if config != variant_config(name):
            raise SystemExit(f"--reuse {item}: that run's config is not variant {name!r}")
        wanted = {k: getattr(settings, k) for k in ("stage1_steps", "stage2_steps", "validate_every")}
        recorded = reused_steps(folder)
        if any(recorded.get(k, v) != v for k, v in wanted.items()):
            raise SystemExit(f"--reuse {item}: that run was trained with {recorded}, this study uses {wanted} "
                             "(--steps / --validate-every)")
        rows[name] = json.loads((Path(folder) / "results" / "results.json").read_text())
        rows[name]["validation"] = validation_of(folder)
    variants = args.variants if args.variants is not None else ([] if args.reuse else ["coarse_da"])
    todo = [v for v in variants if v not in rows]
    raw, prepared = {}, {}
    for name in todo:
        config = variant_config(name)
        if config.preprocess not in prepared:              # one preprocessing per MDP grid
            raw = raw or {split: ex.load_split_scenarios(args.data, split) for split in ("train", "val", "test")}
            prepared[config.preprocess] = {split: ex.prepare(scenarios, config)[:2] for split, scenarios in raw.items()}
        rows[name] = {**run_variant(name, args.data, out / name, settings, prepared[config.preprocess]),
                      "validation": validation_of(out / name)}
    rows = {k: rows[k] for k in VARIANTS if k in rows}
    meta = dict(command="python benchmarks/barricade_levers.py " + " ".join(sys.argv[1:] if argv is None else argv),
                data=args.data, seed=args.seed, settings={k: getattr(settings, k) for k in
                                                          ("stage1_steps", "stage2_steps", "n_barricade")})
    (out / "barricade_levers.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1) + "\n")
    (out / "barricade_levers.md").write_text(markdown(rows, meta))
    print((out / "barricade_levers.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
