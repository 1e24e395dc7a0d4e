"""Plots in the Argoverse look (STYLE.md point 9).

Drivable area grey ``#7A7A7A`` at alpha 0.5, lane lines light grey, the focal agent's history
orange-red, its ground truth magenta, predictions green with alpha rising with probability and the
probability written at the endpoint; reward maps as heatmaps, policies as arrows, plans as polylines.

Every function takes an optional matplotlib ``ax`` (a new figure is made when it is None), draws on
it and returns it, so plots compose: ``ax = plot_scene_inputs(inputs); plot_plans(cells, lengths,
inputs.coarse_grid, ax=ax)``. Many lines are drawn as one ``LineCollection`` (no loop over lines).
"""
from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure    # write_figures: no pyplot, the caller's backend (a notebook's) stays

from goirl_ref.irl.grid import Grid
from goirl_ref.irl.mdp import END, MOVES, N_ACTIONS
from goirl_ref.model import focal_future
from goirl_ref.scene.cache import summaries

DRIVABLE_COLOR, DRIVABLE_ALPHA = "#7A7A7A", 0.5
LANE_COLOR = "#E0E0E0"
HISTORY_COLOR = "#FF4500"        # orange-red
GROUND_TRUTH_COLOR = "#FF00FF"   # magenta
PREDICTION_COLOR = "#00A651"     # green
OTHER_AGENT_COLOR = "#3C6E9F"    # blue-grey tracks of the other agents
BLOCKED_COLOR = "#D62728"        # red barricades
PLAN_COLOR = "#1F77B4"
LANE_EDGE_COLOR = "#2A9D8F"      # lane-graph edges in the agent-frame plots


def _axes(ax, figsize=(7, 7)):
    if ax is None:
        _, ax = plt.subplots(figsize=figsize)
    return ax


def _finish(ax, title):
    ax.set_aspect("equal")
    if title:
        ax.set_title(title)
    return ax


def _polylines(ax, lines, **kwargs):
    """Add a list of (P, 2) polylines as one LineCollection (also when the list is empty)."""
    collection = LineCollection([np.asarray(l, dtype=np.float64) for l in lines], **kwargs)
    ax.add_collection(collection)
    return collection


def _track_segments(xy, valid):
    """(N, T, 2), (N, T) -> (S, 2, 2) segments between consecutive valid steps (gaps stay gaps)."""
    both = valid[:, 1:] & valid[:, :-1]
    return np.stack([xy[:, :-1][both], xy[:, 1:][both]], axis=1)


def plot_drivable_areas(polygons, ax=None):
    """Drivable-area polygons [(P, 2), ...] as one grey PolyCollection."""
    ax = _axes(ax)
    ax.add_collection(PolyCollection([np.asarray(p) for p in polygons], facecolors=DRIVABLE_COLOR,
                                     alpha=DRIVABLE_ALPHA, edgecolors="none", zorder=0))
    return ax


def plot_scenario(scenario, ax=None, step=None, show_future=True, boundaries=False, title=None):
    """A raw ``Scenario`` in its world frame.

    Draws: drivable areas, lane centerlines (light grey; ``boundaries=True`` adds the lane
    boundaries), blocked regions hatched red with a "STOP" label, the other agents' tracks up to
    ``step`` (blue-grey lines, a dot at ``step``), the focal history (orange-red) and, with
    ``show_future``, the focal ground truth after the present (magenta).
    ``step``: time index drawn as "now" (default the present ``n_observed - 1``); use it to show
    frames of the traffic model.
    """
    ax = _axes(ax)
    step = scenario.n_observed - 1 if step is None else int(step)
    if not 0 <= step < scenario.n_steps:
        raise ValueError(f"plot_scenario: step {step} not in [0, {scenario.n_steps})")
    plot_drivable_areas(scenario.map.drivable_areas, ax)
    lanes = list(scenario.map.lanes.values())
    _polylines(ax, [l.centerline for l in lanes], colors=LANE_COLOR, linewidths=1.0, zorder=1)
    if boundaries:
        _polylines(ax, [b for l in lanes for b in (l.left_boundary, l.right_boundary)],
                   colors="white", linewidths=0.6, alpha=0.8, zorder=1)
    if scenario.blocked_regions:
        ax.add_collection(PolyCollection(scenario.blocked_regions, facecolors=to_rgba(BLOCKED_COLOR, 0.15),
                                         edgecolors=BLOCKED_COLOR, hatch="///", linewidths=1.5, zorder=4))
        for polygon in scenario.blocked_regions:
            cx, cy = np.mean(polygon, axis=0)
            ax.text(cx, cy, "STOP", color="white", fontsize=8, fontweight="bold", ha="center", va="center",
                    zorder=5, bbox=dict(boxstyle="round,pad=0.2", fc=BLOCKED_COLOR, ec="none"))
    f, present = scenario.focal_index, scenario.n_observed - 1
    seen = scenario.valid[:, :step + 1].copy()
    others = np.arange(scenario.n_agents) != f
    _polylines(ax, _track_segments(scenario.positions[others, :step + 1], seen[others]),
               colors=OTHER_AGENT_COLOR, linewidths=1.0, alpha=0.6, zorder=2)
    now = others & scenario.valid[:, step]
    ax.scatter(*scenario.positions[now, step].T, s=16, color=OTHER_AGENT_COLOR, zorder=3)
    history = min(step, present)
    _polylines(ax, _track_segments(scenario.positions[f:f + 1, :history + 1], seen[f:f + 1, :history + 1]),
               colors=HISTORY_COLOR, linewidths=2.0, zorder=6)
    if show_future:
        fut = scenario.valid[f:f + 1, present:]
        _polylines(ax, _track_segments(scenario.positions[f:f + 1, present:], fut),
                   colors=GROUND_TRUTH_COLOR, linewidths=2.0, zorder=6)
    if scenario.valid[f, step]:
        ax.scatter(*scenario.positions[f, step], s=40, color=HISTORY_COLOR, edgecolors="k", zorder=7)
    ax.autoscale_view()
    return _finish(ax, title if title is not None else f"{scenario.scenario_id}  t = {step}")


def plot_scene_inputs(inputs, ax=None, adjacency="pre", dilation=1, show_drivable=True, show_agents=True,
                      show_lanes=True, da_dilation=None, title=None):
    """Preprocessed ``SceneInputs`` in the agent frame.

    Draws the DA lattice (small grey dots; with ``da_dilation`` one of ``inputs.da_dilations`` also its
    edges at that dilation), the lane nodes with the edges of one adjacency (``adjacency`` in "pre",
    "suc", "left", "right"; ``dilation`` one of ``inputs.lane_dilations`` for pre/suc), the agents'
    histories (focal orange-red, others blue-grey with a dot at present) and the focal ground truth.
    """
    ax = _axes(ax)
    if show_drivable:
        ax.scatter(*inputs.da_nodes.T, s=2, color=DRIVABLE_COLOR, alpha=DRIVABLE_ALPHA, lw=0, zorder=0)
    if da_dilation is not None:
        if da_dilation not in inputs.da_dilations:
            raise ValueError(f"plot_scene_inputs: da_dilation {da_dilation} not in {inputs.da_dilations}")
        src, dst = inputs.da_edges[:, inputs.da_edge_dilation == inputs.da_dilations.index(da_dilation)]
        _polylines(ax, np.stack([inputs.da_nodes[src], inputs.da_nodes[dst]], axis=1), colors=DRIVABLE_COLOR,
                   linewidths=0.4, alpha=DRIVABLE_ALPHA, zorder=0)
    if adjacency in ("pre", "suc"):
        if dilation not in inputs.lane_dilations:
            raise ValueError(f"plot_scene_inputs: dilation {dilation} not in {inputs.lane_dilations}")
        matrix = getattr(inputs, f"lane_{adjacency}")[inputs.lane_dilations.index(dilation)]
        label = f"lane graph: {adjacency} (dilation {dilation})"
    elif adjacency in ("left", "right"):
        matrix, label = getattr(inputs, f"lane_{adjacency}"), f"lane graph: {adjacency} neighbours"
    else:
        raise ValueError(f"plot_scene_inputs: adjacency must be pre, suc, left or right, got {adjacency!r}")
    if show_lanes:
        u, v = matrix.nonzero()
        _polylines(ax, np.stack([inputs.lane_nodes[u], inputs.lane_nodes[v]], axis=1), colors=LANE_EDGE_COLOR,
                   linewidths=0.7, alpha=0.6, zorder=1)
        ax.scatter(*inputs.lane_nodes.T, s=5, color="#555555", zorder=2)
    if show_agents:
        valid = inputs.agent_history_valid
        _polylines(ax, _track_segments(inputs.agent_history[1:], valid[1:]), colors=OTHER_AGENT_COLOR,
                   linewidths=1.0, zorder=3)
        ax.scatter(*inputs.agent_positions[1:].T, s=16, color=OTHER_AGENT_COLOR, zorder=3)
        _polylines(ax, _track_segments(inputs.agent_history[:1], valid[:1]), colors=HISTORY_COLOR,
                   linewidths=2.0, zorder=4)
        _polylines(ax, _track_segments(inputs.focal_future[None], inputs.focal_future_valid[None]),
                   colors=GROUND_TRUTH_COLOR, linewidths=2.0, zorder=4)
    x0, x1, y0, y1 = inputs.fine_grid.extent
    ax.set_xlim(x0, x1), ax.set_ylim(y0, y1)
    return _finish(ax, title if title is not None else label)


def plot_grid_lines(grid: Grid, ax=None, color="k", linewidth=0.2):
    """The cell boundaries of ``grid`` (e.g. the 25 x 25 coarse grid over a fine-frame plot)."""
    ax = _axes(ax)
    x0, x1, y0, y1 = grid.extent
    ax.vlines(np.linspace(x0, x1, grid.width + 1), y0, y1, colors=color, linewidths=linewidth, zorder=1)
    ax.hlines(np.linspace(y0, y1, grid.height + 1), x0, x1, colors=color, linewidths=linewidth, zorder=1)
    return _finish(ax, None)


def plot_grid_feature(feature, grid: Grid, ax=None, cmap="viridis", colorbar=True, title=None, **kwargs):
    """A (H, W) map on ``grid`` as a heatmap (row 0 at the bottom, ``extent = grid.extent``)."""
    ax = _axes(ax)
    feature = np.asarray(feature, dtype=np.float64)
    if feature.shape != grid.shape:
        raise ValueError(f"plot_grid_feature: feature has shape {feature.shape}, grid is {grid.shape}")
    image = ax.imshow(feature, origin="lower", extent=grid.extent, cmap=cmap, interpolation="nearest",
                      **kwargs)
    if colorbar:
        ax.figure.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
    return _finish(ax, title)


def plot_reward(reward, grid: Grid, ax=None, goal=False, colorbar=True, title=None):
    """A reward map R (or R_goal with ``goal=True``), (H, W), as a heatmap; -inf cells are blank."""
    reward = np.asarray(reward, dtype=np.float64)
    masked = np.ma.masked_invalid(reward)
    return plot_grid_feature(masked, grid, ax, cmap="magma", colorbar=colorbar,
                             title=title if title is not None else ("goal reward" if goal else "reward"))


def plot_policy(policy, grid: Grid, ax=None, stride=1, end_scale=40.0, min_probability=0.0, title=None):
    """A policy (9, H, W) as arrows: the expected displacement ``sum_a pi(a|s) step_a`` per cell,
    in metres; the END probability ``pi(END|s)`` as the area of a dot (``end_scale`` points^2 at 1).

    ``stride`` thins the arrows; cells whose move probability is <= ``min_probability`` get no arrow.
    """
    ax = _axes(ax)
    policy = np.asarray(policy, dtype=np.float64)
    if policy.shape != (N_ACTIONS,) + grid.shape:
        raise ValueError(f"plot_policy: policy must have shape (9, {grid.height}, {grid.width}), "
                         f"got {policy.shape}")
    d_row = np.tensordot(MOVES[:, 0].astype(float), policy[:END], axes=1)        # H,W
    d_col = np.tensordot(MOVES[:, 1].astype(float), policy[:END], axes=1)
    centres = grid.cell_centers()[::stride, ::stride]
    moving = (1.0 - policy[END])[::stride, ::stride] > min_probability
    ax.quiver(centres[..., 0][moving], centres[..., 1][moving],
              (d_col * grid.resolution)[::stride, ::stride][moving],
              (d_row * grid.resolution)[::stride, ::stride][moving],
              angles="xy", scale_units="xy", scale=1.0, color=PLAN_COLOR, width=0.003, zorder=3)
    ax.scatter(centres[..., 0].ravel(), centres[..., 1].ravel(), s=end_scale * policy[END][::stride, ::stride].ravel(),
               color=GROUND_TRUTH_COLOR, alpha=0.6, lw=0, zorder=4)
    x0, x1, y0, y1 = grid.extent
    ax.set_xlim(x0, x1), ax.set_ylim(y0, y1)
    return _finish(ax, title if title is not None else "policy: expected move, END as dots")


def plot_plans(cells, lengths, grid: Grid, ax=None, color=PLAN_COLOR, alpha=0.3, linewidth=1.0, jitter=0.0,
               rng=None, title=None):
    """Plans ``cells`` (L, H, 2) int with ``lengths`` (L,) as polylines through the cell centres.

    ``jitter`` (fraction of a cell, with ``rng``) spreads overlapping plans so their number shows.
    The start cell gets a black dot, the plan ends small dots.
    """
    ax = _axes(ax)
    cells, lengths = np.asarray(cells), np.asarray(lengths)
    if cells.ndim != 3 or cells.shape[2] != 2 or lengths.shape != cells.shape[:1]:
        raise ValueError(f"plot_plans: cells must be (L, H, 2) with lengths (L,), got {cells.shape}, "
                         f"{lengths.shape}")
    xy = grid.center_of(cells)                                                  # L,H,2
    if jitter:
        rng = np.random.default_rng(0) if rng is None else rng
        xy = xy + jitter * grid.resolution * rng.uniform(-0.5, 0.5, (len(xy), 1, 2))
    inside = np.arange(cells.shape[1])[None] < lengths[:, None]                  # L,H
    _polylines(ax, _track_segments(xy, inside), colors=color, alpha=alpha, linewidths=linewidth, zorder=5)
    ends = xy[np.arange(len(xy)), np.maximum(lengths, 1) - 1]
    ax.scatter(*ends.T, s=6, color=color, zorder=6)
    if len(xy):
        ax.scatter(*xy[0, 0], s=30, color="k", zorder=7)
    x0, x1, y0, y1 = grid.extent
    ax.set_xlim(x0, x1), ax.set_ylim(y0, y1)
    return _finish(ax, title)


def plot_predictions(pred, prob, ax=None, history=None, ground_truth=None, annotate=True, title=None):
    """K predicted trajectories (K, T, 2) with probabilities (K,), in green with alpha rising with the
    probability (``0.25 + 0.75 p / max p``) and ``p`` written at each endpoint; the history (T_obs, 2)
    orange-red and the ground truth (T, 2) magenta when given.
    """
    ax = _axes(ax)
    pred, prob = np.asarray(pred, dtype=np.float64), np.asarray(prob, dtype=np.float64)
    if pred.ndim != 3 or pred.shape[2] != 2 or prob.shape != pred.shape[:1]:
        raise ValueError(f"plot_predictions: pred must be (K, T, 2) and prob (K,), got {pred.shape}, {prob.shape}")
    if not (np.all(np.isfinite(pred)) and np.all(np.isfinite(prob))):
        raise ValueError("plot_predictions: pred or prob holds NaN or inf")
    alpha = 0.25 + 0.75 * prob / max(prob.max(initial=0.0), 1e-12)
    colors = np.array([to_rgba(PREDICTION_COLOR, a) for a in alpha]).reshape(-1, 4)
    _polylines(ax, pred, colors=colors, linewidths=2.0, zorder=5)
    ax.scatter(*pred[:, -1].T, s=25, c=colors, zorder=6)
    if annotate:
        for end, p in zip(pred[:, -1], prob):        # one label per mode (K of them)
            ax.annotate(f"{p:.2f}", end, xytext=(3, 3), textcoords="offset points", fontsize=8,
                        color=PREDICTION_COLOR, zorder=7)
    if history is not None:
        ax.plot(*np.asarray(history).T, color=HISTORY_COLOR, lw=2.0, zorder=6)
        ax.scatter(*np.asarray(history)[-1], s=40, color=HISTORY_COLOR, edgecolors="k", zorder=8)
    if ground_truth is not None:
        ax.plot(*np.asarray(ground_truth).T, color=GROUND_TRUTH_COLOR, lw=2.0, zorder=6)
    ax.autoscale_view()
    return _finish(ax, title)


# ------------------------------------------------------------------------ figures of an evaluation

def _prediction_panel(ax, scene, pred, prob, gt, title, region=None):
    """One scene in the agent frame: drivable lattice, an optional hatched barricade, predictions."""
    plot_scene_inputs(scene, ax=ax, show_agents=False, show_lanes=False, title="")
    if region is not None:
        ax.fill(*region.T, facecolor="none", edgecolor="red", hatch="//", lw=1.5, zorder=4)
    plot_predictions(pred, prob, ax=ax, history=scene.agent_history[0], ground_truth=gt, annotate=False,
                     title=title)
    ax.set_xlim(-30, 50)
    ax.set_ylim(-40, 40)


def write_figures(out_dir, test_scenes, preds, barricade_examples, n_examples=4):
    """PNG figures of an evaluation (``experiments.evaluate_all`` / ``barricade_experiment`` outputs):
    ``<out_dir>/figures/predictions.png`` (examples per method) and ``barricade.png`` (before / after
    for GoIRL and each BC). Returns the list of written paths."""
    fig_dir = Path(out_dir) / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    written = []
    gt, _ = focal_future(summaries(test_scenes), preds[next(iter(preds))][0].shape[2])   # no scene loaded
    methods = [m for m in preds if "K=1" not in m][:4]
    fig = Figure(figsize=(3.2 * n_examples, 3.2 * len(methods)))
    axes = fig.subplots(len(methods), n_examples, squeeze=False)
    for r, name in enumerate(methods):
        pred, prob = preds[name]
        for c in range(min(n_examples, len(test_scenes))):
            _prediction_panel(axes[r, c], test_scenes[c], pred[c], prob[c], gt[c], name if c == 0 else None)
    fig.tight_layout()
    path = fig_dir / "predictions.png"
    fig.savefig(path, dpi=80)
    written.append(path)
    if barricade_examples and "GoIRL" in barricade_examples:
        names = ["GoIRL"] + [n for n in barricade_examples if n.startswith("BC (")]      # both BCs
        k = min(3, len(barricade_examples["regions"]))
        fig = Figure(figsize=(3.0 * 2 * k, 3.2 * len(names)))
        axes = fig.subplots(len(names), 2 * k, squeeze=False)
        for r, name in enumerate(names):
            pb, qb, pa, qa = barricade_examples[name]
            for j in range(k):
                for col, (scene, p, q, tag) in enumerate(((barricade_examples["before"][j], pb[j], qb[j], "before"),
                                                          (barricade_examples["after"][j], pa[j], qa[j], "blocked"))):
                    _prediction_panel(axes[r, 2 * j + col], scene, p, q, None, f"{name}: {tag}",
                                      region=barricade_examples["regions"][j])
        fig.tight_layout()
        path = fig_dir / "barricade.png"
        fig.savefig(path, dpi=80)
        written.append(path)
    return written
