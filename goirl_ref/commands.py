"""What the command line runs: ``demo``, ``train``, ``evaluate`` and ``run`` (the dataset run).

Each reads / writes a run folder (see ``experiments``) and prints where its files went. Training
and evaluation pin BLAS to one thread: on this project's 2-core machines the small matrices of a
NumPy reference run slower with more threads (measured: a GRU cell 0.46 ms single-threaded vs 6 ms
with threads contending).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from threadpoolctl import threadpool_limits

from goirl_ref import experiments as ex, viz
from goirl_ref.barricade_experiment import barricade_experiment
from goirl_ref.model import ABLATIONS, CONFIG_NAMES, RUN_CONFIG, GoIRLConfig
from goirl_ref.scene import provenance
from goirl_ref.scene.cache import prepare_cached, scene_cache_root
from goirl_ref.parallel import check_backend, side_by_side

# the demo's model is the run's: the small config on the 2-m drivable-area lattice (model.COARSE_DA; a
# stage-1 step about 4 x faster, docs/benchmarks.md), so the demo fits in about 3 minutes on 2 cores
DEMO_CONFIG = RUN_CONFIG
DEMO_SETTINGS = ex.RunSettings(stage1_steps=120, stage2_steps=120, batch_size=4, validate_every=20,
                               n_val=16, n_barricade=24, ablations=("full",), side_by_side=True)


def _with_dtypes(config: GoIRLConfig, stage1_dtype: str, stage2_dtype: str) -> GoIRLConfig:
    return replace(config, stage1=replace(config.stage1, dtype=stage1_dtype),
                   stage2=replace(config.stage2, dtype=stage2_dtype))


def _config_name(config: GoIRLConfig) -> str:
    """"config NAME" for the named config ``config`` is (in whatever dtype), else what it is not."""
    for name in CONFIG_NAMES:
        if config == _with_dtypes(GoIRLConfig.named(name), config.stage1.dtype, config.stage2.dtype):
            return f"config {name}"
    return f"a config that is none of {', '.join(CONFIG_NAMES)} (see its config.json)"


def _config_for(run_dir: Path, name: str | None = None, dtype: str | None = None) -> GoIRLConfig:
    """The run's config: read from ``<run>/config.json`` if present (resuming), else
    ``GoIRLConfig.named(name)`` (``name`` None: ``RUN_CONFIG``) written there.

    ``dtype`` ("float64" / "float32", or None: the config's own, float64): the float type both stages
    train and evaluate in (``Stage1Config.dtype``, ``Stage2Config.dtype``). A folder trained in another
    dtype, or with another config than ``name`` (``--config``), is refused rather than resumed as a model
    it is not; None for either (the flag not given) resumes the folder as it was trained."""
    path = run_dir / "config.json"
    if path.exists():
        config = GoIRLConfig.from_json(path.read_text())
        if dtype is not None and (config.stage1.dtype, config.stage2.dtype) != (dtype, dtype):
            raise ValueError(f"{run_dir} was trained in {config.stage1.dtype} (stage 1) / {config.stage2.dtype} "
                             f"(stage 2), not {dtype}: drop --dtype to resume it, or pass a new --run folder")
        if name is not None and config != _with_dtypes(GoIRLConfig.named(name), config.stage1.dtype,
                                                       config.stage2.dtype):
            raise ValueError(f"{run_dir} was trained with {_config_name(config)}, not --config {name}: "
                             f"drop --config to resume it, or pass a new --run folder")
        return config
    config = GoIRLConfig.named(name or RUN_CONFIG)
    if dtype is not None:
        config = _with_dtypes(config, dtype, dtype)
    run_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(config.to_json())
    return config


def _refuse_other_config(run_dir: Path, config: GoIRLConfig, command: str):
    """A folder whose ``config.json`` is not ``config`` field for field (e.g. a demo folder of an older
    version, whose file lacks a newer field) would be resumed with its old checkpoints and report their
    numbers as this version's: raise ValueError instead."""
    path = run_dir / "config.json"
    if path.exists() and json.loads(path.read_text()) != json.loads(config.to_json()):
        raise ValueError(f"{run_dir} holds a run of another model config (its config.json differs from what "
                         f"`{command}` trains now, e.g. made by an older version): remove the folder or "
                         f"pass --out NEW_DIR")


def _splits(args, config, names=("train", "val", "test"), limits=None):
    out, cache_root = {}, scene_cache_root(args)       # --scene-cache: scenes on disk, read per batch
    for split in names:
        limit = None if limits is None else limits.get(split)
        scenarios = ex.load_split_scenarios(getattr(args, "data", None), split, getattr(args, "av2_dir", None), limit=limit)
        scenes, kept, skipped = (ex.prepare(scenarios, config) if cache_root is None
                                 else prepare_cached(scenarios, config, cache_root, ex.prepare))
        if not scenes:
            raise ValueError(f"split {split}: no usable scene (skipped: {skipped})")
        if skipped:
            print(f"{split}: kept {len(scenes)} of {len(scenarios)} scenes; skipped {skipped}")
        out[split] = (scenes, kept)
    return out


def _command_line(args) -> str:
    """The command that made these results: from ``__main__.main``'s argv (right also when another script
    calls ``main`` in its own process), else this process's ``sys.argv``."""
    return getattr(args, "command_line", None) or " ".join(sys.argv)


def _settings(args, base: ex.RunSettings) -> ex.RunSettings:
    changes = {}
    if getattr(args, "steps", None):
        changes.update(stage1_steps=args.steps, stage2_steps=args.steps)    # the agent BC: their sum
    if getattr(args, "batch_size", None):
        changes["batch_size"] = args.batch_size
    if getattr(args, "validate_every", None):
        changes["validate_every"] = args.validate_every
    if getattr(args, "seed", None) is not None:
        changes["seed"] = args.seed
    if getattr(args, "workers", None) is not None:
        changes["workers"] = args.workers
    for flag in ("backend", "scheduler"):
        if getattr(args, flag, None) is not None:
            changes[flag] = getattr(args, flag)
    if getattr(args, "side_by_side", False):
        changes["side_by_side"] = True
    if getattr(args, "ablations", None):
        changes["ablations"] = tuple(ABLATIONS) if "all" in args.ablations else tuple(dict.fromkeys(args.ablations))
    settings = replace(base, **changes)
    check_backend(settings.backend, settings.scheduler, settings.workers)     # before a folder or data is touched
    return settings


def train_main(args) -> int:
    provenance.check_data(args)                  # stale / mixed data: refused unless --allow-stale
    run_dir = Path(args.run)
    settings = _settings(args, ex.RunSettings())
    config = _config_for(run_dir, getattr(args, "config", None), getattr(args, "dtype", None))
    if args.stage == "bc" and getattr(args, "steps", None):       # `train --stage bc --steps N`: N BC steps
        settings = replace(settings, bc_steps=args.steps)
    params1 = ex.load_best(run_dir / "stage1") if args.stage in ("2", "bc_grid") else None   # before the data
    data = _splits(args, config, ("train", "val"))
    (train, train_scenarios), (val, _) = data["train"], data["val"]
    with threadpool_limits(1):
        if args.stage == "1":
            ex.train_stage1(train, val, config, run_dir, settings, scenarios=train_scenarios)
        elif args.stage == "2":
            ex.train_stage2(params1, train, val, config, run_dir, settings, ablation=args.ablation)
        elif args.stage == "bc_grid":
            ex.train_bc_grid(params1, train, val, config, run_dir, settings)
        else:
            ex.train_bc(train, val, config, run_dir, settings)
    print(f"trained stage {args.stage}: {run_dir}")
    return 0


def _train_all(train, val, train_scenarios, config, run_dir, settings):
    """Stage 1, then stage 2 for every ablation in ``settings.ablations`` and the grid BC, all on the same
    frozen stage-1 memos; and the agent-feature BC (beside the GoIRL stages, in a second process, with
    ``settings.side_by_side``)."""
    def goirl():
        params1 = ex.train_stage1(train, val, config, run_dir, settings, scenarios=train_scenarios)
        cache = ex.Stage1Memo(params1, train, config, settings.batch_size)     # shared by every ablation
        val_cache = ex.Stage1Memo(params1, val[:settings.n_val], config)
        for ablation in settings.ablations:
            ex.train_stage2(params1, train, val, config, run_dir, settings, ablation, cache, val_cache)
        ex.train_bc_grid(params1, train, val, config, run_dir, settings, cache, val_cache)

    def bc():
        ex.train_bc(train, val, config, run_dir, settings, progress=not settings.side_by_side)

    if settings.side_by_side:
        side_by_side(goirl, bc)
    else:
        goirl()
        bc()


def _evaluate(run_dir, config, settings, data, out_dir, command, progress=True):
    (train, _), (test, test_scenarios) = data["train"], data["test"]
    t0 = time.time()

    def test_metrics():
        return ex.evaluate_all(run_dir, config, train, test, settings, progress=progress,
                               test_scenarios=test_scenarios)

    def barricade_run():
        return barricade_experiment(run_dir, config, test_scenarios, test, settings, limit=settings.n_barricade,
                                    train_scenes=train)

    if settings.side_by_side:        # the metrics (the smaller job) in the second process
        (barricade, examples), (rows, preds) = side_by_side(barricade_run, test_metrics)
    else:
        rows, preds = test_metrics()
        barricade, examples = barricade_run()
    meta = {"command": command, "n_train": len(train), "n_test": len(test), "seed": settings.seed,
            "seconds": round(time.time() - t0, 1), "n_plans_eval": config.stage2.n_plans_eval}
    result = ex.write_results(out_dir, rows, barricade, meta)
    figures = viz.write_figures(out_dir, test, preds, examples)
    print((Path(out_dir) / "results.md").read_text())
    print("figures:", ", ".join(str(f) for f in figures))
    return result


def evaluate_main(args) -> int:
    provenance.check_data(args)                  # stale / mixed data: refused unless --allow-stale
    run_dir = Path(args.run)
    config = _config_for(run_dir)
    settings = replace(_settings(args, ex.RunSettings()), ablations=tuple(ABLATIONS))   # every variant trained
    data = _splits(args, config, ("train", args.split))
    data["test"] = data[args.split]
    with threadpool_limits(1):
        _evaluate(run_dir, config, settings, data, args.out or run_dir / "results", _command_line(args))
    return 0


def run_main(args) -> int:
    """The scaled-down dataset run: stage 1, stage 2 for every ablation, BC, evaluation, barricade."""
    provenance.check_data(args)                  # stale / mixed data: refused unless --allow-stale
    run_dir = Path(args.run)
    settings = _settings(args, ex.RunSettings())
    config = _config_for(run_dir, getattr(args, "config", None), getattr(args, "dtype", None))
    t0 = time.time()
    data = _splits(args, config)
    (train, train_scenarios), (val, _) = data["train"], data["val"]
    print(f"preprocessed {sum(len(v[0]) for v in data.values())} scenes in {time.time() - t0:.0f} s")
    with threadpool_limits(1):
        _train_all(train, val, train_scenarios, config, run_dir, settings)
        _evaluate(run_dir, config, settings, data, run_dir / "results", _command_line(args))
    print(f"dataset run finished in {(time.time() - t0) / 60:.1f} min: {run_dir}")
    return 0


def demo_main(args) -> int:
    """Generate a small synthetic set, train both stages and BC briefly, evaluate, write figures."""
    from goirl_ref.scene.synthetic.dataset import generate_dataset
    out = Path(args.out)
    t0 = time.time()
    _refuse_other_config(out, GoIRLConfig.named(DEMO_CONFIG), "python -m goirl_ref demo")
    data_dir = out / "data"
    generate_dataset(data_dir, n_train=96, n_val=16, n_test=32, seed=args.seed, progress=False)
    args.data, args.av2_dir = str(data_dir), None
    config = _config_for(out, DEMO_CONFIG)
    settings = replace(DEMO_SETTINGS, seed=args.seed)
    data = _splits(args, config)
    (train, train_scenarios), (val, _) = data["train"], data["val"]
    with threadpool_limits(1):
        _train_all(train, val, train_scenarios, config, out, settings)
        _evaluate(out, config, settings, data, out / "results", "python -m goirl_ref demo", progress=False)
    print(f"demo finished in {time.time() - t0:.0f} s; results in {out / 'results'}")
    return 0
