"""Does the stage-1 reward encode drivability? (the paper's mechanism behind Fig. 1 / 5)

GoIRL's claim: removed drivable-area (DA) nodes -> zero adaptor cells (Sec. 3.3 "Feature Adaptor",
App. A.1) -> a lower reward ``R`` there -> value iteration routes around them. ``reward_ordering``
measures the first links on the coarse MDP grid of each scene (agent frame), by cell class:

* ``demonstrated``: the cells of the quantized ground truth (``demo_cells[:demo_length]``);
* ``road_ahead``: cells with at least half of their fine cells fed by a DA node
  (``adaptor_index >= 0``), centre ahead of the agent (x > 0), not demonstrated, not blocked;
* ``off_road``: cells with no fine cell fed by a DA node, not blocked;
* ``blocked``: cells whose centre lies inside the scene's barricade (when regions are given).

Classes are taken from the scene as recorded; the reward ``after`` is that of the blocked scene.
The hoped-for ordering: demonstrated > road ahead > off-road, and blocked cells falling to the
off-road level after blocking. ``barricade_experiment`` reports it for a trained run; the study
``benchmarks/reward_probe.py`` follows it through a brief stage-1 training.
"""
from __future__ import annotations

import numpy as np
from matplotlib.path import Path

from goirl_ref.encoder.stage1 import Stage1Config, collate, stage1_forward

CLASSES = ("demonstrated", "road_ahead", "off_road", "blocked")


def stage1_rewards(params1, scenes, config, batch_size: int = 8) -> np.ndarray:
    """(N, h, w) stage-1 reward maps R of the scenes (forward only). ``config``: GoIRLConfig or Stage1Config."""
    s1 = config if isinstance(config, Stage1Config) else config.stage1
    maps = [stage1_forward(params1, collate(scenes[i:i + batch_size]), s1)[0].reward
            for i in range(0, len(scenes), batch_size)]
    return np.concatenate(maps)


def cell_classes(scene, region=None) -> dict:
    """{class: (h, w) bool} for one SceneInputs (module docstring); ``region`` (P, 2) agent frame or None."""
    coarse, fine = scene.coarse_grid, scene.fine_grid
    f = fine.height // coarse.height
    fed = (np.asarray(scene.adaptor_index).reshape(fine.shape) >= 0)
    share = fed.reshape(coarse.height, f, coarse.width, f).mean(axis=(1, 3))
    centres = coarse.cell_centers()                                              # h, w, 2
    blocked = np.zeros(coarse.shape, bool)
    if region is not None:
        blocked = Path(region).contains_points(centres.reshape(-1, 2)).reshape(coarse.shape)
    demo = np.zeros(coarse.shape, bool)
    cells = np.asarray(scene.demo_cells)[:scene.demo_length]
    demo[cells[:, 0], cells[:, 1]] = True
    return {"demonstrated": demo, "road_ahead": (share >= 0.5) & (centres[..., 0] > 0) & ~demo & ~blocked,
            "off_road": (share == 0) & ~blocked, "blocked": blocked}


def reward_ordering(params1, scenes, config, blocked_scenes=None, regions=None, rewards=None) -> dict:
    """Mean stage-1 reward per cell class, before (and after) blocking.

    Inputs: params1 stage-1 parameters; scenes list of SceneInputs (recorded); config GoIRLConfig or
    Stage1Config; blocked_scenes the same scenes preprocessed with their barricade, regions their (P, 2)
    polygons in each scene's agent frame (both or neither); rewards: optional (before (N, h, w), after
    (N, h, w) or None) reward maps already computed with ``params1`` (a caller that ran stage 1 on the
    same scenes anyway), used instead of running stage 1 again.
    Returns {"before": {class: mean R}, "after": {...} (with blocked scenes), "blocked_change": mean of
    R_after - R_before over blocked cells, "n_scenes": N, "cells_per_scene": {class: mean count}}.
    A class mean is the mean over scenes that have cells of that class of the per-scene mean (NaN if none).
    """
    if (blocked_scenes is None) != (regions is None):
        raise ValueError("reward_ordering: pass both blocked_scenes and regions, or neither")
    regions = [None] * len(scenes) if regions is None else list(regions)
    classes = [cell_classes(s, r) for s, r in zip(scenes, regions)]

    def means(maps):
        out = {}
        for name in CLASSES:
            per_scene = [m[c[name]].mean() for m, c in zip(maps, classes) if c[name].any()]
            out[name] = float(np.mean(per_scene)) if per_scene else float("nan")
        return out

    if rewards is not None:
        shape = (len(scenes),) + scenes[0].coarse_grid.shape
        given = [rewards[0]] + ([rewards[1]] if blocked_scenes is not None else [])
        if any(r is None or np.shape(r) != shape for r in given):
            raise ValueError(f"reward_ordering: rewards must be reward maps of shape {shape}, got "
                             f"{[None if r is None else np.shape(r) for r in given]}")
    before = stage1_rewards(params1, scenes, config) if rewards is None else np.asarray(rewards[0])
    result = {"before": means(before), "n_scenes": len(scenes),
              "cells_per_scene": {n: float(np.mean([c[n].sum() for c in classes])) for n in CLASSES}}
    if blocked_scenes is not None:
        after = stage1_rewards(params1, blocked_scenes, config) if rewards is None else np.asarray(rewards[1])
        result["after"] = means(after)
        change = [(a - b)[c["blocked"]].mean() for a, b, c in zip(after, before, classes) if c["blocked"].any()]
        result["blocked_change"] = float(np.mean(change)) if change else float("nan")
    return result


def ordering_table(result: dict) -> str:
    """Markdown: one row per class, columns before / after."""
    lines = ["| cells | mean R before | after | cells per scene |", "|---|---|---|---|"]
    for name in CLASSES:
        after = result.get("after", {}).get(name, float("nan"))
        lines.append(f"| {name.replace('_', ' ')} | {result['before'][name]:.3f} | {after:.3f} | "
                     f"{result['cells_per_scene'][name]:.1f} |")
    return "\n".join(lines) + "\n"
