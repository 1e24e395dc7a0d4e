"""Plots in the Argoverse look (STYLE.md point 9).

Drivable area grey ``#7A7A7A`` at alpha 0.5, lane lines light grey, the focal agent's history
orange-red, its ground truth magenta, predictions green with alpha rising with probability and the
probability written at the endpoint; reward maps as heatmaps, policies as arrows, plans as polylines.

Prediction panels (``plot_prediction_scene``, ``write_figures``) are meant for a projector: the
drivable lattice filled, lane centerlines with travel-direction arrows, a legend (history, ground
truth, every mode with its probability, modes ranked by probability and drawn darker and thicker the
likelier they are) and a title naming the method, the scene (synthetic layout family, "Argoverse 2
<scenario id>" or the log, sweep and track of a sensor-log window) and the manoeuvre of the ground
truth (``scene.synthetic.recording.classify_future``). ``write_figures`` zooms each scene to what its
panels draw (``fit_view``) and shows one scene per manoeuvre first (``example_scenes``).

Every function takes an optional matplotlib ``ax`` (a new figure is made when it is None), draws on
it and returns it, so plots compose: ``ax = plot_scene_inputs(inputs); plot_plans(cells, lengths,
inputs.coarse_grid, ax=ax)``. Many lines are drawn as one ``LineCollection`` (no loop over lines).
"""
from __future__ import annotations

import re
import textwrap
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import ListedColormap, to_rgba
from matplotlib.figure import Figure    # write_figures: no pyplot, the caller's backend (a notebook's) stays
from matplotlib.lines import Line2D

from goirl_ref.irl.grid import Grid
from goirl_ref.irl.mdp import END, MOVES, N_ACTIONS
from goirl_ref.metrics import SENSOR_ID, SYNTHETIC_ID
from goirl_ref.model import focal_future
from goirl_ref.scene.cache import summaries
from goirl_ref.scene.synthetic.layouts import LAYOUTS
from goirl_ref.scene.synthetic.real_maps import REAL_LAYOUT
from goirl_ref.scene.synthetic.recording import classify_future

DRIVABLE_COLOR, DRIVABLE_ALPHA = "#7A7A7A", 0.5
LANE_COLOR = "#E0E0E0"
HISTORY_COLOR = "#FF4500"        # orange-red
GROUND_TRUTH_COLOR = "#FF00FF"   # magenta
PREDICTION_COLOR = "#00A651"     # green
OTHER_AGENT_COLOR = "#3C6E9F"    # blue-grey tracks of the other agents
BLOCKED_COLOR = "#D62728"        # red barricades
PLAN_COLOR = "#1F77B4"
LANE_EDGE_COLOR = "#2A9D8F"      # lane-graph edges in the agent-frame plots
CENTERLINE_COLOR = "#8C8C8C"     # lane centerlines over the drivable lattice (LANE_COLOR is too faint there)
AV2_UUID = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$")
MANEUVER_TEXT = {"left": "left turn", "right": "right turn", "straight": "straight", "lane_change": "lane change",
                 "stationary": "stationary"}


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


def plot_blocked_regions(polygons, ax=None, active=True, label=None):
    """Blocked regions [(P, 2), ...]: hatched red with a "STOP" tag when ``active``, else a dashed red
    outline (where a block will be put). ``label`` names the PolyCollection for a legend."""
    ax = _axes(ax)
    polygons = [np.asarray(p, dtype=np.float64) for p in polygons]
    for p in polygons:
        if p.ndim != 2 or p.shape[0] < 3 or p.shape[1] != 2 or not np.all(np.isfinite(p)):
            raise ValueError(f"plot_blocked_regions: a region must be a finite (P >= 3, 2) polygon, "
                             f"got shape {p.shape}")
    if active:
        style = dict(facecolors=to_rgba(BLOCKED_COLOR, 0.15), edgecolors=BLOCKED_COLOR, hatch="///", linewidths=1.5)
    else:
        style = dict(facecolors="none", edgecolors=BLOCKED_COLOR, linestyles="--", linewidths=1.2)
    ax.add_collection(PolyCollection(polygons, zorder=4, label=label, **style))
    for polygon in polygons if active else []:
        cx, cy = np.mean(polygon, axis=0)
        ax.text(cx, cy, "STOP", color="white", fontsize=8, fontweight="bold", ha="center", va="center",
                zorder=5, bbox=dict(boxstyle="round,pad=0.2", fc=BLOCKED_COLOR, ec="none"))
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
        plot_blocked_regions(scenario.blocked_regions, ax)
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


def plot_drivable_lattice(inputs, ax=None):
    """The DA lattice of ``SceneInputs`` as filled cells (one ``da_resolution`` square per node, grey
    ``DRIVABLE_COLOR`` at ``DRIVABLE_ALPHA``): reads as an area where the node dots read as texture."""
    ax = _axes(ax)
    mask = np.zeros(inputs.da_grid.shape)
    mask[inputs.da_cells[:, 0], inputs.da_cells[:, 1]] = 1.0
    ax.imshow(np.ma.masked_equal(mask, 0.0), origin="lower", extent=inputs.da_grid.extent, interpolation="nearest",
              cmap=ListedColormap([DRIVABLE_COLOR]), alpha=DRIVABLE_ALPHA, zorder=0)
    return ax


def lane_centerlines(inputs):
    """The lane centerlines of ``SceneInputs`` rebuilt from the lane nodes: a list of (P, 2) polylines.

    Node i covers the resampled step from ``lane_nodes[i] - lane_dv[i] / 2`` to ``lane_nodes[i] +
    lane_dv[i] / 2``; the consecutive nodes of one lane chain into one polyline. A lane that leaves and
    re-enters ``lane_radius`` (its nodes no longer meet) gives one polyline per piece.
    """
    start, end = inputs.lane_nodes - inputs.lane_dv / 2, inputs.lane_nodes + inputs.lane_dv / 2      # N_l,2
    lane = inputs.lane_node_lane
    chained = (lane[1:] == lane[:-1]) & (np.hypot(*(start[1:] - end[:-1]).T) < 1e-6)
    first = np.flatnonzero(np.concatenate([[True], ~chained])) if len(lane) else np.zeros(0, int)
    return [np.vstack([start[a], end[a:b]]) for a, b in zip(first, np.append(first[1:], len(lane)))]


def _arrow_nodes(inputs, lines, min_arrow_length, view):
    """For each polyline of ``lane_centerlines`` (in its order), the lane node in the middle of its nodes
    inside ``view`` (x0, x1, y0, y1; None: all), kept when those nodes cover at least ``min_arrow_length``
    metres and it is outside intersections. (A,) int."""
    x, y = inputs.lane_nodes.T
    inside = np.ones(len(x), bool)
    if view is not None:
        inside = (x >= view[0]) & (x <= view[1]) & (y >= view[2]) & (y <= view[3])
    step = np.hypot(*inputs.lane_dv.T)
    first = np.cumsum([0] + [len(l) - 1 for l in lines]).astype(int)               # first node of each polyline
    nodes = []
    for a, b in zip(first[:-1], first[1:]):       # one polyline per lane (piece) in the scene: tens of them
        shown = np.arange(a, b)[inside[a:b]]
        if len(shown) and step[shown].sum() >= min_arrow_length and not inputs.lane_is_intersection[
                shown[len(shown) // 2]]:
            nodes.append(shown[len(shown) // 2])
    return np.array(nodes, dtype=int)


def plot_lane_centerlines(inputs, ax=None, arrows=True, min_arrow_length=8.0, color=CENTERLINE_COLOR, label=None,
                          view=None):
    """The lane centerlines of ``SceneInputs`` (``lane_centerlines``) as one thin LineCollection and,
    with ``arrows``, a 3-m arrow in the direction of travel (``lane_dv``) on each polyline: at the middle
    of its nodes inside ``view`` (x0, x1, y0, y1 metres, the part a panel shows; None: the whole
    polyline), when they cover at least ``min_arrow_length`` metres and that node is outside
    intersections (the connectors inside a junction get none, so it stays legible). ``label`` names the
    lines for a legend when there is at least one."""
    ax = _axes(ax)
    lines = lane_centerlines(inputs)
    _polylines(ax, lines, colors=color, linewidths=0.8, zorder=1, label=label if lines else None)  # no empty entry
    middle = _arrow_nodes(inputs, lines, min_arrow_length, view)
    if arrows and middle.size:
        direction = inputs.lane_dv[middle] / np.hypot(*inputs.lane_dv[middle].T)[:, None]
        ax.quiver(*inputs.lane_nodes[middle].T, *(3.0 * direction).T, angles="xy", scale_units="xy", scale=1.0,
                  pivot="mid", color=color, width=0.005, headwidth=5, headlength=5, headaxislength=4.5, zorder=1)
    return ax


def plot_grid_lines(grid: Grid, ax=None, color="k", linewidth=0.2):
    """The cell boundaries of ``grid`` (e.g. the 25 x 25 coarse grid over a fine-frame plot)."""
    ax = _axes(ax)
    x0, x1, y0, y1 = grid.extent
    ax.vlines(np.linspace(x0, x1, grid.width + 1), y0, y1, colors=color, linewidths=linewidth, zorder=1)
    ax.hlines(np.linspace(y0, y1, grid.height + 1), x0, x1, colors=color, linewidths=linewidth, zorder=1)
    return _finish(ax, None)


def plot_region(region, ax=None, hatch=True, color=BLOCKED_COLOR, title=None):
    """A polygon ``region`` (P, 2), e.g. a barricade in the agent frame, outlined in ``color``; with
    ``hatch`` filled with a light hatched tint, the look ``plot_scenario`` gives blocked regions, so a
    barricade reads the same in the world-frame and the agent-frame plots."""
    ax = _axes(ax)
    region = np.asarray(region, dtype=np.float64)
    if region.ndim != 2 or region.shape[1] != 2 or len(region) < 3:
        raise ValueError(f"plot_region: region must be a (P >= 3, 2) polygon, got shape {region.shape}")
    ax.add_collection(PolyCollection([region], facecolors=to_rgba(color, 0.15) if hatch else "none",
                                     edgecolors=color, hatch="///" if hatch else None, linewidths=1.5, zorder=8))
    return _finish(ax, title)


def zoom_to(ax, points, margin=3.0):
    """Limit ``ax`` to the square around the bounding box of ``points`` (..., 2), ``margin`` metres
    wider on every side: equal-aspect panels of one figure keep their size whatever they show."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    points = points[np.all(np.isfinite(points), axis=1)]
    if not len(points):
        raise ValueError("zoom_to: points holds no finite (x, y) point")
    low, high = points.min(axis=0), points.max(axis=0)
    centre, half = (low + high) / 2, (high - low).max() / 2 + margin
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    return ax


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


def plot_predictions(pred, prob, ax=None, history=None, ground_truth=None, annotate=True, title=None,
                     legend=False):
    """K predicted trajectories (K, T, 2) with probabilities (K,), ranked by probability (mode 1 the
    likeliest), in green with alpha ``0.25 + 0.75 p / max p`` and line width ``1 + 2 p / max p``, ``p``
    written at each endpoint with ``annotate``; the history (T_obs, 2) orange-red and the ground truth
    (T, 2) magenta when given. ``legend`` adds a legend of every labelled artist on ``ax`` with the
    history, the ground truth and "mode k (p=0.41)" for each mode first, in the corner where it covers
    the least (``loc="best"``).
    """
    ax = _axes(ax)
    pred, prob = np.asarray(pred, dtype=np.float64), np.asarray(prob, dtype=np.float64)
    if pred.ndim != 3 or pred.shape[2] != 2 or prob.shape != pred.shape[:1]:
        raise ValueError(f"plot_predictions: pred must be (K, T, 2) and prob (K,), got {pred.shape}, {prob.shape}")
    if not (np.all(np.isfinite(pred)) and np.all(np.isfinite(prob))):
        raise ValueError("plot_predictions: pred or prob holds NaN or inf")
    rank = np.argsort(-prob, kind="stable")
    pred, prob = pred[rank], prob[rank]
    weight = prob / max(prob.max(initial=0.0), 1e-12)
    colors = np.array([to_rgba(PREDICTION_COLOR, 0.25 + 0.75 * w) for w in weight]).reshape(-1, 4)
    widths = 1.0 + 2.0 * weight
    _polylines(ax, pred, colors=colors, linewidths=widths, zorder=5)
    ax.scatter(*pred[:, -1].T, s=25, c=colors, zorder=6)
    if annotate:
        for end, p in zip(pred[:, -1], prob):        # one label per mode (K of them)
            ax.annotate(f"{p:.2f}", end, xytext=(3, 3), textcoords="offset points", fontsize=8,
                        color=PREDICTION_COLOR, zorder=7)
    if history is not None:
        ax.plot(*np.asarray(history).T, color=HISTORY_COLOR, lw=2.0, zorder=6, label="history")
        ax.scatter(*np.asarray(history)[-1], s=40, color=HISTORY_COLOR, edgecolors="k", zorder=8)
    if ground_truth is not None:
        ax.plot(*np.asarray(ground_truth).T, color=GROUND_TRUTH_COLOR, lw=2.0, zorder=6, label="ground truth")
    if legend:
        modes = [Line2D([], [], color=c, lw=w, marker="o", ms=3, label=f"mode {k + 1} (p={p:.2f})")
                 for k, (c, w, p) in enumerate(zip(colors, widths, prob))]
        handles = dict(zip(*ax.get_legend_handles_labels()[::-1]))          # label -> artist
        first = [handles.pop(name) for name in ("history", "ground truth") if name in handles]
        ax.legend(handles=first + modes + list(handles.values()), loc="best", fontsize=7, framealpha=0.85,
                  handlelength=1.8, borderpad=0.3, labelspacing=0.25)
    ax.autoscale_view()
    return _finish(ax, title)


# ------------------------------------------------------------------------ figures of an evaluation

def scene_source(scenario_id: str) -> str:
    """Where a scene comes from, read from its id: the layout family of a synthetic scene
    (``"syn-<layout>-<run>-<track>"``, e.g. ``"t_junction"``; ``"real_map (Argoverse 2 map crop)"`` for
    traffic on a real map), ``"Argoverse 2 <id>"`` for a motion-forecasting scenario (a UUID), ``"Argoverse
    2 log <log>\nsweep <start>, track <track>"`` for a sensor-log window (``"<log>_<start>_<track>"``: two
    UUIDs, too wide for one line of a panel title), the id otherwise."""
    synthetic = SYNTHETIC_ID.match(scenario_id)
    layout = synthetic["prefix"].removeprefix("syn-") if synthetic else None
    if layout in LAYOUTS:
        return layout
    if layout == REAL_LAYOUT:
        return f"{REAL_LAYOUT} (Argoverse 2 map crop)"
    if AV2_UUID.match(scenario_id):
        return f"Argoverse 2 {scenario_id}"
    sensor = SENSOR_ID.match(scenario_id)
    if sensor and not synthetic:
        return f"Argoverse 2 log {sensor['log']}\nsweep {sensor['start']}, track {sensor['track']}"
    return scenario_id


def ground_truth_maneuver(scene):
    """The manoeuvre of the focal's recorded future (``classify_future`` in the agent frame, a key of
    ``MANEUVER_TEXT``), or None when the steps it reads are not all observed: the last 6 history steps
    and the whole future (at least 5 steps)."""
    history, future = scene.agent_history[0], scene.focal_future
    if len(history) < 6 or len(future) < 5 or not (scene.agent_history_valid[0, -6:].all()
                                                    and scene.focal_future_valid.all()):
        return None
    return classify_future(np.concatenate([history, future]), len(history))


def scene_title(scene, method=None) -> str:
    """The title of one ``SceneInputs`` panel, a line each (an Argoverse 2 id alone fills a panel's
    width): ``method`` when given, ``scene_source`` (two lines for a sensor-log window) and
    "ground truth: <manoeuvre>"."""
    maneuver = ground_truth_maneuver(scene)
    lines = [scene_source(scene.scenario_id),
             f"ground truth: {MANEUVER_TEXT[maneuver] if maneuver else 'not fully observed'}"]
    return "\n".join(lines if method is None else [textwrap.fill(method, 40)] + lines)   # long row names wrap


def fit_view(*points, min_size=40.0, margin=6.0):
    """The square (x0, x1, y0, y1) in metres around every point of ``points`` (arrays of shape (..., 2):
    histories, truths, predictions, regions) with ``margin`` metres to spare, at least ``min_size`` wide.
    Three seconds of driving span 5-50 m, a quarter to half of the 80-m fine grid: a panel fitted to them
    shows the modes apart where the whole grid shows a tangle at its centre."""
    xy = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in points] + [np.zeros((0, 2))])
    if not len(xy) or not np.all(np.isfinite(xy)):
        raise ValueError(f"fit_view: need finite points, got {len(xy)} points")
    low, high = xy.min(axis=0), xy.max(axis=0)
    centre, half = (low + high) / 2, max(np.max(high - low) / 2 + margin, min_size / 2)
    return tuple(float(v) for v in (centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half))


def plot_prediction_scene(scene, pred, prob, ax=None, ground_truth=None, method=None, region=None,
                          region_active=True, view=(-30.0, 50.0, -40.0, 40.0), title=None):
    """One scene in the agent frame as a projector panel: the drivable lattice (filled), the lane centerlines
    with travel arrows, an optional blocked ``region`` (P, 2) (``plot_blocked_regions``, ``region_active``
    False for the outline of a block still to come), the focal history, ``ground_truth`` (T, 2) and the
    K predictions (K, T, 2) with probabilities (K,), a legend and ``scene_title(scene, method)``.
    ``view`` = (x0, x1, y0, y1) metres."""
    view = np.asarray(view, dtype=np.float64)
    if view.shape != (4,) or not (view[0] < view[1] and view[2] < view[3]):
        raise ValueError(f"plot_prediction_scene: view must be (x0, x1, y0, y1) with x0 < x1, y0 < y1, got {view}")
    ax = _axes(ax)
    plot_drivable_lattice(scene, ax)
    plot_lane_centerlines(scene, ax, label="lane centerline", view=view)
    if region is not None:
        plot_blocked_regions([region], ax, active=region_active,
                             label="blocked region" if region_active else "region blocked later")
    plot_predictions(pred, prob, ax=ax, history=scene.agent_history[0], ground_truth=ground_truth, annotate=False,
                     legend=True)
    ax.set_xlim(*view[:2])
    ax.set_ylim(*view[2:])
    ax.set_title(scene_title(scene, method) if title is None else title, fontsize=9)
    return ax


def example_scenes(scenes, n=4) -> list:
    """Indices (ascending) of up to ``n`` of ``scenes`` to show, a spread rather than the first few: the
    first scene of each ground-truth manoeuvre (``ground_truth_maneuver``), then the first of each new
    (source, manoeuvre) pair (source: ``scene_source``'s first line, a layout or an Argoverse 2 log), then
    the rest in order. A test split that opens with four straight drives still shows its turns, and a
    folder of sensor-log windows its moving cars beside a parked one."""
    keys = [(ground_truth_maneuver(s), scene_source(s.scenario_id).split("\n")[0]) for s in scenes]
    chosen = []
    for key_of in (lambda k: k[0], lambda k: k):
        seen = {key_of(keys[i]) for i in chosen}
        for i, key in enumerate(keys):
            if len(chosen) < n and key_of(key) not in seen:
                chosen.append(i)
                seen.add(key_of(key))
    chosen += [i for i in range(len(scenes)) if i not in chosen][:max(n - len(chosen), 0)]
    return sorted(chosen)


def _observed_history(scene):
    """(T_obs', 2) the focal history's observed steps (the unobserved ones hold zeros)."""
    return scene.agent_history[0][scene.agent_history_valid[0]]


def _prediction_rows(preds, methods):
    """The K=6 methods of ``preds`` drawn as rows: those of ``methods`` that ``preds`` holds, in that order
    (all K=6 methods in ``preds`` order when None), at most 4."""
    names = [m for m in (preds if methods is None else methods) if m in preds and "K=1" not in m]
    if not names:
        raise ValueError(f"write_figures: none of the methods {list(methods)} is among the K=6 predictions")
    return names[:4]


def write_figures(out_dir, test_scenes, preds, barricade_examples, n_examples=4, methods=None):
    """PNG figures of an evaluation (``experiments.evaluate_all`` / ``barricade_experiment`` outputs):
    ``<out_dir>/figures/predictions.png`` (``n_examples`` test scenes chosen by ``example_scenes``, a row
    per K=6 method of ``methods``, at most 4; None: the first 4 of ``preds``) and ``barricade.png`` (for
    GoIRL and each BC a row of before / blocked pairs of up to 3 scenes; the ground truth in the before
    panel, the block as a dashed outline there and hatched in the blocked one; only with GoIRL among
    ``barricade_examples``). Every panel is a ``plot_prediction_scene``, zoomed by ``fit_view`` to what the
    panels of its scene (a column; a before / blocked pair) draw. Returns the list of written paths."""
    fig_dir = Path(out_dir) / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    written = []
    rows = _prediction_rows(preds, methods)
    gt, _ = focal_future(summaries(test_scenes), preds[rows[0]][0].shape[2])   # nothing loaded
    shown = example_scenes(test_scenes, n_examples)
    fig = Figure(figsize=(4.2 * len(shown), 4.7 * len(rows)))
    axes = fig.subplots(len(rows), len(shown), squeeze=False)
    views = [fit_view(_observed_history(test_scenes[i]), gt[i], *[preds[name][0][i] for name in rows])
             for i in shown]                                                                 # one per column
    for r, name in enumerate(rows):
        pred, prob = preds[name]
        for c, i in enumerate(shown):
            plot_prediction_scene(test_scenes[i], pred[i], prob[i], axes[r, c], ground_truth=gt[i], method=name,
                                  view=views[c])
    fig.tight_layout()
    path = fig_dir / "predictions.png"
    fig.savefig(path, dpi=80)
    written.append(path)
    goirl = [n for n in barricade_examples or () if n.startswith("GoIRL")]          # a pre-trained model first
    if goirl:
        names = goirl + [n for n in barricade_examples if n.startswith("BC (")]      # both BCs
        k = min(3, len(barricade_examples["regions"]))
        fig = Figure(figsize=(4.2 * 2 * k, 4.5 * len(names)))
        axes = fig.subplots(len(names), 2 * k, squeeze=False)
        views = [fit_view(_observed_history(barricade_examples["before"][j]), barricade_examples["regions"][j],
                          *[barricade_examples[name][m][j] for name in names for m in (0, 2)])      # one per pair
                 for j in range(k)]
        for r, name in enumerate(names):
            pb, qb, pa, qa = barricade_examples[name]
            for j in range(k):
                before, after = barricade_examples["before"][j], barricade_examples["after"][j]
                region, truth = barricade_examples["regions"][j], before.focal_future[:pb[j].shape[1]]
                plot_prediction_scene(before, pb[j], qb[j], axes[r, 2 * j], ground_truth=truth, region=region,
                                      region_active=False, method=f"{name}: before", view=views[j])
                plot_prediction_scene(after, pa[j], qa[j], axes[r, 2 * j + 1], region=region,
                                      method=f"{name}: blocked", view=views[j])
        fig.tight_layout()
        path = fig_dir / "barricade.png"
        fig.savefig(path, dpi=80)
        written.append(path)
    return written
