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
# # 03 · The context encoder and the reward: stage 1 of GoIRL
#
# Stage 1 of GoIRL turns a scene into a reward map (paper Sec. 3.3, 3.4 and App. A.1): three encoders
# read the scene as graphs (a 1-D CNN + FPN over the **agents'** histories $C_A$, the dilated
# `LaneConv` over the **lane graph** $C_L$, `PointDA` over the **drivable-area (DA) lattice** $C_D$),
# graph attention fuses them, the **feature adaptor** copies the fused DA features onto a 100 x 100
# grid at 1 m ($\mathcal{C}_{fine}$, zeros where undrivable), and strided CNNs with 1x1 heads give the
# 25 x 25 reward $\mathcal{R}$ and goal reward $\mathcal{R}_{goal}$. Soft value iteration (Alg. 1) turns
# them into the MaxEnt policy $\pi(a|s) = \exp(Q(s,a) - V(s))$ (Eq. 4); training maximises
# $P(\tau) \propto \exp \sum_i \mathcal{R}(s_i)$ (Eq. 2) of the demonstrations.
#
# We follow one T-junction scene through it with the **pre-trained checkpoint** of
# `toy_data/checkpoint` (`goirl_ref.checkpoint.load_pretrained`: config `small_da2`, the small widths
# on a 2-m DA lattice, trained by `python -m goirl_ref run` for 1200 steps), beside the same network at
# its random initialisation, and finally put a barricade into the scene (the paper's Fig. 1).

# %%
# %matplotlib inline
import os

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.path import Path as PolygonPath
from threadpoolctl import threadpool_limits

from goirl_ref import viz
from goirl_ref.checkpoint import load_pretrained
from goirl_ref.encoder.stage1 import collate, count_parameters, init_stage1, stage1_forward
from goirl_ref.irl import expected_svf, sample_plans, soft_value_iteration
from goirl_ref.model import stage1_validation
from goirl_ref.scene import synthetic
from goirl_ref.scene.barricade import arm_barricade, block
from goirl_ref.scene.preprocess import preprocess

FAST = os.environ.get("GOIRL_FAST") == "1"
N_HELD_OUT = 8 if FAST else 24                     # synthetic T-junction scenes (held out)
plt.rcParams["figure.dpi"] = 72                    # keeps the committed notebook small
config, params, _ = load_pretrained()              # (config, stage-1 params, stage-2 params)
stage1 = config.stage1
untrained = init_stage1(np.random.default_rng(0), stage1)   # the same network, torch's initialisations
print(f"{count_parameters(params):,} stage-1 parameters")

# %% [markdown]
# ## 1. What each encoder sees
#
# The scenes are synthetic T-junctions (`synthetic.make_scenarios`, tutorial 02) from a generator seed
# of their own; the showcase is the first whose focal agent turns and has a junction arm to block.
#
# **Agents** (App. A.1, "Agent Feature Encoder"): $A \in \mathbb{R}^{N_a \times t_p \times F'_a}$, for
# every agent and each of the $t_p = 20$ observed steps (2 s at 10 Hz) the displacement from the
# previous step, a validity flag and the time relative to the present
# (`SceneInputs.agent_features = [dx, dy, valid, t_rel]`). Left: the histories in the focal agent's
# frame (focal orange-red, ground truth magenta); right: the step length $\|(dx, dy)\|$ per 0.1 s,
# blank where an agent was not observed. The 1-D CNN with an FPN slides over the time axis of this table.

# %%
with threadpool_limits(1):
    held_out = synthetic.make_scenarios(np.random.default_rng(4), N_HELD_OUT, layout="t_junction", with_info=True)
    held_out_inputs = [preprocess(s, config.preprocess) for s, _ in held_out]
show_index = next(i for i, (s, info) in enumerate(held_out)
                  if info.maneuver in ("left", "right") and arm_barricade(s) is not None)
scenario, info = held_out[show_index]
inputs = held_out_inputs[show_index]
grid, coarse = inputs.fine_grid, inputs.coarse_grid
print(f"showcase {scenario.scenario_id}: the focal turns {info.maneuver}; {len(inputs.agent_features)} agents, "
      f"{len(inputs.lane_nodes)} lane nodes, {len(inputs.da_nodes)} DA nodes")
features = inputs.agent_features                                          # N_a, T, 4
step_length = np.ma.masked_where(features[..., 2] == 0, np.hypot(features[..., 0], features[..., 1]))
fig, axes = plt.subplots(1, 2, figsize=(12, 5))
viz.plot_scene_inputs(inputs, ax=axes[0], show_lanes=False, title="agent histories (agent frame)")
image = axes[1].imshow(step_length, aspect="auto", cmap="viridis", interpolation="nearest",
                       extent=(features[0, 0, 3] - 0.05, 0.05, len(features) - 0.5, -0.5))
fig.colorbar(image, ax=axes[1], label="m per step")
axes[1].set(xlabel="t relative to the present (s)", ylabel="agent (row 0 = focal)",
            title="agent_features: |(dx, dy)|, blank = unobserved")
plt.tight_layout()
print("agent_features", features.shape, "| focal speed at present: "
      f"{np.hypot(*features[0, -1, :2]) / (features[0, -1, 3] - features[0, -2, 3]):.1f} m/s")
assert np.all(features[..., 3] <= 0) and np.all(features[0, :, 2] == 1)   # the focal is seen throughout

# %% [markdown]
# **Lanes**: nodes are midpoints of ~2 m centerline steps, with the step vector $\Delta v_i$ as a
# feature ($u_i = \psi_1(\Delta v_i) + \psi_2(v_i)$). `LaneConv` sums messages along predecessor /
# successor edges at dilations $\sigma \in \{1, 2, 4, 8, 16, 32\}$ and along left / right neighbours
# (App. A.1, the $C_L$ equation): a dilation-$\sigma$ edge jumps about $2\sigma$ m along the lane, so
# two layers reach far up the road. Left: one-step predecessor edges; middle: dilation 8; right:
# left-neighbour links between parallel lanes.
#
# **Drivable area**: DA nodes sit on a lattice inside the drivable area within the 100 m square around
# the focal agent (App. A.1, "Drivable Area Encoder"), every 2 m in `small_da2` (the paper's 1 m costs
# about 4 x more per step: [docs/choices.md](../docs/choices.md#drivable-area-lattice)). Each node is
# linked to its 8 lattice neighbours at offsets of 1, 2, 4 and 8 lattice steps; `PointDA` maps every
# neighbour's feature and relative position through an MLP, max-pools over the neighbours and fuses
# the result with the node's own feature. The two panels on the right zoom on the junction:
# dilation-1 and dilation-4 edges.

# %%
zoom = coarse.center_of(inputs.demo_cells[inputs.demo_length - 1])
fig, axes = plt.subplots(1, 5, figsize=(16, 3.6))
viz.plot_scene_inputs(inputs, ax=axes[0], adjacency="pre", dilation=1, show_agents=False)
viz.plot_scene_inputs(inputs, ax=axes[1], adjacency="pre", dilation=8, show_drivable=False, show_agents=False)
viz.plot_scene_inputs(inputs, ax=axes[2], adjacency="left", show_drivable=False, show_agents=False)
for ax, dilation in zip(axes[3:], (1, 4)):
    viz.plot_scene_inputs(inputs, ax=ax, show_lanes=False, da_dilation=dilation, title=f"DA, dilation {dilation}")
    viz.zoom_to(ax, zoom, margin=12.0)
plt.tight_layout()
print("lane edges per dilation:", dict(zip(inputs.lane_dilations, [m.nnz for m in inputs.lane_pre])),
      "| left links:", inputs.lane_left.nnz,
      "| DA edges per dilation:", dict(zip(inputs.da_dilations, np.bincount(inputs.da_edge_dilation).tolist())))

# %% [markdown]
# ## 2. The forward pass and the feature adaptor
#
# `collate` concatenates the graphs of a list of scenes into one mini-batch (node offsets added to
# every index); `stage1_forward` runs the three encoders, the fusion, the adaptor and the reward head.
# The adaptor (Sec. 3.3 and App. A.1, "Feature Adaptor") gives every fine cell the fused feature of
# its nearest DA node, or zeros when that node is more than `adaptor_max_distance` = 1.5 m away
# (a cell inside the 2-m lattice is at most $\sqrt 2$ m from a node). Written as a loop over the cells,
# against the library's gather:

# %%
with threadpool_limits(1):
    outputs, _ = stage1_forward(params, collate([inputs]), stage1)
    outputs_untrained, _ = stage1_forward(untrained, collate([inputs]), stage1)
for name, value in outputs._asdict().items():
    print(f"  {name:15s} {value.shape}")
C_D, C_fine = outputs.C_D, outputs.C_fine[0]                           # (N_d, F_d), (F_d, H, W)
loop_C_fine = np.zeros_like(C_fine)
for cell, node in enumerate(inputs.adaptor_index):                       # row-major cell r * W + c
    if node >= 0:
        row, col = divmod(cell, grid.width)
        loop_C_fine[:, row, col] = C_D[node]
assert np.allclose(loop_C_fine, C_fine)
assert outputs.C_fine.shape == (1, stage1.da_feature, 100, 100)
assert outputs.reward.shape == outputs.goal_reward.shape == (1, 25, 25)

# %% [markdown]
# What the reward head reads: the adaptor mask (cells with a DA feature) and the three of the
# $F_d = 16$ channels of $\mathcal{C}_{fine}$ with the largest spread over the drivable cells, untrained
# (top) and trained (bottom). Untrained, the channels already differ between road interior, road edge
# and junction, because `PointDA` sees relative neighbour positions (a node at the road edge has no
# neighbours on one side). Trained, they separate the travel directions, the junction and the lane the
# agent is on. Off the road every channel is exactly 0.

# %%
mask = (inputs.adaptor_index >= 0).reshape(grid.shape)
fig, axes = plt.subplots(2, 4, figsize=(12, 6.4))
for row, (name, out) in zip(axes, (("untrained", outputs_untrained), ("trained", outputs))):
    fine = out.C_fine[0]
    viz.plot_grid_feature(mask.astype(float), grid, ax=row[0], cmap="Greys", colorbar=False,
                          title=f"adaptor mask: {mask.sum()} cells")
    for ax, channel in zip(row[1:], np.argsort(fine[:, mask].std(axis=1))[::-1][:3]):
        viz.plot_grid_feature(fine[channel], grid, ax=ax, title=f"{name}: channel {channel}")
plt.tight_layout()
assert np.all(C_fine[:, ~mask] == 0.0) and mask.sum() >= len(inputs.da_nodes)

# %% [markdown]
# ## 3. Reward, policy and visitation
#
# The reward head gives two 25 x 25 maps on 4 m cells: $\mathcal{R}(s)$, collected in every state a plan
# passes, and $\mathcal{R}_{goal}(s)$, the value of ending there (both $\le 0$, a `logsigmoid`).
# `soft_value_iteration` runs Alg. 1 (its exact finite-horizon form, `time_dependent=True`, whose
# `policy[t]` is the decision rule of step `t`); `expected_svf` runs the forward pass: `svf[s]`, the
# expected number of moves out of `s`, and `goal_svf[s]`, the probability that a plan ends at `s`,
# i.e. Eq. 3's $\mathbb{E}[\mu]$. `sample_plans` draws plans from the policy. All start at the focal
# agent's cell. Top: the untrained network; bottom: the checkpoint.


# %%
def policy_maps(params, scenes, n_plans=30, seed=0):
    """Rewards, first-decision policy, expected visitation and sampled plans of stage 1 for a list of scenes."""
    batch = collate(scenes)
    with threadpool_limits(1):
        outputs, _ = stage1_forward(params, batch, stage1)
        vi = soft_value_iteration(outputs.reward, outputs.goal_reward, stage1.n_iters,
                                  time_dependent=stage1.time_dependent)
        start = batch.demo_cells[:, 0]
        svf, goal_svf = expected_svf(vi.policy, start, stage1.horizon)
        plans, lengths = sample_plans(vi.policy, start, stage1.horizon, n_plans, np.random.default_rng(seed))
    return dict(reward=outputs.reward, goal_reward=outputs.goal_reward, first_policy=vi.policy[0], svf=svf,
                goal_svf=goal_svf, plans=plans, lengths=lengths)


def show_policy_maps(axes, maps, scene, b=0, label=""):
    """Four panels: reward, goal reward, policy of the first decision, visitation + plans + ground truth."""
    viz.plot_reward(maps["reward"][b], coarse, ax=axes[0], title=f"{label}reward R")
    viz.plot_reward(maps["goal_reward"][b], coarse, ax=axes[1], goal=True, title=f"{label}goal reward")
    viz.plot_scene_inputs(scene, ax=axes[2], show_lanes=False)
    viz.plot_policy(maps["first_policy"][b], coarse, ax=axes[2], end_scale=6.0, title=f"{label}policy (step 0)")
    viz.plot_grid_feature(maps["svf"][b] + maps["goal_svf"][b], coarse, ax=axes[3], cmap="Blues",
                          title=f"{label}E[visits] + plans")
    viz.plot_plans(maps["plans"][b], maps["lengths"][b], coarse, ax=axes[3], jitter=0.3, alpha=0.4)
    axes[3].plot(*scene.focal_future[scene.focal_future_valid].T, color=viz.GROUND_TRUTH_COLOR, lw=2)


before, after = policy_maps(untrained, [inputs]), policy_maps(params, [inputs])
fig, axes = plt.subplots(2, 4, figsize=(12, 6.8))
show_policy_maps(axes[0], before, inputs, label="untrained: ")
show_policy_maps(axes[1], after, inputs, label="trained: ")
plt.tight_layout()
print(f"E[number of moves]: untrained {before['svf'].sum():.2f}, trained {after['svf'].sum():.2f}; "
      f"goal_svf sums to {before['goal_svf'].sum():.6f} and {after['goal_svf'].sum():.6f}")
assert np.isclose(before["goal_svf"].sum(), 1.0) and np.isclose(after["goal_svf"].sum(), 1.0)

# %% [markdown]
# **Untrained**, both maps stay near $\log \sigma(0) = -0.69$ (the `logsigmoid` of a near-zero logit;
# between about -1.6 and -0.3), with some structure because road and zero (off-road) features give different
# outputs. The policy (arrows: the expected move of each cell's first decision; magenta dots: the
# probability to stop there) drifts a little in every direction, the expected visitation is a blob
# around the agent, and the plans (blue, black dot at the start) wander for the whole horizon of 25
# states with no regard for the road.
#
# **Trained**, the maps read like the scene. The road ahead of the agent and the arms it can turn into
# have the highest reward; the road just behind the agent the lowest (darker than the off-road area):
# the untrained policy wandered backwards as often as forwards, the demonstrations never do, so Eq. 3's
# $\mathbb{E}[\mu] - \mu_\mathcal{D}$ pushed those cells down hardest. Off-road cells sit at an
# intermediate level: once the policy stopped going there the gradient there vanished. MaxEnt IRL
# shapes the reward only where the policy's visitation differs from the demonstrations. The goal reward
# is high along the road ahead and the arms, where 3-s futures end. The policy moves along the road,
# cells off the road stop at once (the magenta dots), and the plans are short and follow the road ahead
# to the junction, where this driver turns.
# (The grid border lights up in some maps: the 3x3 convolutions pad with zeros.)
#
# ## 4. What training bought, measured
#
# Training minimises the mean MaxEnt NLL of the demonstrations, $-\log P(\tau_\mathcal{D})$ (Eq. 2);
# `stage1_loss` returns its gradient for every parameter: `maxent_nll` supplies
# $\partial \mathrm{NLL} / \partial \mathcal{R} = \mathbb{E}[\mu] - \mu_\mathcal{D}$ (Eq. 3) and
# `stage1_backward` carries it back through the reward head, the adaptor (a scatter-add onto the DA
# nodes), the fusion and the three encoders (tutorial 05 takes one such step by hand, tutorial 06 runs
# the training). `stage1_validation` reports the NLL and `goal_mass_within_1`: the share of the
# plan-end distribution (`goal_svf`) within one coarse cell (a 3 x 3 block, 12 m x 12 m) of the
# demonstration's last cell, here on the held-out T-junction scenes.

# %%
with threadpool_limits(1):
    batches = [collate(held_out_inputs[i:i + 8]) for i in range(0, N_HELD_OUT, 8)]
    validation = {name: stage1_validation(p, batches, stage1) for name, p in
                  (("untrained", untrained), ("trained", params))}
for name, v in validation.items():
    print(f"{name:9s} NLL {v['nll']:6.2f} nats | goal mass within one cell {v['goal_mass_within_1']:.3f} "
          f"({v['n_scenes']} scenes)")
assert validation["trained"]["nll"] < 0.3 * validation["untrained"]["nll"]
assert validation["trained"]["goal_mass_within_1"] > 4 * validation["untrained"]["goal_mass_within_1"]

# %% [markdown]
# The untrained model spreads the plan distribution over thousands of long wandering plans, so a
# demonstration costs tens of nats; the trained one puts a large share of its plan ends within 12 m
# of the true end.
#
# ## 5. A barricade across the arm the focal agent turns into (paper Fig. 1)
#
# `arm_barricade` returns a one-lane corridor (6 m wide) over the later part of the focal agent's
# ground-truth path through the junction; `block` marks it undrivable and `preprocess` drops the DA
# nodes inside. Nothing else changes: same agents, same lanes, same demonstration.

# %%
barricade = arm_barricade(scenario)
blocked_scenario = block(scenario, barricade)
blocked_inputs = preprocess(blocked_scenario, config.preprocess)
local_barricade = inputs.to_agent_frame(barricade)
blocked_mask = (blocked_inputs.adaptor_index >= 0).reshape(grid.shape)
lost = mask & ~blocked_mask
fig, axes = plt.subplots(1, 2, figsize=(10, 5))
viz.plot_scenario(blocked_scenario, ax=axes[0], title="the scene with a barricade (world frame)")
viz.zoom_to(axes[0], scenario.positions[scenario.focal_index, scenario.n_observed - 1], margin=50.0)
viz.plot_grid_feature(np.where(lost, 1.0, np.nan), grid, ax=axes[1], cmap="Reds", vmin=0, vmax=1.2,
                      colorbar=False)                                 # NaN cells stay blank
viz.plot_scene_inputs(blocked_inputs, ax=axes[1], show_lanes=False,
                      title=f"fine cells that lose their DA feature: {lost.sum()}")
viz.plot_region(local_barricade, ax=axes[1], hatch=False)
plt.tight_layout()
assert lost.sum() > 0 and not (blocked_mask & ~mask).any()

# %% [markdown]
# The coarse cells "inside the barricade" are those whose centre lies in the polygon. On them we compare
# the scene with and without the barricade: the mean reward $\mathcal{R}$, the mean goal reward, and the
# probability that a plan ends inside (`goal_svf` summed over the cells), untrained and trained.


# %%
def barricade_effect(params, scenario, barricade):
    """Stage-1 maps of the open and the blocked scene, and the numbers on the cells inside the barricade."""
    open_inputs = preprocess(scenario, config.preprocess)
    closed_inputs = preprocess(block(scenario, barricade), config.preprocess)
    centres = coarse.center_of(np.stack(np.indices(coarse.shape), axis=-1)).reshape(-1, 2)     # h*w, 2
    inside = PolygonPath(open_inputs.to_agent_frame(barricade)).contains_points(centres).reshape(coarse.shape)
    maps = policy_maps(params, [open_inputs, closed_inputs])
    numbers = dict(reward=maps["reward"][:, inside].mean(1), goal_reward=maps["goal_reward"][:, inside].mean(1),
                   end_inside=maps["goal_svf"][:, inside].sum(1), n_cells=int(inside.sum()))
    numbers["reward_drop"] = numbers["reward"][0] - numbers["reward"][1]
    return maps, numbers


effect = {"untrained": barricade_effect(untrained, scenario, barricade),
          "trained": barricade_effect(params, scenario, barricade)}
print(f"{effect['trained'][1]['n_cells']} coarse cells inside the barricade;  values: open -> blocked")
for name, (_, n) in effect.items():
    print(f"{name:10s} R {n['reward'][0]:6.2f} -> {n['reward'][1]:6.2f} | R_goal {n['goal_reward'][0]:6.2f} -> "
          f"{n['goal_reward'][1]:6.2f} | P(plan ends inside) {n['end_inside'][0]:.3f} -> {n['end_inside'][1]:.3f}")
drop = {name: n["reward_drop"] for name, (_, n) in effect.items()}
end_inside = effect["trained"][1]["end_inside"]
assert drop["trained"] > 0.1 and drop["trained"] > drop["untrained"] + 0.05
assert end_inside[1] < 0.9 * end_inside[0]

trained = effect["trained"][0]
fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
viz.plot_grid_feature(trained["reward"][1] - trained["reward"][0], coarse, ax=axes[0], cmap="RdBu",
                      vmin=-2.0, vmax=2.0, title="trained: R(blocked) - R(open)")
viz.plot_reward(trained["reward"][1], coarse, ax=axes[1], title="trained: R, blocked scene")
viz.plot_grid_feature(trained["svf"][1] + trained["goal_svf"][1], coarse, ax=axes[2], cmap="Blues",
                      title="trained: E[visits] + plans, blocked")
viz.plot_plans(trained["plans"][1], trained["lengths"][1], coarse, ax=axes[2], jitter=0.3, alpha=0.4)
for ax in axes:
    viz.plot_region(local_barricade, ax=ax, hatch=False)
plt.tight_layout()

# %% [markdown]
# Left: the change the barricade causes (red = lower). It is confined to the barricade and its
# immediate neighbours: the two strided 3x3 convolutions of the reward head see about 7 m around a
# coarse cell, so a few cells next to the barricade change too. Middle: the reward of the blocked
# scene; right: its expected visitation and sampled plans.
#
# Why the reward falls: the barricade lies on the demonstrated path, on road the trained head finds
# attractive. In the blocked scene the adaptor writes zeros there, what an off-road cell looks like, and the
# trained head gives those the lower, off-road reward. The untrained head reacts a little (zeros are a
# different input than road features); the trained one clearly more, its goal reward there falls too,
# and the blocked scene's plans stop short of the barricade.
#
# Is the showcase typical? The same numbers for the other held-out scenes whose focal agent turns and
# has a junction arm to block (trained weights):

# %%
turning = [s for s, info in held_out
           if s is not scenario and info.maneuver in ("left", "right") and arm_barricade(s) is not None]
drops = []
for other in turning:
    _, n = barricade_effect(params, other, arm_barricade(other))
    drops.append(n["reward_drop"])
    print(f"{other.scenario_id}: R inside {n['reward'][0]:6.2f} -> {n['reward'][1]:6.2f} | R_goal "
          f"{n['goal_reward'][0]:6.2f} -> {n['goal_reward'][1]:6.2f} | P(end inside) {n['end_inside'][0]:.3f} -> "
          f"{n['end_inside'][1]:.3f}")
print(f"reward drop inside the barricade: mean {np.mean(drops):.2f} over {len(drops)} scenes, "
      f"{np.sum(np.array(drops) > 0)} of them positive")

# %% [markdown]
# The effect is learned, not built in: nothing in the method forces the reward of zero features below
# that of the road they replace. It shows here because the barricade covers the road a driver would
# take, and demonstrations only ever drive over cells with DA features. Plans can still end inside the
# barricade, so the reward alone does not rule it out; in the paper the drivable-area experiment
# (Fig. 5, App. C.1) judges the final trajectories, which stage 2 decodes from these plans (tutorials
# 04 and 07), with `barricade.mass_entering` as the measure.
#
# **Summary.** Stage 1 is an encoder whose output is a reward map: agents, lanes and the drivable area
# are read as graphs, the adaptor puts the DA features on a grid (zeros off the road), and the reward
# head + MaxEnt IRL turn them into a policy whose gradient is the visitation difference of Eq. 3.
# Because the reward is computed from the drivable area of the scene at hand, a barricade changes it
# without retraining.
