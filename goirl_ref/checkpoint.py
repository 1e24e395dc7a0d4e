"""The pre-trained GoIRL model committed in ``toy_data/checkpoint/`` and its metrics on the toy split.

The folder has a run folder's layout (``experiments``), GoIRL only::

    config.json            the GoIRLConfig it was trained with (float64)
    stage1/best.npz        stage 1 (encoders, fusion, adaptor, reward head), kept by validation NLL
    stage2_full/best.npz   stage 2 (the decoder, ablation "full"), kept by validation brier-minFDE6
    meta.json              how it was made (commands, data seed and fingerprints, kept steps, test
                           metrics), the sha256 of every file above, and ``toy_split``: the metrics of
                           ``toy_metrics`` on the committed toy scenes, which tests/test_checkpoint.py
                           reproduces
    README.md              the same for a reader

``load_pretrained()`` returns (config, params1, params2), checked against ``meta.json``'s hashes and the
parameter shapes the config implies. ``write_checkpoint`` assembles the folder from a finished dataset run
and its generated data (``python -m goirl_ref checkpoint --run RUN --data DATA``); the README is
``checkpoint_readme(meta)``, written with it, so its commands and numbers are meta.json's.

The toy split is every committed scene ``toy_data/*.npz`` (two per layout family and the barricaded
crossing; ``scene.synthetic.toy_data``). They come from their own generator seed, so none of them is a
training scene of the checkpoint; and, being committed files rather than regenerated ones, they carry the
same floats on every machine.
"""
from __future__ import annotations

import hashlib
import json
import shlex
import shutil
import textwrap
from pathlib import Path

import numpy as np

from goirl_ref import model, nn
from goirl_ref.experiments.data import Stage1Memo, prepare
from goirl_ref.experiments.evaluation import goirl_predict_all
from goirl_ref.experiments.training import log_steps
from goirl_ref.metrics import forecasting_metrics, summarize
from goirl_ref.scene.npz import load_scenario_npz
from goirl_ref.scene.synthetic.dataset import DEFAULT_SIZES, _settings as generator_settings
from goirl_ref.scene.synthetic.real_maps import map_files_record

REPO = Path(__file__).resolve().parents[1]
TOY_DIR = REPO / "toy_data"
CHECKPOINT_DIR = TOY_DIR / "checkpoint"
PRETRAINED_NAME = "GoIRL (pre-trained checkpoint)"      # its row in result tables (the demo's)
FILES = ("config.json", "stage1/best.npz", "stage2_full/best.npz")
# where the recorded commands put a run / data folder that lies outside the repository: the command
# line's own defaults (``run --run``, ``generate --out`` / ``run --data``), so they read as typed in a checkout
DEFAULT_RUN, DEFAULT_DATA = "runs/dataset", "data/synthetic"
TOY_PLAN_SEED = 0         # plan sampling of toy_metrics: goirl_predict_all(seed=TOY_PLAN_SEED)
TOY_METRICS = ("min_fde6", "mr6", "brier_min_fde6")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _check_params(params: dict, expected: dict, path: Path):
    """ValueError naming ``path`` and the first key whose presence, shape, dtype or finiteness is wrong."""
    missing, extra = sorted(set(expected) - set(params)), sorted(set(params) - set(expected))
    if missing or extra:
        raise ValueError(f"load_pretrained: {path} does not hold the parameters of its config.json "
                         f"(missing {missing[:3]}, unexpected {extra[:3]})")
    for key, value in expected.items():
        got = params[key]
        if got.shape != value.shape or got.dtype != np.float64:
            raise ValueError(f"load_pretrained: {path}: {key} is {got.dtype} {got.shape}, the config needs "
                             f"float64 {value.shape}")
        if not np.all(np.isfinite(got)):
            raise ValueError(f"load_pretrained: {path}: {key} holds NaN or inf")


def load_pretrained(folder=CHECKPOINT_DIR):
    """(config, params1, params2) of the checkpoint in ``folder``.

    Raises ValueError (one line, naming the file) when a file is missing, a file's sha256 differs from
    the one ``meta.json`` records (corrupt or replaced), the config does not parse, or a parameter is
    missing, of another shape than the config implies, not float64, or not finite."""
    folder = Path(folder)
    meta_path = folder / "meta.json"
    for path in (meta_path, *(folder / name for name in FILES)):
        if not path.is_file():
            raise ValueError(f"load_pretrained: {path} is missing (the checkpoint folder needs "
                             f"meta.json, {', '.join(FILES)})")
    try:
        hashes = json.loads(meta_path.read_text())["sha256"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"load_pretrained: {meta_path} is not a checkpoint meta.json with a sha256 field "
                         f"({type(exc).__name__}: {exc})") from exc
    for name in FILES:
        if hashes.get(name) != _sha256(folder / name):
            raise ValueError(f"load_pretrained: {folder / name} does not match its sha256 in meta.json "
                             f"(corrupt or replaced)")
    config = model.GoIRLConfig.from_json((folder / "config.json").read_text())
    params1 = nn.load_npz(folder / "stage1" / "best.npz")
    params2 = nn.load_npz(folder / "stage2_full" / "best.npz")
    fresh1, fresh2 = model.init_goirl(np.random.default_rng(0), config)
    _check_params(params1, fresh1, folder / "stage1" / "best.npz")
    _check_params(params2, fresh2, folder / "stage2_full" / "best.npz")
    return config, params1, params2


def toy_split(config):
    """The committed toy scenes ``toy_data/*.npz`` that ``experiments.prepare`` keeps under ``config``:
    (scenes, their file names)."""
    paths = sorted(TOY_DIR.glob("*.npz"))
    scenarios = [load_scenario_npz(p) for p in paths]
    scenes, kept, _ = prepare(scenarios, config)
    names = {id(s): p.name for s, p in zip(scenarios, paths)}
    return scenes, [names[id(s)] for s in kept]


def toy_metrics(config, params1, params2, scenes, seed: int = TOY_PLAN_SEED) -> dict:
    """GoIRL's K = 6 minFDE, miss rate and brier-minFDE on ``scenes``: stage 1 in batches of 8
    (``Stage1Memo``), then ``goirl_predict_all`` with plan-sampling seed ``seed``."""
    pred, prob = goirl_predict_all(params2, Stage1Memo(params1, scenes, config), scenes, config, seed=seed)
    gt, _ = model.focal_future(scenes, config.stage2.t_f)
    s = summarize(forecasting_metrics(pred, prob, gt, k=6))
    return dict(zip(TOY_METRICS, (s["min_fde"], s["miss"], s["brier_min_fde"])))


def _shown_path(path, default: str) -> str:
    """``path`` relative to the repository root when it lies inside it, else ``default``: the recorded
    commands name no folder of the machine that made the checkpoint."""
    try:
        return Path(path).resolve().relative_to(REPO).as_posix()
    except ValueError:
        return default


def _portable_command(command: str, paths: dict) -> str:
    """``command`` with the value of every option of ``paths`` ({"--run": "runs/dataset", ...}) replaced,
    in both spellings ``--run X`` and ``--run=X``."""
    words = shlex.split(command)
    for i, word in enumerate(words):
        option = word.split("=", 1)[0]
        if option in paths and "=" in word:
            words[i] = f"{option}={paths[option]}"
        elif word in paths and i + 1 < len(words):
            words[i + 1] = paths[word]
    return shlex.join(words)


def _committed_maps(files: list) -> Path:
    """The file or folder under ``toy_data`` whose map files are exactly ``files`` (a manifest's
    ``settings.real_maps.files``: name and sha256 prefix): the widest folder that holds them and no
    other map, else the one file. ValueError when they are not all committed."""
    found = [next((p for p in sorted(TOY_DIR.rglob(r["file"])) if map_files_record(p) == [r]), None)
             for r in files]
    if not found or None in found:
        missing = [r["file"] for r, p in zip(files, found) if p is None]
        raise ValueError(f"write_checkpoint: the data's real maps {missing} are not committed under {TOY_DIR}, "
                         f"so no generate command line here can remake the data")
    best = found[0] if len(found) == 1 else None
    folder = found[0].parent
    while folder != TOY_DIR.parent:
        if all(folder in p.parents for p in found) and map_files_record(folder) == files:
            best = folder
        folder = folder.parent
    if best is None:
        raise ValueError(f"write_checkpoint: no folder under {TOY_DIR} holds exactly the data's real maps")
    return best


def generate_command(manifest: dict, out: str) -> str:
    """The ``python -m goirl_ref generate`` line that writes the data of ``manifest`` into ``out``: seed,
    counts other than the defaults, ``--focal-mix`` and ``--real-maps`` / ``--real-map-share``. ValueError
    when that line would make other settings than the manifest's (data written by a script, with options
    the command line does not have)."""
    settings, counts = manifest["settings"], manifest["counts"]
    words = ["python", "-m", "goirl_ref", "generate", "--out", out, "--seed", str(settings["seed"])]
    words += [w for split, n in counts.items() if n != DEFAULT_SIZES[split] for w in (f"--n-{split}", str(n))]
    options, maps, share = {}, None, 0.0
    focal_mix = settings["traffic"].get("focal_mix", "synthetic")
    if focal_mix != "synthetic":                 # what ``commands.generate_main`` passes for --focal-mix
        options["focal_mix"] = focal_mix
        words += ["--focal-mix", focal_mix]
    if "real_maps" in settings:
        share, maps = settings["real_maps"]["share"], _committed_maps(settings["real_maps"]["files"])
        words += ["--real-maps", maps.relative_to(REPO).as_posix(), "--real-map-share", repr(share)]
    made = generator_settings(settings["seed"], 48, 20, 30, options, maps, share)   # generate's fixed sizes
    if json.loads(json.dumps(made)) != settings:
        raise ValueError("write_checkpoint: the data's manifest settings are not those of any `python -m goirl_ref "
                         "generate` command line (chunk size, window lengths or traffic options differ)")
    return shlex.join(words)


def config_name(config) -> str:
    """The name in ``model.CONFIG_NAMES`` of the float64 config ``config`` is; ValueError if none."""
    for name in model.CONFIG_NAMES:
        if config == model.GoIRLConfig.named(name):
            return name
    raise ValueError(f"write_checkpoint: the run's config.json is none of the float64 configs "
                     f"{', '.join(model.CONFIG_NAMES)} (a checkpoint is one of them, in float64)")


def parameter_counts(params: dict) -> dict:
    """{"arrays": number of arrays, "values": number of floats} of a parameter dict."""
    return {"arrays": len(params), "values": int(sum(v.size for v in params.values()))}


def write_checkpoint(run_dir, data_dir, out_dir=CHECKPOINT_DIR) -> dict:
    """Copy a finished dataset run's config and GoIRL best parameters into ``out_dir`` and write its
    ``meta.json`` (returned) and ``README.md`` (``checkpoint_readme``).

    meta.json holds the commands that remake the folder (``generate_command`` from the data manifest, the
    run's own from ``results/results.json``, this one; run and data folders as repo-relative paths, or
    the command line's defaults when they lie outside the repository), the config's name, the data
    manifest's seed, counts and fingerprints, the kept steps (``best.json``) and steps trained, the
    parameter counts, the K = 6 test metrics of every row of the run's results, the files' sha256 and
    ``toy_split``: ``toy_metrics`` of the copied model. ValueError (one line) when the run is not a
    float64 named config or its data cannot be remade by a command line, before anything is written."""
    run_dir, data_dir, out_dir = Path(run_dir), Path(data_dir), Path(out_dir)
    for path in (run_dir / "results" / "results.json", data_dir / "manifest.json", *(run_dir / n for n in FILES)):
        if not path.is_file():
            raise ValueError(f"write_checkpoint: {path} is missing (a finished `python -m goirl_ref run` folder "
                             f"and its generated data are needed)")
    config = model.GoIRLConfig.from_json((run_dir / "config.json").read_text())
    name = config_name(config)                   # before anything is copied
    manifest = json.loads((data_dir / "manifest.json").read_text())
    results = json.loads((run_dir / "results" / "results.json").read_text())
    run, data = _shown_path(run_dir, DEFAULT_RUN), _shown_path(data_dir, DEFAULT_DATA)
    commands = [generate_command(manifest, data),
                _portable_command(results["meta"]["command"], {"--run": run, "--data": data}),
                shlex.join(["python", "-m", "goirl_ref", "checkpoint", "--run", run, "--data", data])]
    kept = {}
    for stage, score in (("stage1", "val_nll"), ("stage2_full", "val_brier_min_fde6")):
        best = json.loads((run_dir / stage / "best.json").read_text())
        kept[stage] = {"step": best["step"], score: best["score"], "steps_trained": len(log_steps(run_dir / stage))}
    for file in FILES:
        (out_dir / file).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(run_dir / file, out_dir / file)
    params1, params2 = nn.load_npz(out_dir / FILES[1]), nn.load_npz(out_dir / FILES[2])
    scenes, names = toy_split(config)
    meta = {
        "config": name,
        "dtype": "float64",
        "commands": commands,
        "data": {"seed": manifest["settings"]["seed"], "counts": manifest["counts"],
                 "code_fingerprint": manifest["code_fingerprint"],
                 "content_fingerprints": manifest["content_fingerprints"],
                 "package_version": manifest["package_version"], "versions": manifest["versions"]},
        "kept": kept,
        "parameters": {"stage1": parameter_counts(params1), "stage2_full": parameter_counts(params2)},
        "test": {"split": results["meta"].get("split", "test"), "n_test": results["meta"]["n_test"],
                 "n_plans_eval": results["meta"].get("n_plans_eval"), "plan_seed": results["meta"]["seed"],
                 "k6": {method: row["k6"] for method, row in results["metrics"].items()}},
        "sha256": {file: _sha256(out_dir / file) for file in FILES},
        "toy_split": {"scenes": names, "plan_seed": TOY_PLAN_SEED,
                      **toy_metrics(config, params1, params2, scenes)},
    }
    (out_dir / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    (out_dir / "README.md").write_text(checkpoint_readme(meta))
    return meta


README_COLUMNS = (("minADE6", "min_ade"), ("minFDE6", "min_fde"), ("MR6", "miss"), ("brier-minFDE6", "brier_min_fde"),
                  ("Brier6", "brier"))


def _metric_rows(k6: dict) -> list:
    """Markdown rows of ``meta["test"]["k6"]`` ({method: K = 6 summary}), the run's GoIRL (this checkpoint) first."""
    order = ["GoIRL"] + [m for m in k6 if m != "GoIRL"]
    return [f"| {'GoIRL (this checkpoint)' if m == 'GoIRL' else m} | "
            + " | ".join(f"{k6[m][key]:.3f}" for _, key in README_COLUMNS) + " |" for m in order if m in k6]


def _paragraph(text: str) -> str:
    """``text`` wrapped at 110 characters (words and inline code kept whole)."""
    return textwrap.fill(text, width=110, break_long_words=False, break_on_hyphens=False)


def checkpoint_readme(meta: dict) -> str:
    """The checkpoint folder's README.md: a function of its ``meta.json`` alone, written by
    ``write_checkpoint`` and compared with the file by tests/test_checkpoint.py, so it cannot drift."""
    data, kept, params, test, toy = meta["data"], meta["kept"], meta["parameters"], meta["test"], meta["toy_split"]
    counts, prints = data["counts"], data["content_fingerprints"]
    versions = ", ".join(f"{k} {v}" for k, v in data["versions"].items())
    stage1, stage2 = kept["stage1"], kept["stage2_full"]
    return "\n".join([
        "# toy_data/checkpoint", "",
        _paragraph("Written by `python -m goirl_ref checkpoint` (`goirl_ref.checkpoint.write_checkpoint`) from "
                   "`meta.json`: change the code or re-write the folder rather than editing this file."), "",
        _paragraph(f"A pre-trained GoIRL model (both stages, ablation `full`, config `{meta['config']}`, "
                   f"{meta['dtype']}), so that the demo and the tutorials can show what a trained model does "
                   "without training one. Load it with"), "",
        "    from goirl_ref.checkpoint import load_pretrained",
        "    config, params1, params2 = load_pretrained()", "",
        _paragraph("which checks every file against the sha256 in `meta.json` and every parameter's shape against "
                   "`config.json`."), "",
        "| file | what |", "|---|---|",
        f"| `config.json` | the `GoIRLConfig` of the run (`GoIRLConfig.named(\"{meta['config']}\")`) |",
        f"| `stage1/best.npz` | stage 1 (encoders, fusion, adaptor, reward head): {params['stage1']['arrays']} arrays, "
        f"{params['stage1']['values']:,} parameters |",
        f"| `stage2_full/best.npz` | stage 2 (the decoder): "
        f"{params['stage2_full']['arrays']} arrays, {params['stage2_full']['values']:,} parameters |",
        "| `meta.json` | the commands, data seed and fingerprints, kept steps, test metrics, sha256 of the files "
        "above, the toy-split metrics |", "",
        "## How it was made", "",
        "From the repository root:", "",
        *(f"    {command}" for command in meta["commands"]), "",
        _paragraph(f"The data: synthetic, generator seed {data['seed']}, {counts['train']} train / {counts['val']} "
                   f"val / {counts['test']} test scenes; the manifest's code fingerprint `{data['code_fingerprint']}`, "
                   f"content fingerprints train `{prints['train']}`, val `{prints['val']}`, test `{prints['test']}` "
                   f"(package {data['package_version']}; {versions}). Training: stage 1 {stage1['steps_trained']} "
                   f"steps, kept step {stage1['step']} (validation NLL {stage1['val_nll']:.3f}); stage 2 "
                   f"{stage2['steps_trained']} steps, kept step {stage2['step']} (validation brier-minFDE6 "
                   f"{stage2['val_brier_min_fde6']:.3f}). The run's other models are not shipped."), "",
        "## Metrics", "",
        _paragraph(f"On the run's {test['n_test']} {test['split']} scenes (its `results/results.md`, "
                   f"{test['n_plans_eval']} plans, plan seed {test['plan_seed']}), K = 6:"), "",
        "| method | " + " | ".join(col for col, _ in README_COLUMNS) + " |", "|---" * (len(README_COLUMNS) + 1) + "|",
        *_metric_rows(test["k6"]), "",
        _paragraph(f"On the {len(toy['scenes'])} committed toy scenes `toy_data/*.npz` "
                   f"(`goirl_ref.checkpoint.toy_metrics`, plan seed {toy['plan_seed']}): minFDE6 "
                   f"{toy['min_fde6']:.3f}, MR6 {toy['mr6']:.3f}, brier-minFDE6 {toy['brier_min_fde6']:.3f}, recorded "
                   "in `meta.json` (`toy_split`) and reproduced by `tests/test_checkpoint.py`. The toy scenes come "
                   "from their own generator seed (`scene.synthetic.toy_data.SEED`): none of them is a training "
                   "scene."), ""])
