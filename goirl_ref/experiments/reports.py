"""The run's reports: results.json, results.md and per_scene.npz of the ``evaluate_all`` rows and the
barricade summary, with the paired cluster bootstrap of "GoIRL - method"."""
from __future__ import annotations

import json
from pathlib import Path

from goirl_ref.experiments.evaluation import BC_NAMES, CV_FIT, LANE_ROUTES
from goirl_ref.metrics import cluster_of, difference_table, metric_table, paired_differences, save_per_scene
from goirl_ref.reward_probe import ordering_table


def training_table(rows: dict) -> str:
    """Markdown: steps trained, kept step and the validation brier-minFDE6 curve of every row with ``training``."""
    lines = ["| method | steps trained | kept step | val brier-minFDE6 at the kept step | val brier-minFDE6 by step |",
             "|---|---|---|---|---|"]
    for name, r in rows.items():
        if "training" in r:
            t = r["training"]
            curve = ", ".join(f"{step}: {value:.3f}" for step, value in t["curve"])
            lines.append(f"| {name} | {t['steps']} | {t['kept_step']} | {t['val_brier_min_fde6']:.3f} | {curve} |")
    return "\n".join(lines) + "\n"



def barricade_table(summary: dict) -> str:
    lines = ["| method | mass entering the block, before | after | relative drop | mass on the remaining routes, "
             "before | after | plans entering, before | after |", "|---|---|---|---|---|---|---|---|"]
    goirl = [name for name in summary if name.startswith("GoIRL")]       # a pre-trained model's row first
    for name in (*goirl, *BC_NAMES.values(), LANE_ROUTES, "CV-6", CV_FIT):
        if name in summary:
            r = summary[name]
            plans = (f"{r['plan_share_before']:.3f} | {r['plan_share_after']:.3f}" if "plan_share_before" in r
                     else "- | -")
            lines.append(f"| {name} | {r['mass_before']:.3f} | {r['mass_after']:.3f} | {r['relative_drop']:.1%} | "
                         f"{r['mass_remaining_before']:.3f} | {r['mass_remaining_after']:.3f} | {plans} |")
    counts = summary.get("counts", {})
    generated = counts.get("generated", {})
    source = (f"{counts.get('own', 0)} of {counts.get('tried', 0)} test scenes qualify"
              + (f"; {summary.get('n_scenes', 0) - counts.get('own', 0)} more from {generated.get('generated', 0)} "
                 f"generated junction scenes" if generated else ""))
    probe = ("\n\nMean stage-1 reward by coarse cell (reward_probe.reward_ordering):\n\n"
             + ordering_table(summary["reward_ordering"])) if "reward_ordering" in summary else ""
    routes = (" The lane-route rule sees the block: it drops the routes whose centerline enters it within the "
              "fastest mode's reach while another route stays drivable; the two CV-6 rows cannot react."
              if LANE_ROUTES in summary else "")
    return "\n".join(lines) + probe + f"\n\n{summary.get('n_scenes', 0)} scenes ({source}): the block closes the exit " \
        f"arm of the ground truth's lane route after the routes split, and another route stays free; it removes " \
        f"{summary.get('da_nodes_removed_mean', 0):.0f} drivable-area nodes on average. Plans: share with a cell " \
        f"centre inside the block. Remaining routes: endpoint within 2 m of a free route, past the split.{routes}\n"


BOOTSTRAP_RESAMPLES = 10000     # paired cluster bootstrap: resamples and seed of the "GoIRL - method" intervals
BOOTSTRAP_SEED = 0


def split_per_scene(rows: dict) -> tuple:
    """``evaluate_all`` rows -> (rows without ``per_scene``, scenario ids, {method: per-scene metrics}).
    Raises ValueError when two rows were scored on different scenes."""
    plain = {name: {k: v for k, v in row.items() if k != "per_scene"} for name, row in rows.items()}
    scored = {name: row["per_scene"] for name, row in rows.items() if "per_scene" in row}
    ids = next(iter(scored.values()))["scenario_id"] if scored else []
    for name, values in scored.items():
        if list(values["scenario_id"]) != list(ids):
            raise ValueError(f"split_per_scene: row {name!r} was scored on other scenes than the first row")
    return plain, list(ids), {name: {k: v for k, v in values.items() if k != "scenario_id"}
                              for name, values in scored.items()}


def bootstrap_differences(per_scene: dict, ids: list, reference: str = "GoIRL") -> dict:
    """``metrics.paired_differences`` of the row ``reference`` against every other row ({} without that
    row), clusters ``metrics.cluster_of(id)``, ``BOOTSTRAP_RESAMPLES`` resamples, seed ``BOOTSTRAP_SEED``."""
    return paired_differences(per_scene, [cluster_of(i) for i in ids], reference=reference,
                              n_boot=BOOTSTRAP_RESAMPLES, seed=BOOTSTRAP_SEED)


def write_results(out_dir, rows, barricade, meta, reference: str = "GoIRL") -> dict:
    """results.json (without the per-scene values), per_scene.npz (``metrics.save_per_scene``) and results.md
    of ``evaluate_all`` rows and a barricade summary; the paired bootstrap compares the row ``reference``
    with every other row."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, ids, per_scene = split_per_scene(rows)
    if per_scene:
        save_per_scene(out_dir / "per_scene.npz", ids, per_scene)
    differences = bootstrap_differences(per_scene, ids, reference)
    lines = [f"## {reference} - method: paired cluster bootstrap", "", difference_table(differences, reference),
             f"Mean per-scene difference over the {len(ids)} scenes and its 95 % percentile interval: "
             f"{len({cluster_of(i) for i in ids})} clusters (metrics.cluster_of: a synthetic traffic run, a real "
             f"vehicle, else the scene) drawn with replacement, all scenes of a drawn cluster, {BOOTSTRAP_RESAMPLES} "
             f"resamples (metrics.paired_bootstrap). Negative: {reference}'s error is lower.", ""
             ] if differences else []
    result = {"meta": meta, "metrics": rows, "barricade": barricade, "differences": differences,
              "reference": reference}
    (out_dir / "results.json").write_text(json.dumps(result, indent=1))
    md = ["# goirl-ref results", "", f"Command: `{meta.get('command', '')}`", "",
          f"Scenes of the {meta.get('split', 'test')} split: {meta.get('n_test')}; train scenes: {meta.get('n_train')}; seed {meta.get('seed')}.", "",
          metric_table(rows), *lines, "## Training (models kept by validation brier-minFDE6)", "",
          training_table(rows), "## Barricade (drivable-area change)", "", barricade_table(barricade)]
    (out_dir / "results.md").write_text("\n".join(md))
    return result

