# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 02 · Scenes: from a driving scenario to graphs and grids
#
# GoIRL reads a scene through three graphs and two grids (paper Sec. 3.3 and App. A.1):
#
# * the **agents'** observed tracks, as per-step displacements in the focal agent's frame;
# * the **lane graph**: lane centerlines resampled every ~2 m, one node per step, linked by
#   predecessor / successor relations at dilations $\sigma \in \{1, 2, 4, 8, 16, 32\}$ and by
#   left / right neighbours: the inputs of LaneGCN's dilated `LaneConv`
#   $C_L = \sum_\sigma (\Upsilon_{pre}^\sigma U \Theta_{pre}^\sigma + \Upsilon_{suc}^\sigma U \Theta_{suc}^\sigma) + \dots$;
# * the **drivable-area (DA) lattice**: nodes every 1 m inside the drivable area with 8-neighbour
#   dilated edges (the `PointDA` graph);
# * the **fine grid** (100 x 100 at 1 m) onto which the feature adaptor copies the nearest DA node's
#   features, and the **coarse grid** (25 x 25, 4 m cells) on which MaxEnt IRL plans.
#
# This notebook builds scenes (synthetic layouts, the traffic model, a real Argoverse 2 scene), puts a
# barricade into one (the paper's Fig. 1) and shows every output of `goirl_ref.scene.preprocess`.

# %%
# %matplotlib inline
import os

import matplotlib.pyplot as plt
import numpy as np

from goirl_ref import viz
from goirl_ref.scene import synthetic
from goirl_ref.scene.barricade import block
from goirl_ref.scene.preprocess import PreprocessConfig, preprocess
from goirl_ref.scene.timing import benchmark_preprocess

FAST = os.environ.get("GOIRL_FAST") == "1"
plt.rcParams["figure.dpi"] = 72          # keeps the committed notebook small
rng = np.random.default_rng(2)

# %% [markdown]
# ## 1. Layout families of the synthetic generator
#
# Every family has randomised geometry (lane counts, widths, arm angles, curvature), a lane graph in
# the Argoverse 2 vocabulary and drivable-area polygons (`synthetic.make_map`). The traffic model
# (`scene/synthetic/traffic.py`) then drives on it and one vehicle becomes the focal agent;
# `synthetic.make_scenario(rng, layout=...)` does both. Orange-red: the focal agent's 2 s history,
# magenta: its 3 s ground truth, blue-grey: the other agents.

# %%
scenes = {layout: synthetic.make_scenario(rng, layout=layout) for layout in synthetic.LAYOUTS}
fig, axes = plt.subplots(2, 3, figsize=(15, 10))
for ax, (layout, scenario) in zip(axes.ravel(), scenes.items()):
    viz.plot_scenario(scenario, ax=ax, title=f"{layout}: {len(scenario.map.lanes)} lanes, "
                                             f"{scenario.n_agents} agents")
plt.tight_layout()
for layout, scenario in scenes.items():
    assert len(scenario.map.lanes) > 0 and len(scenario.map.drivable_areas) > 0, layout
    assert scenario.valid[scenario.focal_index, scenario.n_observed - 1], layout

# %% [markdown]
# ## 2. The traffic model at work
#
# A crossing at a few time steps, recorded around a focal vehicle that turns at the junction:
# vehicles follow lane-graph routes (route choice at the junction), keep their distance (IDM), slow
# down for curves and change lanes. Agents appear and disappear as they enter and leave the view
# radius around the focal agent. The line behind each agent is its track so far.

# %%
candidates = synthetic.make_scenarios(rng, 8, layout="crossing", with_info=True)
crossing, info = next(((s, i) for s, i in candidates if i.junction and i.maneuver in ("left", "right")),
                      candidates[0])
print("focal manoeuvre:", info.maneuver, "| enters the junction:", info.junction)
steps = np.linspace(0, crossing.n_steps - 1, 4).astype(int)
fig, axes = plt.subplots(1, 4, figsize=(20, 5))
for ax, step in zip(axes, steps):
    viz.plot_scenario(crossing, ax=ax, step=step, show_future=False,
                      title=f"t = {crossing.timestamps[step] - crossing.timestamps[0]:.1f} s")
plt.tight_layout()
moved = np.hypot(*(crossing.positions[:, -1] - crossing.positions[:, 0]).T)[crossing.valid[:, [0, -1]].all(1)]
print(f"{len(moved)} agents seen at the first and last step moved {moved.mean():.1f} m on average")
assert moved.max() > 5.0

# %% [markdown]
# ## 3. A real Argoverse 2 scene
#
# The reader `goirl_ref.scene.av2.load_scenario` produces the same `Scenario` from an AV2
# `scenario_*.parquet` + `log_map_archive_*.json` folder (no `av2` package needed). The sample
# scenario is committed in `toy_data/argoverse2/` (Argoverse 2 data by Argo AI, CC BY-NC-SA 4.0: see
# the `LICENSE` there); `goirl_ref.scene.av2_toy_data` names its folder.

# %%
from goirl_ref.scene.av2 import load_scenario
from goirl_ref.scene.av2_toy_data import SAMPLE_SCENARIO_DIR

real = load_scenario(SAMPLE_SCENARIO_DIR)
ax = viz.plot_scenario(real, boundaries=True, title=f"Argoverse 2 {real.scenario_id[:8]}")
print(f"{real.n_agents} agents, {len(real.map.lanes)} lane segments, "
      f"{len(real.map.drivable_areas)} drivable polygons, {real.n_observed} observed steps")
assert real.n_observed == 20 and len(real.map.lanes) > 0

# %% [markdown]
# ## 4. A barricade (paper Fig. 1)
#
# `block(scenario, polygon)` returns a new scenario with the polygon marked undrivable. We put a
# 6 m x 8 m barricade across the turning focal agent's ground-truth path, 60 % of the way along it:
# preprocessing drops the DA nodes inside, so a model that reads the drivable area has to route
# around it.
# (`goirl_ref.scene.barricade.arm_barricade` instead blocks the whole junction arm the ground truth
# enters, when it has one.)

# %%
scenario = crossing
f, present = scenario.focal_index, scenario.n_observed - 1
future = scenario.positions[f, present:][scenario.valid[f, present:]]
ahead = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(future, axis=0).T))])
i = min(int(np.searchsorted(ahead, 0.6 * ahead[-1])), len(future) - 2)
centre = future[i]
direction = (future[i + 1] - future[max(i - 1, 0)]) / np.hypot(*(future[i + 1] - future[max(i - 1, 0)]))
normal = np.array([-direction[1], direction[0]])
barricade = np.array([centre + 3 * direction + 4 * normal, centre - 3 * direction + 4 * normal,
                      centre - 3 * direction - 4 * normal, centre + 3 * direction - 4 * normal])
blocked = block(scenario, barricade)
fig, axes = plt.subplots(1, 2, figsize=(14, 7))
viz.plot_scenario(scenario, ax=axes[0], title="original")
viz.plot_scenario(blocked, ax=axes[1], title="with a barricade")
for ax in axes:
    ax.set_xlim(centre[0] - 50, centre[0] + 50), ax.set_ylim(centre[1] - 50, centre[1] + 50)
assert len(blocked.blocked_regions) == 1 and len(scenario.blocked_regions) == 0

# %% [markdown]
# ## 5. Preprocessing
#
# `preprocess(scenario, PreprocessConfig())` returns a `SceneInputs` in the **agent frame**: origin at
# the focal agent's present position, +x along its heading (from its last 0.5 s of motion; the
# recorded heading when it is slower than 1 m/s). The rotation and origin are kept, so predictions
# map back to the world.

# %%
config = PreprocessConfig()
inputs = preprocess(scenario, config)
blocked_inputs = preprocess(blocked, config)
print(config)
for name in ("agent_features", "agent_history", "focal_future", "lane_nodes", "lane_dv", "da_nodes",
             "da_edges", "adaptor_index", "demo_cells"):
    print(f"{name:16s} {getattr(inputs, name).shape}")
print("lane_pre nnz per dilation:", dict(zip(inputs.lane_dilations, [m.nnz for m in inputs.lane_pre])))

np.testing.assert_allclose(inputs.agent_positions[0], 0.0, atol=1e-9)
np.testing.assert_allclose(inputs.to_world_frame(inputs.agent_positions),
                           scenario.positions[inputs.agent_indices, present], atol=1e-9)
assert abs(inputs.agent_history[0, -6, 1]) < 0.5        # the focal came from behind, along -x

# %% [markdown]
# ### 5.1 The lane graph and its dilated adjacency
#
# Each node is the midpoint of one ~2 m centerline step; `lane_pre[k][u, v] = 1` iff `v` is reached
# from `u` by exactly $\sigma_k$ predecessor steps, within a lane and across lane joints. The dilated
# matrices are binarised sparse matrix powers of the one-step matrix; `lane_suc[k]` is the
# transpose. Below: one-step edges, 8-step edges, and the left-neighbour links.

# %%
fig, axes = plt.subplots(1, 3, figsize=(18, 6))
viz.plot_scene_inputs(inputs, ax=axes[0], adjacency="pre", dilation=1)
viz.plot_scene_inputs(inputs, ax=axes[1], adjacency="pre", dilation=8, show_drivable=False)
viz.plot_scene_inputs(inputs, ax=axes[2], adjacency="left", show_drivable=False)
plt.tight_layout()

# %% [markdown]
# The same two-hop relation written as a readable loop over nodes, checked against the sparse power:

# %%
pre1 = inputs.lane_pre[0].tolil().rows                    # predecessors of every node
two_hops = np.zeros(inputs.lane_pre[1].shape, dtype=bool)
for u, preds in enumerate(pre1):
    for v in preds:
        for w in pre1[v]:
            two_hops[u, w] = True
assert np.array_equal(two_hops, inputs.lane_pre[1].toarray() > 0)
assert np.array_equal(inputs.lane_suc[3].toarray(), inputs.lane_pre[3].toarray().T)

# %% [markdown]
# ### 5.2 The drivable-area lattice, before and after the barricade
#
# DA nodes sit at the centres of the 1 m cells of the fine grid's extent that fall inside a drivable
# polygon and outside every blocked region. Edges link each node to its 8 neighbours at lattice
# offsets of 1, 2, 4 and 8 cells, in both directions.

# %%
removed = len(inputs.da_nodes) - len(blocked_inputs.da_nodes)
local_barricade = inputs.to_agent_frame(barricade)
zoom = local_barricade.mean(axis=0)
fig, axes = plt.subplots(1, 2, figsize=(12, 6))
for ax, item, title in ((axes[0], inputs, "DA lattice, 1-step edges"),
                        (axes[1], blocked_inputs, f"with the barricade: {removed} nodes fewer")):
    viz.plot_scene_inputs(item, ax=ax, show_lanes=False, da_dilation=1, title=title)
    ax.fill(*local_barricade.T, facecolor="none", edgecolor=viz.BLOCKED_COLOR, lw=2)
    ax.set_xlim(zoom[0] - 15, zoom[0] + 15), ax.set_ylim(zoom[1] - 15, zoom[1] + 15)
print(f"DA nodes {len(inputs.da_nodes)} -> {len(blocked_inputs.da_nodes)}, edges per dilation:",
      dict(zip(config.da_dilations, np.bincount(inputs.da_edge_dilation, minlength=4))))
assert removed > 0

# %% [markdown]
# The 8-neighbour edges at dilation 1 as a loop over nodes, against the vectorised index-image build:

# %%
cell_to_node = {tuple(c): i for i, c in enumerate(inputs.da_cells)}
loop_edges = {(i, cell_to_node[(r + dr, c + dc)]) for i, (r, c) in enumerate(inputs.da_cells)
              for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0) and (r + dr, c + dc) in cell_to_node}
first = inputs.da_edge_dilation == 0
assert loop_edges == set(zip(*inputs.da_edges[:, first].tolist()))

# %% [markdown]
# ### 5.3 The fine grid and the feature adaptor
#
# For every fine cell the adaptor takes the nearest DA node (a KD-tree query); cells farther than
# 1 m from every node are undrivable and get zeros. `adaptor_index` holds the node index, -1 there.

# %%
mask = (blocked_inputs.adaptor_index >= 0).reshape(blocked_inputs.fine_grid.shape)
ax = viz.plot_grid_feature(mask.astype(float), blocked_inputs.fine_grid, cmap="Greys", colorbar=False,
                           title=f"adaptor mask: {mask.sum()} of {mask.size} fine cells get a DA feature")
ax.fill(*local_barricade.T, facecolor="none", edgecolor=viz.BLOCKED_COLOR, hatch="///")
assert mask.sum() >= len(blocked_inputs.da_nodes)

# %% [markdown]
# ### 5.4 The coarse grid and the demonstration
#
# MaxEnt IRL plans on the 25 x 25 coarse grid (4 m cells). The ground-truth future becomes a
# demonstration by quantization (blue, through the cell centres): the agent's cell, then the cells
# the ground truth (magenta) passes through, joined 8-connected, padded to the horizon H = 25 like
# the sampled plans.

# %%
ax = viz.plot_scene_inputs(inputs, adjacency="pre", dilation=1, title="coarse grid + demonstration")
viz.plot_grid_lines(inputs.coarse_grid, ax=ax)
viz.plot_plans(inputs.demo_cells[None], np.array([inputs.demo_length]), inputs.coarse_grid, ax=ax,
               color=viz.PLAN_COLOR, alpha=1.0, linewidth=3)
demo = inputs.demo_cells[:inputs.demo_length]
print("demo cells:", demo.tolist())
assert np.array_equal(demo[0], inputs.coarse_grid.cell_of(np.zeros((1, 2)))[0])     # starts at the agent
assert np.all(np.abs(np.diff(demo, axis=0)).max(axis=1) == 1)                        # 8-connected

# %% [markdown]
# ### 5.5 How long does it take?
#
# Everything is vectorised (sparse matrix products, one `np.interp` for all centerlines, a KD-tree for
# the adaptor and the left/right links, an index image for the DA edges).

# %%
timing = benchmark_preprocess(list(scenes.values()) + [real], repeats=1 if FAST else 3)
assert timing["total_ms"].shape == (len(scenes) + 1,)

# %% [markdown]
# ## 6. Real traffic: an Argoverse 2 sensor log
#
# Argoverse 2 *sensor* logs annotate every tracked object as a 3-D box in the ego vehicle's frame at
# each 10 Hz LiDAR sweep, with the ego pose in the city frame beside it. `goirl_ref.scene.av2_sensor`
# moves the boxes to the city frame (`p_city = R(q_ego) p_ego + t_ego`, heading = yaw of
# `R(q_ego) R(q_obj)`, the ego pose interpolated at the sweep time) and cuts the log into 5 s
# forecasting windows: one `Scenario` per (vehicle track observed over the whole window, window start),
# the ego as track "AV". `python -m goirl_ref convert-sensor-logs` writes them as AV2 scenario folders.
# Two logs are committed in `toy_data/argoverse2/sensor_logs/` (CC BY-NC-SA 4.0, trimmed to what the
# reader reads: see the `README.md` there).

# %%
from goirl_ref.scene.av2 import load_map
from goirl_ref.scene.av2_sensor import load_sensor_log, log_folders, read_log_tracks
from goirl_ref.scene.av2_toy_data import SENSOR_LOGS_DIR

log_dirs = log_folders(SENSOR_LOGS_DIR)
log = read_log_tracks(log_dirs[0])
log_map = load_map(log["map_path"])
fig, ax = plt.subplots(figsize=(8, 8))
viz.plot_drivable_areas(log_map.drivable_areas, ax)
for lane in log_map.lanes.values():
    ax.plot(*lane.centerline.T, color=viz.LANE_COLOR, lw=0.8, zorder=1)
kinds = {"vehicle": "tab:blue", "bus": "tab:purple", "pedestrian": "tab:green"}
for i, kind in enumerate(log["object_types"]):
    xy = np.where(log["valid"][i, :, None], log["positions"][i], np.nan)
    is_av = log["track_ids"][i] == "AV"
    ax.plot(*xy.T, color="k" if is_av else kinds.get(kind, "tab:gray"), lw=3 if is_av else 1, zorder=3)
seen = log["positions"][log["valid"]]
ax.set_aspect("equal"), ax.set_xlim(seen[:, 0].min() - 20, seen[:, 0].max() + 20)
ax.set_ylim(seen[:, 1].min() - 20, seen[:, 1].max() + 20)
ax.set_title(f"log {log['log_id'][:8]} ({log['city']}): {len(log['track_ids'])} tracks over "
             f"{(log['sweep_times'][-1] - log['sweep_times'][0]) / 1e9:.1f} s; the ego (AV) in black")
print(f"{len(log['sweep_times'])} sweeps; types:",
      {k: log["object_types"].count(k) for k in sorted(set(log["object_types"]))})
assert log["track_ids"][0] == "AV" and log["valid"][0].all()

# %% [markdown]
# One window of that log, with the focal vehicle that moves farthest (left, world frame), and the
# constant-velocity baseline's six modes (CV-6: speed x yaw rate) in green in the agent frame, on the
# drivable lattice and lane centerlines the model reads (right; its title names the log, the window's
# first sweep, the focal track and the manoeuvre of the ground truth). The same preprocessing as for synthetic
# scenes runs on it; GoIRL's prediction needs a trained model (tutorials 05 and 06).

# %%
from goirl_ref.baselines import constant_velocity_multimodal
from goirl_ref.metrics import forecasting_metrics

windows = load_sensor_log(log_dirs[0], n_observed=20, n_future=30, stride=50)
travel = [np.linalg.norm(w.positions[w.focal_index, -1] - w.positions[w.focal_index, 0]) for w in windows]
window = windows[int(np.argmax(travel))]
scene = preprocess(window, PreprocessConfig())
pred, prob = constant_velocity_multimodal(scene.agent_history[:1], 30, valid=scene.agent_history_valid[:1])
fig, axes = plt.subplots(1, 2, figsize=(15, 7))
viz.plot_scenario(window, ax=axes[0], title=f"window {window.scenario_id[37:40]}: "
                                            f"{window.n_agents} agents, focal {window.track_ids[window.focal_index][:8]}")
viz.plot_prediction_scene(scene, pred[0], prob[0], ax=axes[1], ground_truth=scene.focal_future[:30],
                          method="CV-6 (agent frame)")
fde = forecasting_metrics(pred, prob, scene.focal_future[None, :30], k=6)["min_fde"][0]
print(f"{len(windows)} windows at stride 50; focal travels {max(travel):.1f} m; CV-6 minFDE6 {fde:.2f} m")
assert window.valid[window.focal_index].all() and np.isfinite(fde)
