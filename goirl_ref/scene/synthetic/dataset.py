"""The scaled-down synthetic dataset: train / val / test splits of ``.npz`` scenes + a realism report.

``generate_dataset`` writes ``<out>/<split>/scene_000123.npz`` (one ``Scenario`` per file, written with
``save_scenario_npz``) and ``<out>/manifest.json`` (seed, counts, generator settings, versions, code and
content fingerprints: ``provenance``). Scenes
are made in chunks of ``chunk_size``; chunk c of a split is drawn from
``np.random.default_rng([seed, split_code, c])`` with ``make_scenarios``, so every file is a function of
(seed, split, index) alone: an interrupted run resumes by skipping the chunks whose files all load,
and asking for more scenes later keeps the existing ones. Files are written to a temporary name and
renamed, so a crash never leaves a truncated scene under its final name.

The manifest of a finished folder stays as it is while a rerun re-checks the files; it is rewritten
(``complete: false``) only before the first scene file is (re)written, and always atomically
(temporary file + rename), so an interrupted re-check never marks good data unfinished.

``realism.realism_report`` summarises a split (focal speed / acceleration / yaw rate / distance,
kinematic kinds, manoeuvre shares, layouts, the constant-velocity baseline); ``generate_dataset``
writes it for the test split and, when the real sensor logs are there, ``realism.realism_comparison``
of that split beside them.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from goirl_ref import __version__
from goirl_ref.scene import provenance
from goirl_ref.scene.npz import load_generated_split, load_scenario_npz, save_scenario_npz  # noqa: F401
from goirl_ref.scene.synthetic.layouts import LAYOUT_WEIGHTS, LAYOUTS, make_scenarios
from goirl_ref.scene.synthetic.real_maps import CROP_HALF, load_real_maps, map_files_record
# realism_report / report_markdown / write_report stay importable from here (the dataset's report)
from goirl_ref.scene.synthetic.realism import (REAL_LOGS_DIR, real_windows, realism_comparison, realism_report,
                                               report_markdown, write_report)  # noqa: F401
from goirl_ref.scene.synthetic.recording import settings_dict, split_options

GENERATOR_VERSION = "goirl-ref-synthetic-v1"
SPLITS = ("train", "val", "test")
SPLIT_CODES = dict(train=0, val=1, test=2)
DEFAULT_SIZES = dict(train=2000, val=300, test=300)


def scene_path(out_dir, split: str, index: int) -> Path:
    return Path(out_dir) / split / f"scene_{index:06d}.npz"


def _runs_per_batch(chunk_size: int) -> int:
    """Traffic runs simulated together for one chunk (about 3 scenes come from a run)."""
    return min(16, -(-int(chunk_size) // 3))


def _settings(seed, chunk_size, n_observed, n_future, options, real_maps=None, real_map_share: float = 0.0) -> dict:
    """The manifest's ``settings``; with ``real_map_share`` > 0 also ``real_maps``: the share, the crop size
    and the name and content hash of every map file (a folder made without real maps has no such key)."""
    traffic, recording = split_options(**options)
    settings = dict(format=GENERATOR_VERSION, seed=int(seed), chunk_size=int(chunk_size),
                    runs_per_batch=_runs_per_batch(chunk_size), n_observed=int(n_observed),
                    n_future=int(n_future), layouts=list(LAYOUTS), layout_weights=LAYOUT_WEIGHTS,
                    traffic=json.loads(json.dumps(settings_dict(traffic, recording))))
    if real_map_share > 0:
        settings["real_maps"] = dict(share=float(real_map_share), crop_half=CROP_HALF,
                                     files=map_files_record(real_maps))
    return settings


def _write_manifest(path: Path, manifest: dict) -> None:
    """Write ``manifest`` as JSON to a temporary name and rename it onto ``path`` (never half written)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, path)


def _loads(path: Path) -> bool:
    try:
        load_scenario_npz(path)
        return True
    except ValueError:
        return False


def generate_dataset(out_dir, n_train: int = DEFAULT_SIZES["train"], n_val: int = DEFAULT_SIZES["val"],
                     n_test: int = DEFAULT_SIZES["test"], seed: int = 0, progress: bool = True, chunk_size: int = 48,
                     n_observed: int = 20, n_future: int = 30, report: bool = True, allow_stale: bool = False,
                     real_logs=None, real_maps=None, real_map_share: float = 0.0, **options) -> dict:
    """Write the three splits into ``out_dir`` (resumable) and return the manifest.

    ``options``: ``TrafficConfig`` / ``RecordingConfig`` fields. A folder holding a manifest with other settings (seed, chunk
    size, lengths, options, generator version) or made by other generator code is refused with
    ``provenance.StaleDataError`` (a ValueError) rather than mixed, unless ``allow_stale``. With
    ``report`` the realism report of the test split (or of the largest non-empty split) is written to
    ``realism_report.json`` / ``.md``, and, if ``real_logs`` (a folder of sensor logs; None: none) is
    a folder, ``realism_comparison.json`` / ``.md`` / ``.png`` of that split beside the real windows.

    ``real_maps``: an Argoverse 2 map archive JSON or a folder of them (``real_maps.load_real_maps``);
    with ``real_map_share`` > 0 that share of the traffic runs is on crops of those maps (the
    ``real_map`` layout, ``make_scenarios``). With the default share 0 the scenes and the settings are
    those made without real maps.
    """
    out_dir = Path(out_dir)
    counts = dict(train=int(n_train), val=int(n_val), test=int(n_test))
    if any(n < 0 for n in counts.values()) or int(chunk_size) < 1:
        raise ValueError(f"generate_dataset: counts must be >= 0 and chunk_size >= 1, got {counts}, {chunk_size}")
    share = float(real_map_share)
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"generate_dataset: real_map_share must be in [0, 1], got {real_map_share}")
    if share > 0 and real_maps is None:
        raise ValueError("generate_dataset: real_map_share > 0 needs real_maps (a map archive JSON or a folder)")
    maps = None if real_maps is None else load_real_maps(real_maps, split_options(**options)[0])
    settings = _settings(seed, chunk_size, n_observed, n_future, options, real_maps, share)
    manifest_path = out_dir / "manifest.json"
    stale = provenance.refuse_other_dataset(manifest_path, settings, allow_stale)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = dict(settings=settings, counts=counts, package_version=__version__, **provenance.made_by(),
                    complete=False, **(dict(stale=stale) if stale else {}))
    marked = not manifest_path.exists()       # a new folder is marked unfinished at once
    if marked:
        _write_manifest(manifest_path, manifest)
    written = skipped = 0
    for split in SPLITS:
        n = counts[split]
        with tqdm(total=n, desc=f"generate {split}", unit="scene", disable=not progress) as bar:
            for chunk in range(-(-n // chunk_size)):                      # ceil(n / chunk_size)
                indices = range(chunk * chunk_size, min(n, (chunk + 1) * chunk_size))
                paths = [scene_path(out_dir, split, i) for i in indices]
                if all(_loads(p) for p in paths):
                    skipped += len(paths)
                    bar.update(len(paths))
                    continue
                rng = np.random.default_rng([int(seed), SPLIT_CODES[split], chunk])
                scenes = make_scenarios(rng, chunk_size, n_observed=n_observed, n_future=n_future,
                                        runs_per_batch=_runs_per_batch(chunk_size), real_maps=maps,
                                        real_map_share=share, **options)
                if not marked:                       # a file must be written: complete: false until the end
                    _write_manifest(manifest_path, manifest)
                    marked = True
                for path, scenario in zip(paths, scenes):
                    tmp = path.with_name(path.name + ".tmp")
                    save_scenario_npz(scenario, tmp)
                    os.replace(tmp, path)
                    written += 1
                bar.update(len(paths))
    manifest.update(complete=True, written=written, skipped=skipped,
                    content_fingerprints=provenance.split_fingerprints(out_dir, counts))
    if report:
        split = "test" if counts["test"] else max(SPLITS, key=lambda k: counts[k])
        if counts[split]:
            summary = realism_report(out_dir / split)
            write_report(summary, out_dir)
            manifest["report"] = dict(split=split, file="realism_report.json")
            if real_logs is not None and Path(real_logs).is_dir():
                realism_comparison(out_dir / split, real_windows(real_logs), out_dir)
                manifest["report"]["comparison"] = "realism_comparison.md"
    _write_manifest(manifest_path, manifest)
    return manifest
