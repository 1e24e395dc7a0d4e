"""What the command line runs: one ``<command>_main(args)`` per command of ``python -m goirl_ref``.

``__main__`` parses and calls ``<command>_main`` (dashes as underscores). The ``*_main`` functions are
the one place that reads argparse's Namespace: each turns it into ``experiments.RunSettings``
(``_settings``) and the explicit arguments of a function that scripts and tests call directly:
``train_stage``, ``evaluate_run``, ``dataset_run`` (the ``run`` command), ``demo_run``, or the library's
``generate_dataset``, ``convert_sensor_logs``, ``evaluate_real``.

``train_stage`` / ``evaluate_run`` / ``dataset_run`` / ``demo_run`` read / write a run folder (see
``experiments``) and print where its files went. Training and evaluation pin BLAS to one thread: on
this project's 2-core machines the small matrices of a NumPy reference run slower with more threads
(measured: a GRU cell 0.46 ms single-threaded vs 6 ms with threads contending).
"""
from __future__ import annotations

import json
import os
import sys
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

from threadpoolctl import threadpool_limits

from goirl_ref import experiments as ex, viz
from goirl_ref.barricade_experiment import barricade_experiment
from goirl_ref.checkpoint import CHECKPOINT_DIR, PRETRAINED_NAME, load_pretrained
from goirl_ref.model import ABLATIONS, CONFIG_NAMES, RUN_CONFIG, GoIRLConfig, drop_retired_fields
from goirl_ref.scene import provenance
from goirl_ref.parallel import check_backend, side_by_side

# the demo's model is the run's: the small config on the 2-m drivable-area lattice (model.COARSE_DA; a
# stage-1 step several times cheaper than on the 1-m lattice, docs/scale.md). The budget keeps the demo near a minute of CPU on
# its longer branch (the agent BC, GoIRL's 160 steps, beside the GoIRL stages), so it fits in 2 minutes on
# 2 cores; the pre-trained checkpoint carries the trained model's numbers, the short training shows
# where 80 steps per stage get. The time line the demo prints says where the seconds went.
DEMO_CONFIG = RUN_CONFIG
DEMO_SETTINGS = ex.RunSettings(stage1_steps=80, stage2_steps=80, batch_size=4, validate_every=20,
                               n_val=16, n_barricade=12, ablations=("full",), side_by_side=True)
DEMO_SIZES = dict(n_train=96, n_val=16, n_test=32)     # scenes generated per split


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
    numbers as this version's: raise ValueError instead. ``model.RETIRED_FIELDS`` at the value the code
    always uses are the same model and do not count (``model.drop_retired_fields``)."""
    path = run_dir / "config.json"
    if path.exists() and drop_retired_fields(json.loads(path.read_text())) != json.loads(config.to_json()):
        raise ValueError(f"{run_dir} holds a run of another model config (its config.json differs from what "
                         f"`{command}` trains now, e.g. made by an older version): remove the folder or "
                         f"pass --out NEW_DIR")


SCENE_CACHE = True     # train / run / evaluate / demo keep the preprocessed scenes in <data>/scene_cache/


def scene_cache_root(scene_cache, data_dir=None, av2_dir=None) -> Path | None:
    """Where a command's scene cache lives (``scene.cache``): None for ``scene_cache`` False (every scene
    in memory), ``<av2_dir or data_dir>/scene_cache`` for True, else the folder ``scene_cache``.

    Beside the data by default: the key depends on the data, the preprocessing config and the code, not
    on the run, so every run, seed and command on the same data reads the one copy."""
    if scene_cache is False or scene_cache is None:
        return None
    if scene_cache is True:
        return Path(av2_dir if av2_dir is not None else data_dir) / "scene_cache"
    return Path(scene_cache)


def _splits(data_dir, av2_dir, config, names=("train", "val", "test"), limits=None, scene_cache=False):
    out, root = {}, scene_cache_root(scene_cache, data_dir, av2_dir)
    for split in names:
        limit = None if limits is None else limits.get(split)
        scenarios = ex.load_split_scenarios(data_dir, split, av2_dir, limit=limit, lazy=root is not None)
        scenes, kept, skipped = ex.prepare_split(scenarios, config, root)
        if not scenes:
            raise ValueError(f"split {split}: no usable scene (skipped: {skipped})")
        if skipped:
            print(f"{split}: kept {len(scenes)} of {len(scenarios)} scenes; skipped {skipped}")
        out[split] = (scenes, kept)
    return out


def run_settings(base: ex.RunSettings, steps=None, batch_size=None, validate_every=None, seed=None, workers=None,
                 backend=None, scheduler=None, side_by_side=False, ablations=None) -> ex.RunSettings:
    """``base`` with the sizes a command line gave. ``steps`` sets the steps of stages 1 and 2 (the grid
    BC trains stage 2's, the agent BC their sum: ``RunSettings.agent_bc_steps``); ``backend`` /
    ``scheduler``: where stage 1's shards run (``parallel.check_backend`` refuses a bad combination);
    ``ablations``: names of ``model.ABLATIONS`` (repeats dropped, order kept) or "all" (every variant).
    An option left at None / False (``steps``, ``batch_size``, ``validate_every``, ``ablations`` also
    at 0 / empty) keeps ``base``'s value."""
    changes = {}
    if steps:
        changes.update(stage1_steps=steps, stage2_steps=steps)
    if batch_size:
        changes["batch_size"] = batch_size
    if validate_every:
        changes["validate_every"] = validate_every
    if seed is not None:
        changes["seed"] = seed
    if workers is not None:
        changes["workers"] = workers
    if backend is not None:
        changes["backend"] = backend
    if scheduler is not None:
        changes["scheduler"] = scheduler
    if side_by_side:
        changes["side_by_side"] = True
    if ablations:
        changes["ablations"] = tuple(ABLATIONS) if "all" in ablations else tuple(dict.fromkeys(ablations))
    settings = replace(base, **changes)
    check_backend(settings.backend, settings.scheduler, settings.workers)     # before a folder or data is touched
    return settings


SETTINGS_OPTIONS = ("steps", "batch_size", "validate_every", "seed", "workers", "backend", "scheduler", "side_by_side",
                    "ablations")


def _scene_cache(args):
    """``scene_cache`` of a parsed ``train`` / ``run`` / ``evaluate`` command line: ``--scene-cache-dir``
    (a folder), ``--no-scene-cache`` (False) or ``SCENE_CACHE``; both flags at once raise ValueError."""
    if args.scene_cache_dir is not None and args.no_scene_cache:
        raise ValueError("--no-scene-cache and --scene-cache-dir contradict each other: pass one of them")
    return Path(args.scene_cache_dir) if args.scene_cache_dir is not None else (not args.no_scene_cache
                                                                                 and SCENE_CACHE)


def _settings(args) -> ex.RunSettings:
    """The RunSettings of a parsed ``train`` / ``run`` / ``evaluate`` command line: ``RunSettings()``
    with the options of ``SETTINGS_OPTIONS`` that command has (``evaluate`` has only ``--seed``)."""
    options = vars(args)
    return run_settings(ex.RunSettings(), **{name: options[name] for name in SETTINGS_OPTIONS if name in options})


def train_stage(run_dir, stage: str, settings: ex.RunSettings, data_dir=None, av2_dir=None,
                config_name: str | None = None, dtype: str | None = None, ablation: str = "full",
                allow_stale: bool = False, scene_cache=SCENE_CACHE) -> None:
    """``train``: ``stage`` "1" (encoders + reward head, MaxEnt), "2" (the decoder variant ``ablation``
    on the folder's best stage 1), "bc_grid" (the grid BC on it) or "bc" (the agent BC, for
    ``settings.agent_bc_steps``) into ``run_dir`` (resumed if present), on the train / val
    splits of ``data_dir`` (generated) or ``av2_dir`` (real Argoverse 2). ``config_name`` / ``dtype``:
    the model of a new folder (``_config_for``); ``allow_stale``: see ``provenance.check_data``;
    ``scene_cache``: True (the scenes in ``<data>/scene_cache/``, read per batch), False (in memory) or
    the cache's folder (``scene_cache_root``; the same numbers either way)."""
    provenance.check_data(data_dir, av2_dir, allow_stale)  # stale / mixed data: refused unless allow_stale
    run_dir = Path(run_dir)
    config = _config_for(run_dir, config_name, dtype)
    params1 = ex.load_best(run_dir / "stage1") if stage in ("2", "bc_grid") else None   # before the data
    data = _splits(data_dir, av2_dir, config, ("train", "val"), scene_cache=scene_cache)
    (train, _), (val, _) = data["train"], data["val"]
    with threadpool_limits(1):
        if stage == "1":
            ex.train_stage1(train, val, config, run_dir, settings)
        elif stage == "2":
            ex.train_stage2(params1, train, val, config, run_dir, settings, ablation=ablation)
        elif stage == "bc_grid":
            ex.train_bc_grid(params1, train, val, config, run_dir, settings)
        else:
            ex.train_bc(train, val, config, run_dir, settings)
    print(f"trained stage {stage}: {run_dir}")


def train_main(args) -> int:
    settings = _settings(args)
    if args.stage == "bc" and args.steps:                  # `train --stage bc --steps N`: N agent-BC steps
        settings = replace(settings, bc_steps=args.steps)
    train_stage(args.run, args.stage, settings, data_dir=args.data, av2_dir=args.av2_dir,
                config_name=args.config, dtype=args.dtype, ablation=args.ablation, allow_stale=args.allow_stale,
                scene_cache=_scene_cache(args))
    return 0


@contextmanager
def _phase(seconds: dict, name: str):
    """Store (wall seconds, CPU seconds of this process) of the with-block in ``seconds[name]``: on a
    shared machine the CPU seconds are the part that does not depend on what else runs."""
    wall, cpu = time.time(), time.process_time()
    yield
    seconds[name] = (time.time() - wall, time.process_time() - cpu)


def _clocked(job):
    """``job`` returning (its result, (wall, CPU) seconds): a time that also comes back from the child
    process of ``side_by_side``."""
    def clocked():
        seconds = {}
        with _phase(seconds, "job"):
            value = job()
        return value, seconds["job"]
    return clocked


def _train_all(train, val, config, run_dir, settings) -> dict:
    """Stage 1, then stage 2 for every ablation in ``settings.ablations`` and the grid BC, all on the same
    frozen stage-1 memos; and the agent-feature BC (beside the GoIRL stages, in a second process, with
    ``settings.side_by_side``). Returns the (wall, CPU) seconds of each ({name: (s, s)})."""
    def goirl():
        seconds = {}
        with _phase(seconds, "stage 1"):
            params1 = ex.train_stage1(train, val, config, run_dir, settings)
        cache = ex.Stage1Memo(params1, train, config, settings.batch_size)     # shared by every ablation
        val_cache = ex.Stage1Memo(params1, val[:settings.n_val], config)
        for ablation in settings.ablations:
            with _phase(seconds, f"stage 2 {ablation}"):
                ex.train_stage2(params1, train, val, config, run_dir, settings, ablation, cache, val_cache)
        with _phase(seconds, "grid BC"):
            ex.train_bc_grid(params1, train, val, config, run_dir, settings, cache, val_cache)
        return seconds

    def bc():
        seconds = {}
        with _phase(seconds, "agent BC"):
            ex.train_bc(train, val, config, run_dir, settings, progress=not settings.side_by_side)
        return seconds

    if settings.side_by_side:
        seconds, bc_seconds = side_by_side(goirl, bc)
    else:
        seconds, bc_seconds = goirl(), bc()
    return {**seconds, **bc_seconds}


def _relabel(named: dict, labels: dict) -> dict:
    """``named`` with the keys of ``labels`` renamed to their values, order kept (a list passes through)."""
    return {labels.get(k, k): v for k, v in named.items()} if isinstance(named, dict) else named


def _evaluate(run_dir, config, settings, data, out_dir, command, progress=True, split="test", pretrained=None,
              labels=None, reference="GoIRL", seconds=None):
    """Test metrics (``experiments.evaluate_all``), the barricade experiment, results and figures of
    ``run_dir``'s models and ``pretrained`` ({row name: (params1, params2)}) into ``out_dir``. ``labels``
    ({row: shown name}) renames rows in every output; ``reference``: the row the paired bootstrap
    compares with the others. ``seconds`` (a dict), when given, receives the (wall, CPU) seconds of each
    part."""
    (train, _), (test, test_scenarios) = data["train"], data["test"]
    labels, seconds = labels or {}, {} if seconds is None else seconds
    t0 = time.time()
    test_metrics = _clocked(lambda: ex.evaluate_all(run_dir, config, train, test, settings, progress=progress,
                                                    test_scenarios=test_scenarios, pretrained=pretrained))
    barricade_run = _clocked(lambda: barricade_experiment(run_dir, config, test_scenarios, test, settings,
                                                          limit=settings.n_barricade, train_scenes=train,
                                                          pretrained=pretrained))
    if settings.side_by_side:        # the metrics (the smaller job) in the second process
        ((barricade, examples), seconds["barricade"]), ((rows, preds), seconds["test metrics"]) = side_by_side(
            barricade_run, test_metrics)
    else:
        (rows, preds), seconds["test metrics"] = test_metrics()
        (barricade, examples), seconds["barricade"] = barricade_run()
    rows, preds, barricade, examples = (_relabel(d, labels) for d in (rows, preds, barricade, examples))
    meta = {"command": command, "split": split, "n_train": len(train), "n_test": len(test), "seed": settings.seed,
            "seconds": round(time.time() - t0, 1), "n_plans_eval": config.stage2.n_plans_eval}
    methods = [*(pretrained or {}), *(labels.get(m, m) for m in ex.FIGURE_METHODS)][:4]   # the checkpoint first
    with _phase(seconds, "results + figures"):
        result = ex.write_results(out_dir, rows, barricade, meta, reference=reference)
        figures = viz.write_figures(out_dir, test, preds, examples, methods=methods)
    print((Path(out_dir) / "results.md").read_text())
    print("figures:", ", ".join(str(f) for f in figures))
    return result


def evaluate_run(run_dir, settings: ex.RunSettings, data_dir=None, av2_dir=None, split: str = "test",
                 out_dir=None, allow_stale: bool = False, command: str | None = None,
                 scene_cache=SCENE_CACHE) -> None:
    """``evaluate``: every trained variant of ``run_dir`` and the baselines on ``split`` (metrics, the
    barricade experiment, figures) into ``out_dir`` (default ``<run>/results``). ``command``: recorded
    in the results (None: this process's ``sys.argv``); ``scene_cache`` as in ``train_stage``."""
    provenance.check_data(data_dir, av2_dir, allow_stale)  # stale / mixed data: refused unless allow_stale
    run_dir = Path(run_dir)
    config = _config_for(run_dir)
    settings = replace(settings, ablations=tuple(ABLATIONS))                          # every variant trained
    data = _splits(data_dir, av2_dir, config, ("train", split), scene_cache=scene_cache)
    data["test"] = data[split]
    command = " ".join(sys.argv) if command is None else command
    with threadpool_limits(1):
        _evaluate(run_dir, config, settings, data, out_dir or run_dir / "results", command, split=split)


def evaluate_main(args) -> int:
    evaluate_run(args.run, _settings(args), data_dir=args.data, av2_dir=args.av2_dir, split=args.split,
                 out_dir=args.out, allow_stale=args.allow_stale, command=args.command_line,
                 scene_cache=_scene_cache(args))
    return 0


def dataset_run(run_dir, settings: ex.RunSettings, data_dir=None, av2_dir=None, config_name: str | None = None,
                dtype: str | None = None, allow_stale: bool = False, command: str | None = None,
                scene_cache=SCENE_CACHE) -> None:
    """``run``, the scaled-down dataset run: stage 1, stage 2 for every ablation of ``settings``, both BCs,
    evaluation on test, the barricade experiment, into ``run_dir`` (resumed if present). Arguments as
    in ``train_stage`` and ``evaluate_run``."""
    provenance.check_data(data_dir, av2_dir, allow_stale)  # stale / mixed data: refused unless allow_stale
    run_dir = Path(run_dir)
    config = _config_for(run_dir, config_name, dtype)
    t0 = time.time()
    data = _splits(data_dir, av2_dir, config, scene_cache=scene_cache)
    (train, _), (val, _) = data["train"], data["val"]
    print(f"preprocessed {sum(len(v[0]) for v in data.values())} scenes in {time.time() - t0:.0f} s")
    command = " ".join(sys.argv) if command is None else command
    with threadpool_limits(1):
        _train_all(train, val, config, run_dir, settings)
        _evaluate(run_dir, config, settings, data, run_dir / "results", command)
    print(f"dataset run finished in {(time.time() - t0) / 60:.1f} min: {run_dir}")


def run_main(args) -> int:
    dataset_run(args.run, _settings(args), data_dir=args.data, av2_dir=args.av2_dir, config_name=args.config,
                dtype=args.dtype, allow_stale=args.allow_stale, command=args.command_line,
                scene_cache=_scene_cache(args))
    return 0


def _demo_label(settings: ex.RunSettings) -> str:
    """The demo-trained GoIRL's row name: "GoIRL (trained in the demo, N steps)", N the steps of each stage."""
    steps = (f"{settings.stage1_steps}" if settings.stage1_steps == settings.stage2_steps
             else f"{settings.stage1_steps} + {settings.stage2_steps}")
    return f"GoIRL (trained in the demo, {steps} steps)"


def _time_line(seconds: dict, wall: float, cpu: float) -> str:
    """One line: where the demo's seconds went, "wall/CPU" per part (parts run side by side in two
    processes joined by " | "), the total wall and CPU seconds (both processes) and the machine's load
    average (the wall seconds depend on what else runs)."""
    def parts(names):
        return ", ".join(f"{name} {seconds[name][0]:.1f}/{seconds[name][1]:.1f}" for name in names)
    goirl = [name for name in seconds if name.startswith(("stage ", "grid "))]
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    return (f"demo seconds (wall/CPU): {parts(['checkpoint', 'generate', 'preprocess'])}, train "
            f"{seconds['train'][0]:.1f} ({parts(goirl)} | {parts(['agent BC'])}), evaluate "
            f"{seconds['evaluate'][0]:.1f} ({parts(['test metrics'])} | {parts(['barricade'])}, then "
            f"{parts(['results + figures'])}); total {wall:.1f}/{cpu:.1f} (load average {load})")


def demo_run(out_dir, seed: int = 0, scene_cache=SCENE_CACHE) -> None:
    """``demo``: generate a small synthetic set, train both stages and BC briefly, evaluate them beside the
    pre-trained checkpoint (``checkpoint.load_pretrained``: the first row of the tables and figures),
    write figures, and print where the seconds went (``_time_line``); ``scene_cache`` as in ``train_stage``
    (True: in ``<out>/data/scene_cache/``)."""
    from goirl_ref.scene.synthetic.dataset import generate_dataset
    out = Path(out_dir)
    t0, cpu0 = time.time(), os.times()
    seconds = {}
    _refuse_other_config(out, GoIRLConfig.named(DEMO_CONFIG), "python -m goirl_ref demo")
    with _phase(seconds, "checkpoint"):
        pretrained_config, params1, params2 = load_pretrained()
    if pretrained_config != GoIRLConfig.named(DEMO_CONFIG):
        raise ValueError(f"{CHECKPOINT_DIR}/config.json is not config {DEMO_CONFIG}, the demo's: the demo scores "
                         f"both models on the same preprocessed scenes")
    data_dir = out / "data"
    # No demo test scene is a training scene of the checkpoint: those are the train split of its data seed
    # D (meta.json), chunk c drawn from default_rng([D, 0, c]) (scene.synthetic.dataset); the demo's test
    # chunk c is default_rng([seed, 2, c]), whose split code 2 is not 0, another stream for every seed.
    with _phase(seconds, "generate"):
        generate_dataset(data_dir, **DEMO_SIZES, seed=seed, progress=False)
    config = _config_for(out, DEMO_CONFIG)
    settings = replace(DEMO_SETTINGS, seed=seed)
    with _phase(seconds, "preprocess"):
        data = _splits(str(data_dir), None, config, scene_cache=scene_cache)
    (train, _), (val, _) = data["train"], data["val"]
    trained = _demo_label(settings)
    labels = {"GoIRL": trained, ex.SNAPPED: f"{trained}, modes snapped to lane routes"}
    with threadpool_limits(1):
        with _phase(seconds, "train"):
            seconds.update(_train_all(train, val, config, out, settings))
        with _phase(seconds, "evaluate"):
            _evaluate(out, config, settings, data, out / "results", "python -m goirl_ref demo", progress=False,
                      pretrained={PRETRAINED_NAME: (params1, params2)}, labels=labels, reference=PRETRAINED_NAME,
                      seconds=seconds)
    cpu = sum(os.times()[:4]) - sum(cpu0[:4])         # user + system, this process and its finished children
    print(_time_line(seconds, time.time() - t0, cpu))
    print(f"demo finished in {time.time() - t0:.0f} s; results in {out / 'results'}")


def demo_main(args) -> int:
    demo_run(args.out, args.seed)
    return 0


def generate_main(args) -> int:
    """``generate``: synthetic train / val / test splits, their manifest and a realism report in ``--out``
    (the test split beside the real logs of ``REAL_LOGS_DIR`` when they are there); ``--focal-mix``,
    ``--real-maps`` / ``--real-map-share`` (traffic on crops of Argoverse 2 maps in the layout mix)."""
    from goirl_ref.scene.synthetic.dataset import REAL_LOGS_DIR, generate_dataset
    mix = {} if args.focal_mix == "synthetic" else dict(focal_mix=args.focal_mix)
    if args.real_maps is not None and args.real_map_share == 0:
        print(f"--real-map-share is 0: the maps of {args.real_maps} are checked but no scene is made on them")
    manifest = generate_dataset(args.out, args.n_train, args.n_val, args.n_test, args.seed, progress=True,
                                allow_stale=args.allow_stale, real_logs=REAL_LOGS_DIR, real_maps=args.real_maps,
                                real_map_share=args.real_map_share, **mix)
    print(f"wrote {manifest['written']} scenes, kept {manifest['skipped']} existing ones in {args.out}")
    print(provenance.describe(manifest))
    report_file = Path(args.out) / "realism_report.md"
    if report_file.exists():
        print(report_file.read_text())
    if "comparison" in manifest.get("report", {}):
        print(f"synthetic beside the real logs of {REAL_LOGS_DIR}: {Path(args.out) / 'realism_comparison.md'}")
    return 0


def convert_sensor_logs_main(args) -> int:
    """``convert-sensor-logs IN_DIR OUT_DIR``: every window of the sensor logs as an AV2 scenario folder."""
    from goirl_ref.scene.av2_sensor import convert_sensor_logs
    counts = convert_sensor_logs(args.in_dir, args.out_dir, args.n_observed, args.n_future, args.stride)
    for log_id, n in counts.items():
        print(f"{log_id}: {n} windows")
    print(f"wrote {sum(counts.values())} scenario folders to {Path(args.out_dir) / 'test'} "
          f"(read them with --av2-dir {args.out_dir})")
    return 0


def evaluate_real_main(args) -> int:
    """``evaluate-real --run RUN --logs IN_DIR --out OUT``: a trained run on real sensor-log windows."""
    from goirl_ref.real_eval import evaluate_real
    with threadpool_limits(1):
        evaluate_real(args.run, args.logs, args.out, args.data, args.n_observed, args.n_future, args.stride,
                      args.seed, command=args.command_line)
    print((Path(args.out) / "results.md").read_text())
    print("figures:", Path(args.out) / "figures" / "predictions.png")
    return 0


def checkpoint_main(args) -> int:
    """``checkpoint --run RUN --data DATA [--out DIR]``: ``checkpoint.write_checkpoint`` (default folder
    ``checkpoint.CHECKPOINT_DIR``); prints where it went and the toy-split metrics it recorded."""
    from goirl_ref.checkpoint import CHECKPOINT_DIR, write_checkpoint
    out = CHECKPOINT_DIR if args.out is None else Path(args.out)
    with threadpool_limits(1):
        meta = write_checkpoint(args.run, args.data, out)
    toy = meta["toy_split"]
    print(f"wrote {out} (meta.json, README.md); toy split: minFDE6 {toy['min_fde6']:.3f}, MR6 {toy['mr6']:.3f}, "
          f"brier-minFDE6 {toy['brier_min_fde6']:.3f}")
    return 0


def benchmark_main(args) -> int:
    """``benchmark [NAMES]``: run ``benchmarks/bench_<name>.py`` of the source checkout (default: all) with its
    default settings, as ``python benchmarks/bench_<name>.py`` would: its folder on ``sys.path`` (the scripts
    import their sibling ``bench_common``) and no arguments of ours in ``sys.argv``."""
    import runpy
    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    paths = [bench / f"bench_{name}.py" for name in args.names or ["irl", "stage1", "stage2"]]
    for path in paths:
        if not path.exists():
            raise SystemExit(f"no benchmark {path} (benchmarks live in the source checkout)")
    for path in paths:
        argv, sys.argv = sys.argv, [str(path)]
        sys.path.insert(0, str(bench))
        try:
            runpy.run_path(str(path), run_name="__main__")
        finally:
            sys.argv = argv
            sys.path.remove(str(bench))
    return 0
