"""The scaled-down synthetic dataset: train / val / test splits of ``.npz`` scenes + a realism report.

``generate_dataset`` writes ``<out>/<split>/scene_000123.npz`` (one ``Scenario`` per file, written with
``save_scenario_npz``) and ``<out>/manifest.json`` (seed, counts, generator settings, versions, code and
content fingerprints: ``provenance``). Scenes
are made in chunks of ``chunk_size``; chunk c of a split is drawn from
``np.random.default_rng([seed, split_code, c])`` with ``make_scenarios``, so every file is a function of
(seed, split, index) alone: an interrupted run resumes by skipping the chunks whose files all load,
and asking for more scenes later keeps the existing ones. Files are written to a temporary name and
renamed, so a crash never leaves a truncated scene under its final name.

``realism_report`` summarises a split: focal speed / acceleration percentiles, the manoeuvre shares of
the ground-truth futures (``recording.classify_futures``), the layout mix and the constant-velocity
baseline's minADE / minFDE @1 (extrapolating the last observed velocity).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from goirl_ref import __version__
from goirl_ref.scene import provenance
from goirl_ref.scene.npz import load_scenario_npz, save_scenario_npz
from goirl_ref.scene.scenario import Scenario
from goirl_ref.scene.synthetic.layouts import LAYOUT_WEIGHTS, LAYOUTS, make_scenarios
from goirl_ref.scene.synthetic.recording import MANEUVERS, classify_futures, settings_dict, split_options

GENERATOR_VERSION = "goirl-ref-synthetic-v1"
SPLITS = ("train", "val", "test")
SPLIT_CODES = dict(train=0, val=1, test=2)
DEFAULT_SIZES = dict(train=2000, val=300, test=300)


def scene_path(out_dir, split: str, index: int) -> Path:
    return Path(out_dir) / split / f"scene_{index:06d}.npz"


def _runs_per_batch(chunk_size: int) -> int:
    """Traffic runs simulated together for one chunk (about 3 scenes come from a run)."""
    return min(16, -(-int(chunk_size) // 3))


def _settings(seed, chunk_size, n_observed, n_future, options) -> dict:
    traffic, recording = split_options(**options)
    return dict(format=GENERATOR_VERSION, seed=int(seed), chunk_size=int(chunk_size),
                runs_per_batch=_runs_per_batch(chunk_size), n_observed=int(n_observed),
                n_future=int(n_future), layouts=list(LAYOUTS), layout_weights=LAYOUT_WEIGHTS,
                traffic=json.loads(json.dumps(settings_dict(traffic, recording))))


def _loads(path: Path) -> bool:
    try:
        load_scenario_npz(path)
        return True
    except ValueError:
        return False


def generate_dataset(out_dir, n_train: int = DEFAULT_SIZES["train"], n_val: int = DEFAULT_SIZES["val"],
                     n_test: int = DEFAULT_SIZES["test"], seed: int = 0, progress: bool = True, chunk_size: int = 48,
                     n_observed: int = 20, n_future: int = 30, report: bool = True, allow_stale: bool = False,
                     **options) -> dict:
    """Write the three splits into ``out_dir`` (resumable) and return the manifest.

    ``options``: ``TrafficConfig`` / ``RecordingConfig`` fields. A folder holding a manifest with other settings (seed, chunk
    size, lengths, options, generator version) or made by other generator code is refused with
    ``provenance.StaleDataError`` (a ValueError) rather than mixed, unless ``allow_stale``. With
    ``report`` the realism report of the test split (or of the largest non-empty split) is written to
    ``realism_report.json`` / ``.md``.
    """
    out_dir = Path(out_dir)
    counts = dict(train=int(n_train), val=int(n_val), test=int(n_test))
    if any(n < 0 for n in counts.values()) or int(chunk_size) < 1:
        raise ValueError(f"generate_dataset: counts must be >= 0 and chunk_size >= 1, got {counts}, {chunk_size}")
    settings = _settings(seed, chunk_size, n_observed, n_future, options)
    manifest_path = out_dir / "manifest.json"
    stale = provenance.refuse_other_dataset(manifest_path, settings, allow_stale)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = dict(settings=settings, counts=counts, package_version=__version__, **provenance.made_by(),
                    complete=False, **(dict(stale=stale) if stale else {}))
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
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
                                        runs_per_batch=_runs_per_batch(chunk_size), **options)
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
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def load_generated_split(split_dir):
    """Iterate the ``Scenario``s stored in one split folder (``<out>/<split>/scene_*.npz``) in file-name order,
    each file validated on load. (``experiments.load_split`` instead picks the split's source: a dataset
    folder or Argoverse 2 scenario folders, and returns a list.)"""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        raise ValueError(f"load_generated_split: {split_dir} is not a folder of scene_*.npz files")
    for path in sorted(split_dir.glob("scene_*.npz")):
        yield load_scenario_npz(path)


# ------------------------------------------------------------------------------------ realism report

def _focal_kinematics(s: Scenario):
    """Speeds (central differences) and accelerations (differences of those over +-0.2 s) of the focal."""
    xy, t = s.positions[s.focal_index], s.timestamps
    ok = s.valid[s.focal_index]
    speed = np.hypot(*(xy[2:] - xy[:-2]).T) / (t[2:] - t[:-2])                     # at steps 1..T-2
    speed_ok = ok[2:] & ok[:-2]
    accel = (speed[4:] - speed[:-4]) / (t[5:-1] - t[1:-5])                          # at steps 3..T-4
    return speed[speed_ok], accel[speed_ok[4:] & speed_ok[:-4]]


def realism_report(split_dir_or_scenarios) -> dict:
    """Summary numbers of a split folder (or an iterable of ``Scenario``).

    Returns a dict with ``n_scenes``; ``speed`` / ``acceleration`` 5/50/95 percentiles of the focal
    agents over all their steps (m/s, m/s^2; speeds from 0.2-s central differences of the recorded
    positions, accelerations from differences of those speeds over 0.4 s); ``maneuvers`` shares of the
    ground-truth futures (``classify_futures``); ``layouts`` counts (from ``city``); ``agents`` mean
    agents per scene and valid at the present; ``constant_velocity`` minADE / minFDE @1 and miss rate
    (FDE > 2 m) of extrapolating the focal's recorded velocity at the present step.
    """
    scenes = load_generated_split(split_dir_or_scenarios) if isinstance(split_dir_or_scenarios, (str, Path)) \
        else split_dir_or_scenarios
    speeds, accels, labels, layouts, ade, fde, n_agents, n_present = [], [], [], {}, [], [], [], []
    for s in scenes:
        p, f = s.n_observed - 1, s.focal_index
        speed, accel = _focal_kinematics(s)
        speeds.append(speed)
        accels.append(accel)
        labels.append(str(classify_futures(s.positions[f][None], s.n_observed)[0]))
        layouts[s.city] = layouts.get(s.city, 0) + 1
        horizon = s.timestamps[s.n_observed:] - s.timestamps[p]
        prediction = s.positions[f, p] + horizon[:, None] * s.velocities[f, p]
        error = np.hypot(*(prediction - s.positions[f, s.n_observed:]).T)
        ade.append(error.mean())
        fde.append(error[-1])
        n_agents.append(s.n_agents)
        n_present.append(int(s.valid[:, p].sum()))
    if not labels:
        raise ValueError("realism_report: no scenes")
    pct = lambda x: dict(zip(("p5", "p50", "p95"), np.percentile(np.concatenate(x), [5, 50, 95]).round(3).tolist()))  # noqa: E731
    fde = np.array(fde)
    return dict(
        n_scenes=len(labels), speed=pct(speeds), acceleration=pct(accels),
        maneuvers={m: round(labels.count(m) / len(labels), 4) for m in MANEUVERS},
        layouts=dict(sorted(layouts.items())),
        agents=dict(mean_per_scene=round(float(np.mean(n_agents)), 2),
                    mean_valid_at_present=round(float(np.mean(n_present)), 2)),
        constant_velocity=dict(min_ade=round(float(np.mean(ade)), 4), min_fde=round(float(fde.mean()), 4),
                               miss_rate=round(float(np.mean(fde > 2.0)), 4)))


def report_markdown(report: dict) -> str:
    """The report as a markdown table (one row per number)."""
    rows = [("scenes", report["n_scenes"])]
    for name, unit in (("speed", "m/s"), ("acceleration", "m/s^2")):
        rows += [(f"focal {name} {k} ({unit})", v) for k, v in report[name].items()]
    rows += [(f"share {m}", v) for m, v in report["maneuvers"].items()]
    rows += [(f"layout {k}", v) for k, v in report["layouts"].items()]
    rows += [(f"agents {k}", v) for k, v in report["agents"].items()]
    rows += [(f"constant velocity {k}", v) for k, v in report["constant_velocity"].items()]
    return "| quantity | value |\n|---|---|\n" + "".join(f"| {k} | {v} |\n" for k, v in rows)


def write_report(report: dict, out_dir) -> None:
    out_dir = Path(out_dir)
    (out_dir / "realism_report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out_dir / "realism_report.md").write_text("# Realism report\n\n" + report_markdown(report))
