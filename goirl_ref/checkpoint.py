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
(``python -m goirl_ref.checkpoint --run RUN --data DATA``).

The toy split is every committed scene ``toy_data/*.npz`` (two per layout family and the barricaded
crossing; ``scene.synthetic.toy_data``). They come from their own generator seed, so none of them is a
training scene of the checkpoint; and, being committed files rather than regenerated ones, they carry the
same floats on every machine.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np

from goirl_ref import model, nn
from goirl_ref.experiments import Stage1Memo, goirl_predict_all, log_steps, prepare
from goirl_ref.metrics import forecasting_metrics, summarize
from goirl_ref.scene.npz import load_scenario_npz
from goirl_ref.scene.synthetic.dataset import DEFAULT_SIZES

TOY_DIR = Path(__file__).resolve().parents[1] / "toy_data"
CHECKPOINT_DIR = TOY_DIR / "checkpoint"
PRETRAINED_NAME = "GoIRL (pre-trained checkpoint, toy_data/checkpoint)"   # its row in result tables
FILES = ("config.json", "stage1/best.npz", "stage2_full/best.npz")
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


def write_checkpoint(run_dir, data_dir, out_dir=CHECKPOINT_DIR) -> dict:
    """Copy a finished dataset run's config and GoIRL best parameters into ``out_dir`` and write its
    ``meta.json`` (returned): the commands that made it (``generate`` from the manifest's seed and counts,
    ``run`` from ``results/results.json``, this one), the data manifest's seed, counts and fingerprints,
    the kept steps (``best.json``) and steps trained, the test metrics, the files' sha256 and the
    toy-split metrics of the copied model."""
    run_dir, data_dir, out_dir = Path(run_dir), Path(data_dir), Path(out_dir)
    for name in FILES:
        (out_dir / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(run_dir / name, out_dir / name)
    manifest = json.loads((data_dir / "manifest.json").read_text())
    results = json.loads((run_dir / "results" / "results.json").read_text())
    config = model.GoIRLConfig.from_json((out_dir / "config.json").read_text())
    params1, params2 = nn.load_npz(out_dir / FILES[1]), nn.load_npz(out_dir / FILES[2])
    scenes, names = toy_split(config)
    seed, counts = manifest["settings"]["seed"], manifest["counts"]
    sizes = "".join(f" --n-{split} {n}" for split, n in counts.items() if n != DEFAULT_SIZES[split])
    kept = {}
    for stage, score in (("stage1", "val_nll"), ("stage2_full", "val_brier_min_fde6")):
        best = json.loads((run_dir / stage / "best.json").read_text())
        kept[stage] = {"step": best["step"], score: best["score"], "steps_trained": len(log_steps(run_dir / stage))}
    meta = {
        "dtype": "float64",
        "commands": [f"python -m goirl_ref generate --out {data_dir} --seed {seed}{sizes}", results["meta"]["command"],
                     f"python -m goirl_ref.checkpoint --run {run_dir} --data {data_dir}"],
        "data": {"seed": seed, "counts": counts,
                 "code_fingerprint": manifest["code_fingerprint"],
                 "content_fingerprints": manifest["content_fingerprints"],
                 "package_version": manifest["package_version"], "versions": manifest["versions"]},
        "kept": kept,
        "test_metrics_k6": {"n_test": results["meta"]["n_test"], **results["metrics"]["GoIRL"]["k6"]},
        "sha256": {name: _sha256(out_dir / name) for name in FILES},
        "toy_split": {"scenes": names, "plan_seed": TOY_PLAN_SEED,
                      **toy_metrics(config, params1, params2, scenes)},
    }
    (out_dir / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    return meta


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m goirl_ref.checkpoint", description=write_checkpoint.__doc__)
    parser.add_argument("--run", required=True, help="a finished `python -m goirl_ref run` folder")
    parser.add_argument("--data", required=True, help="the generated data folder it was trained on")
    parser.add_argument("--out", default=str(CHECKPOINT_DIR))
    args = parser.parse_args(argv)
    meta = write_checkpoint(args.run, args.data, args.out)
    print(json.dumps(meta["toy_split"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
