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
# Stage 1 of GoIRL turns a scene into a reward map (paper Sec. 3.3, 3.4 and App. A.1):
#
# 1. three encoders read the scene as graphs: a 1-D CNN + FPN over the **agents'** histories
#    ($C_A$), the dilated `LaneConv` over the **lane graph** ($C_L$) and `PointDA` over the
#    **drivable-area (DA) lattice** ($C_D$); graph-attention fusion (App. A.1, Fig. 6) mixes them;
# 2. the **feature adaptor** copies the fused DA features onto a 100 x 100 grid at 1 m,
#    $\mathcal{C}_{fine}$, with zeros in undrivable cells; strided CNNs compress it to the 25 x 25
#    $\mathcal{C}_{coarse}$ and 1x1 convolutions give the reward $\mathcal{R}$ and the goal reward
#    $\mathcal{R}_{goal}$ (Sec. 3.3, "Feature Adaptor");
# 3. soft value iteration (Alg. 1) turns the rewards into the MaxEnt policy
#    $\pi(a|s) = \exp(Q(s,a) - V(s))$ (Eq. 4), and training maximises the likelihood of the
#    demonstrations, $P(\tau) \propto \exp \sum_i \mathcal{R}(s_i)$ (Eq. 2), with the gradient
#    $\nabla \mathcal{L}_\mathcal{D} = (\mu_\mathcal{D} - \mathbb{E}[\mu]) \nabla \mathcal{R}$ (Eq. 3).
#
# This notebook follows one T-junction scene through all of it, before and after a short stage-1
# training, and then puts a barricade into it (the paper's Fig. 1): the cells under the barricade
# lose their DA nodes, the adaptor writes zeros there, and the trained reward head gives them a
# lower reward.

# %%
# %matplotlib inline
import os
import time
import warnings

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.path import Path as PolygonPath
from threadpoolctl import threadpool_limits

from goirl_ref import nn, viz
from goirl_ref.encoder.stage1 import collate, count_parameters, init_stage1, stage1_forward
from goirl_ref.irl import expected_svf, sample_plans, soft_value_iteration
from goirl_ref.model import GoIRLConfig, stage1_loss, stage1_validation
from goirl_ref.scene import synthetic
from goirl_ref.scene.barricade import arm_barricade, block
from goirl_ref.scene.preprocess import preprocess
warnings.filterwarnings("ignore", message="IProgress not found")   # tqdm.auto in a kernel without widgets
from goirl_ref.train import epoch_order  # noqa: E402

FAST = os.environ.get("GOIRL_FAST") == "1"
N_TRAIN, N_STEPS, BATCH = (16, 32, 2) if FAST else (48, 240, 2)
N_HELD_OUT = 8                            # the same held-out scenes (and showcase) in both settings
LEARNING_RATE = 3e-3                      # higher than the CLI's 1e-3: the run here is short
plt.rcParams["figure.dpi"] = 72           # keeps the committed notebook small

config = GoIRLConfig.named("small")       # preprocessing + stage-1 sizes of the small model
stage1 = config.stage1
print(f"training on {N_TRAIN} T-junction scenes, {N_STEPS} steps of batch {BATCH}")

# %% [markdown]
# ## 0. Data and the showcase scene
#
# Training scenes and held-out scenes come from the synthetic T-junction family
# (`synthetic.make_scenarios`, tutorial 02), with separate generators. The showcase is the first
# held-out scene whose focal vehicle turns at the junction and for which
# `arm_barricade` finds a junction arm to block (used in section 6).

# %%
with threadpool_limits(1):
    train_scenarios = synthetic.make_scenarios(np.random.default_rng(3), N_TRAIN, layout="t_junction")
    held_out = synthetic.make_scenarios(np.random.default_rng(4), N_HELD_OUT, layout="t_junction",
                                        with_info=True)
    train_inputs = [preprocess(s, config.preprocess) for s in train_scenarios]
    held_out_inputs = [preprocess(s, config.preprocess) for s, _ in held_out]
show_index = next(i for i, (s, info) in enumerate(held_out)
                  if info.maneuver in ("left", "right") and arm_barricade(s) is not None)
scenario, info = held_out[show_index]
inputs = held_out_inputs[show_index]
grid, coarse = inputs.fine_grid, inputs.coarse_grid
print(f"showcase {scenario.scenario_id}: the focal turns {info.maneuver}; {len(inputs.agent_features)} agents, "
      f"{len(inputs.lane_nodes)} lane nodes, {len(inputs.da_nodes)} DA nodes")

# %% [markdown]
# ## 1. What each encoder sees
#
# ### 1.1 The agent encoder: kinematic histories
#
# The agent encoder (App. A.1, "Agent Feature Encoder") reads
# $A \in \mathbb{R}^{N_a \times t_p \times F'_a}$: for every agent and each of the $t_p = 20$ observed
# steps (2 s at 10 Hz) the displacement from the previous step, a validity flag and the time
# relative to the present (`SceneInputs.agent_features = [dx, dy, valid, t_rel]`). Left: the
# histories in the focal agent's frame (focal orange-red, ground truth magenta); right: the step
# length $\|(dx, dy)\|$ each agent covers per 0.1 s, blank where the agent was not observed. The
# 1-D CNN with an FPN slides over the time axis of this table.

# %%
features = inputs.agent_features                                          # N_a, T, 4
step_length = np.ma.masked_where(features[..., 2] == 0, np.hypot(features[..., 0], features[..., 1]))
fig, axes = plt.subplots(1, 2, figsize=(12, 5))
viz.plot_scene_inputs(inputs, ax=axes[0], show_lanes=False, title="agent histories (agent frame)")
image = axes[1].imshow(step_length, aspect="auto", cmap="viridis", interpolation="nearest",
                       extent=(features[0, 0, 3] - 0.05, 0.05, len(features) - 0.5, -0.5))
fig.colorbar(image, ax=axes[1], label="m per step")
axes[1].set_xlabel("t relative to the present (s)"), axes[1].set_ylabel("agent (row 0 = focal)")
axes[1].set_title("agent_features: |(dx, dy)|, blank = unobserved")
plt.tight_layout()
print("agent_features", features.shape, "| focal speed at present: "
      f"{np.hypot(*features[0, -1, :2]) / (features[0, -1, 3] - features[0, -2, 3]):.1f} m/s")
assert np.all(features[..., 3] <= 0) and np.all(features[0, :, 2] == 1)   # the focal is seen throughout

# %% [markdown]
# ### 1.2 The lane encoder: the lane graph with dilated edges
#
# Lane nodes are midpoints of ~2 m centerline steps, with the step vector $\Delta v_i$ as a feature
# ($u_i = \psi_1(\Delta v_i) + \psi_2(v_i)$). `LaneConv` sums messages along predecessor /
# successor edges at dilations $\sigma \in \{1, 2, 4, 8, 16, 32\}$ and along left / right
# neighbours (App. A.1, the $C_L$ equation): a dilation-$\sigma$ edge jumps $\sigma$ nodes
# (about $2\sigma$ m) along the lane, so two layers already reach far up the road. Left: one-step
# predecessor edges; middle: dilation 8; right: left-neighbour links between parallel lanes.

# %%
fig, axes = plt.subplots(1, 3, figsize=(12, 4.5))
viz.plot_scene_inputs(inputs, ax=axes[0], adjacency="pre", dilation=1, show_agents=False)
viz.plot_scene_inputs(inputs, ax=axes[1], adjacency="pre", dilation=8, show_drivable=False, show_agents=False)
viz.plot_scene_inputs(inputs, ax=axes[2], adjacency="left", show_drivable=False, show_agents=False)
plt.tight_layout()
print("edges per dilation:", dict(zip(inputs.lane_dilations, [m.nnz for m in inputs.lane_pre])),
      "| left links:", inputs.lane_left.nnz)

# %% [markdown]
# ### 1.3 The DA encoder: the drivable-area lattice
#
# DA nodes sit every 1 m inside the drivable area, within the 100 m square around the focal agent
# (App. A.1, "Drivable Area Encoder"). Each node is linked to its 8 lattice neighbours at offsets of
# 1, 2, 4 and 8 cells; `PointDA` maps every neighbour's feature and relative position through an
# MLP, max-pools over the neighbours and fuses the result with the node's own feature. Zoom on the
# junction: dilation-1 edges (left) and dilation-4 edges (right).

# %%
zoom = inputs.coarse_grid.center_of(inputs.demo_cells[inputs.demo_length - 1])
fig, axes = plt.subplots(1, 2, figsize=(10, 5))
for ax, dilation in zip(axes, (1, 4)):
    viz.plot_scene_inputs(inputs, ax=ax, show_lanes=False, da_dilation=dilation,
                          title=f"DA lattice, dilation-{dilation} edges")
    ax.set_xlim(zoom[0] - 12, zoom[0] + 12), ax.set_ylim(zoom[1] - 12, zoom[1] + 12)
plt.tight_layout()
print("DA edges per dilation:", dict(zip(inputs.da_dilations, np.bincount(inputs.da_edge_dilation))))

# %% [markdown]
# ## 2. The forward pass and the feature adaptor
#
# `init_stage1` draws every parameter (torch's default initialisations), `collate` concatenates the
# graphs of a list of scenes into one mini-batch (node offsets added to every index), and
# `stage1_forward` runs the three encoders, the fusion, the adaptor and the reward head.

# %%
params = init_stage1(np.random.default_rng(0), stage1)
with threadpool_limits(1):
    outputs, _ = stage1_forward(params, collate([inputs]), stage1)
print(f"{count_parameters(params):,} parameters")
for name, value in outputs._asdict().items():
    print(f"  {name:15s} {value.shape}")
assert outputs.C_fine.shape == (1, stage1.da_feature, 100, 100)
assert outputs.reward.shape == outputs.goal_reward.shape == (1, 25, 25)

# %% [markdown]
# The adaptor (Sec. 3.3 and App. A.1, "Feature Adaptor") gives every fine cell the fused feature
# of its nearest DA node, or zeros when that node is more than 1 m away. Written as a loop over the
# cells, against the library's gather:

# %%
C_D, C_fine = outputs.C_D, outputs.C_fine[0]                           # (N_d, F_d), (F_d, H, W)
loop_C_fine = np.zeros_like(C_fine)
for cell, node in enumerate(inputs.adaptor_index):                       # row-major cell r * W + c
    if node >= 0:
        row, col = divmod(cell, grid.width)
        loop_C_fine[:, row, col] = C_D[node]
assert np.allclose(loop_C_fine, C_fine)

# %% [markdown]
# What the reward head reads: the adaptor mask (cells with a DA feature) and three of the
# $F_d = 16$ channels of $\mathcal{C}_{fine}$ (those with the largest spread over the drivable
# cells). With untrained weights the channels already differ between road interior, road edge and
# junction, because `PointDA` sees relative neighbour positions (a node at the road edge has no
# neighbours on one side); the fusion adds what the lanes and agents contribute. Off the road every
# channel is exactly 0.


# %%
def show_fine_channels(C_fine, mask, title):
    """The adaptor mask and the 3 channels of C_fine with the largest spread over masked cells."""
    channels = np.argsort(C_fine[:, mask].std(axis=1))[::-1][:3]
    fig, axes = plt.subplots(1, 4, figsize=(12, 3.3))
    viz.plot_grid_feature(mask.astype(float), grid, ax=axes[0], cmap="Greys", colorbar=False,
                          title=f"adaptor mask: {mask.sum()} cells")
    for ax, channel in zip(axes[1:], channels):
        viz.plot_grid_feature(C_fine[channel], grid, ax=ax, title=f"{title}: channel {channel}")
    plt.tight_layout()
    return channels


mask = (inputs.adaptor_index >= 0).reshape(grid.shape)
show_fine_channels(C_fine, mask, "C_fine")
assert np.all(C_fine[:, ~mask] == 0.0) and mask.sum() >= len(inputs.da_nodes)

# %% [markdown]
# ## 3. Reward, policy and visitation of the untrained model
#
# The reward head gives two 25 x 25 maps on 4 m cells: $\mathcal{R}(s)$, collected in every state
# a plan passes, and $\mathcal{R}_{goal}(s)$, the value of ending there (both $\le 0$, a
# `logsigmoid`). `soft_value_iteration` runs Alg. 1 (here its exact finite-horizon form,
# `time_dependent=True`, whose `policy[t]` is the decision rule of step `t`); `expected_svf` runs
# the forward pass: `svf[s]`, the expected number of moves out of `s`, and `goal_svf[s]`, the
# probability that a plan ends at `s`, i.e. Eq. 3's $\mathbb{E}[\mu]$. `sample_plans` draws plans
# from the policy. All start at the focal agent's cell.


# %%
def policy_maps(params, scenes, n_plans=30, seed=0):
    """Rewards, policy, expected visitation and sampled plans of stage 1 for a list of scenes."""
    batch = collate(scenes)
    with threadpool_limits(1):
        outputs, _ = stage1_forward(params, batch, stage1)
        vi = soft_value_iteration(outputs.reward, outputs.goal_reward, stage1.n_iters,
                                  time_dependent=stage1.time_dependent)
        start = batch.demo_cells[:, 0]
        svf, goal_svf = expected_svf(vi.policy, start, stage1.horizon)
        plans, lengths = sample_plans(vi.policy, start, stage1.horizon, n_plans, np.random.default_rng(seed))
    return dict(outputs=outputs, reward=outputs.reward, goal_reward=outputs.goal_reward,
                first_policy=vi.policy[0], svf=svf, goal_svf=goal_svf, plans=plans, lengths=lengths)


def show_policy_maps(maps, scene, b=0, label=""):
    """Row of four panels: reward, goal reward, policy of the first decision, visitation + plans."""
    fig, axes = plt.subplots(1, 4, figsize=(12, 3.4))
    viz.plot_reward(maps["reward"][b], coarse, ax=axes[0], title=f"{label}reward R")
    viz.plot_reward(maps["goal_reward"][b], coarse, ax=axes[1], goal=True, title=f"{label}goal reward")
    viz.plot_scene_inputs(scene, ax=axes[2], show_lanes=False)
    viz.plot_policy(maps["first_policy"][b], coarse, ax=axes[2], end_scale=6.0, title=f"{label}policy (step 0)")
    viz.plot_grid_feature(maps["svf"][b] + maps["goal_svf"][b], coarse, ax=axes[3], cmap="Blues",
                          title=f"{label}E[visits] + plans")
    viz.plot_plans(maps["plans"][b], maps["lengths"][b], coarse, ax=axes[3], jitter=0.3, alpha=0.4)
    axes[3].plot(*scene.focal_future[scene.focal_future_valid].T, color=viz.GROUND_TRUTH_COLOR, lw=2)
    plt.tight_layout()


before = policy_maps(params, [inputs])
show_policy_maps(before, inputs, label="untrained: ")
goal_svf_total = before["goal_svf"].sum()
print(f"E[number of moves] {before['svf'].sum():.2f}, goal_svf sums to {goal_svf_total:.6f}")
assert np.isclose(goal_svf_total, 1.0)

# %% [markdown]
# With random weights both maps stay within a few tenths of $\log \sigma(0) = -0.69$ (the
# `logsigmoid` of a near-zero logit), with some structure because road and zero (off-road) features
# give different outputs. The policy (arrows: the expected move of each cell's first decision;
# magenta dots: the probability to stop there) drifts a little in every direction, the expected
# visitation is a blob around the agent, and the plans (blue, black dot at the start) wander for the
# whole horizon of 25 states with no regard for the road; the ground truth (magenta) is one
# direction among many.
#
# ## 4. A short stage-1 training
#
# The loss is the mean MaxEnt NLL of the demonstrations, $-\log P(\tau_\mathcal{D})$ (Eq. 2), and
# `stage1_loss` returns its gradient for every parameter: `maxent_nll` supplies
# $\partial \mathrm{NLL} / \partial \mathcal{R} = \mathbb{E}[\mu] - \mu_\mathcal{D}$ (Eq. 3, sign for
# descent) and `stage1_backward` carries it back through the reward head, the adaptor (a
# scatter-add onto the DA nodes), the fusion and the three encoders. AdamW then updates the
# parameters in place. The batches come from `train.epoch_order` (a seeded permutation per epoch).
#
# `stage1_validation` reports the NLL and `goal_mass_within_1`: the share of the plan-end
# distribution (`goal_svf`) that lies within one coarse cell (a 3 x 3 block, 12 m x 12 m) of the
# demonstration's last cell. We evaluate both on the training scenes and on the held-out ones.

# %%
train_batches = [collate(train_inputs[i:i + BATCH]) for i in range(0, N_TRAIN, BATCH)]
held_out_batches = [collate(held_out_inputs)]
with threadpool_limits(1):
    val_before = {"train": stage1_validation(params, train_batches, stage1),
                  "held-out": stage1_validation(params, held_out_batches, stage1)}

optimizer = nn.AdamW(params, lr=LEARNING_RATE, weight_decay=1e-4)
losses, started = [], time.process_time()
with threadpool_limits(1):
    for step in range(N_STEPS):
        batch = collate([train_inputs[i] for i in epoch_order(N_TRAIN, step, BATCH, seed=1)])
        loss, grads, _ = stage1_loss(params, batch, stage1)
        optimizer.step(grads)                                  # updates params in place
        losses.append(loss)
seconds = time.process_time() - started
print(f"{N_STEPS} steps in {seconds:.0f} s CPU ({seconds / (N_STEPS * BATCH):.2f} s per scene)")

with threadpool_limits(1):
    val_after = {"train": stage1_validation(params, train_batches, stage1),
                 "held-out": stage1_validation(params, held_out_batches, stage1)}
print(f"{'':9s} {'NLL before':>11s} {'NLL after':>10s} {'goal mass before':>17s} {'after':>6s}")
for split in val_before:
    b, a = val_before[split], val_after[split]
    print(f"{split:9s} {b['nll']:11.2f} {a['nll']:10.2f} {b['goal_mass_within_1']:17.3f} "
          f"{a['goal_mass_within_1']:6.3f}   ({a['n_scenes']} scenes)")

fig, ax = plt.subplots(figsize=(6, 3))
ax.plot(losses, color=viz.PLAN_COLOR, lw=1, label="mini-batch NLL")
window = min(10, N_STEPS)
ax.plot(np.arange(window - 1, N_STEPS), np.convolve(losses, np.ones(window) / window, "valid"), color="k",
        label=f"mean of {window}")
ax.set_xlabel("step"), ax.set_ylabel("MaxEnt NLL (nats)"), ax.legend()
assert val_after["train"]["nll"] < 0.7 * val_before["train"]["nll"]
assert val_after["held-out"]["nll"] < val_before["held-out"]["nll"]

# %% [markdown]
# The NLL falls fast in the first steps: the untrained model spreads the plan distribution over
# thousands of long wandering plans, and the first thing it learns is that a 3-s future is a short
# plan along the road ahead (the expected number of moves printed below drops from the full horizon
# to a few). Afterwards the decrease is slower and noisy (batches of 2 scenes). The goal mass is the
# stricter measure: the plan has to end within 12 m x 12 m of the true end. It needs longer
# training than the NLL: the setting shown here (48 scenes, 240 steps) raises it on the training
# and on the held-out scenes; the short `GOIRL_FAST` run is too short for that (its numbers may
# even fall while the plans shrink), which is why only the NLL is asserted.
# `python -m goirl_ref train` runs the full schedule.
#
# ## 5. The showcase scene after training

# %%
after = policy_maps(params, [inputs])
show_policy_maps(after, inputs, label="trained: ")
show_fine_channels(after["outputs"].C_fine[0], mask, "trained C_fine")
print(f"E[number of moves] {before['svf'].sum():.2f} -> {after['svf'].sum():.2f}")

# %% [markdown]
# After training the maps read like the scene. The road *ahead* of the agent, and the arm it can
# turn into, has the highest reward; the road *behind* the agent has by far the lowest (darker than
# the off-road area): the untrained policy wandered backwards as often as forwards, the
# demonstrations never do, so Eq. 3's $\mathbb{E}[\mu] - \mu_\mathcal{D}$ pushed those cells down
# hardest. Off-road cells sit at an intermediate level: once the policy stopped going there the
# gradient there vanished. MaxEnt IRL shapes the reward only where the policy's visitation differs
# from the demonstrations. The goal reward is high where 3-s futures end (the road some 20-30 m
# ahead and the first metres of the turn). The policy now moves along the road ahead, most cells off
# the road stop at once (the magenta dots), and the plans are short and follow the lane. The trained
# $\mathcal{C}_{fine}$ channels separate the travel directions, the junction and the lane the agent
# is on. (The grid border lights up in some maps: the 3x3 convolutions pad with zeros.)
#
# ## 6. A barricade across the arm the focal agent turns into (paper Fig. 1)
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
fig, axes = plt.subplots(1, 2, figsize=(10, 5))
viz.plot_scenario(blocked_scenario, ax=axes[0], title="the scene with a barricade (world frame)")
focal_now = scenario.positions[scenario.focal_index, scenario.n_observed - 1]
axes[0].set_xlim(focal_now[0] - 50, focal_now[0] + 50), axes[0].set_ylim(focal_now[1] - 50, focal_now[1] + 50)
lost = mask & ~blocked_mask
viz.plot_grid_feature(np.where(lost, 1.0, np.nan), grid, ax=axes[1], cmap="Reds", vmin=0, vmax=1.2,
                      colorbar=False)                                 # NaN cells stay blank
viz.plot_scene_inputs(blocked_inputs, ax=axes[1], show_lanes=False,
                      title=f"fine cells that lose their DA feature: {lost.sum()}")
axes[1].fill(*local_barricade.T, facecolor="none", edgecolor=viz.BLOCKED_COLOR, lw=1.5)
plt.tight_layout()
assert lost.sum() > 0 and not (blocked_mask & ~mask).any()

# %% [markdown]
# The coarse cells "inside the barricade" are those whose centre lies in the polygon. On them we
# compare the scene with and without the barricade: the mean reward $\mathcal{R}$, the mean goal
# reward, and the probability that a plan ends inside (`goal_svf` summed over the cells), for the
# untrained weights (the same draw as before training) and the trained ones.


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


untrained = init_stage1(np.random.default_rng(0), stage1)
effect = {"untrained": barricade_effect(untrained, scenario, barricade),
          "trained": barricade_effect(params, scenario, barricade)}
print(f"{effect['trained'][1]['n_cells']} coarse cells inside the barricade;  values: open -> blocked")
for name, (_, n) in effect.items():
    print(f"{name:10s} R {n['reward'][0]:6.2f} -> {n['reward'][1]:6.2f} | R_goal {n['goal_reward'][0]:6.2f} -> "
          f"{n['goal_reward'][1]:6.2f} | P(plan ends inside) {n['end_inside'][0]:.3f} -> {n['end_inside'][1]:.3f}")
drop = {name: n["reward_drop"] for name, (_, n) in effect.items()}
print(f"reward drop inside the barricade: untrained {drop['untrained']:.2f}, trained {drop['trained']:.2f}")
end_inside = effect["trained"][1]["end_inside"]
assert drop["trained"] > 0.1 and drop["trained"] > drop["untrained"] + 0.05
assert end_inside[1] < 0.9 * end_inside[0]

# %%
trained = effect["trained"][0]
fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
viz.plot_grid_feature(trained["reward"][1] - trained["reward"][0], coarse, ax=axes[0], cmap="RdBu",
                      vmin=-1.0, vmax=1.0, title="trained: R(blocked) - R(open)")
axes[0].fill(*local_barricade.T, facecolor="none", edgecolor="k", lw=1.5)
viz.plot_reward(trained["reward"][1], coarse, ax=axes[1], title="trained: R, blocked scene")
axes[1].fill(*local_barricade.T, facecolor="none", edgecolor=viz.BLOCKED_COLOR, lw=1.5)
viz.plot_grid_feature(trained["svf"][1] + trained["goal_svf"][1], coarse, ax=axes[2], cmap="Blues",
                      title="trained: E[visits] + plans, blocked")
viz.plot_plans(trained["plans"][1], trained["lengths"][1], coarse, ax=axes[2], jitter=0.3, alpha=0.4)
axes[2].fill(*local_barricade.T, facecolor="none", edgecolor=viz.BLOCKED_COLOR, lw=1.5)
plt.tight_layout()

# %% [markdown]
# Left: the change the barricade causes (red = lower). It is confined to the barricade and its
# immediate neighbours: the two strided 3x3 convolutions of the reward head see about 7 m around a
# coarse cell, so a few cells next to the barricade change too, some of them upwards. Middle: the
# reward of the blocked scene; right: its expected visitation and sampled plans.
#
# Why the reward falls: the barricade lies on the demonstrated path, on road the trained head
# finds attractive (the road ahead, in the direction of travel, next to the focal's fused track).
# The adaptor now writes zeros there, which is what an off-road cell looks like, and the trained
# head gives those the lower, off-road reward. The untrained head already reacts a little (zeros
# are a different input than road features); the trained one clearly more. Fewer plans end inside
# the barricade; in the longer training shown here the goal reward inside also falls sharply (in the
# short `GOIRL_FAST` run the goal reward has not learned much yet).
#
# Is the showcase typical? The same numbers for the other held-out scenes whose focal agent turns
# and has a junction arm to block (trained weights):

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
# The effect is learned, not built in: nothing in the method forces the reward of zero features
# below that of the road they replace. It shows here because the barricade covers the road a
# driver would take, and demonstrations only ever drive over cells with DA features. Plans can
# still end inside the barricade, so the reward alone does not rule it out; in the paper the
# drivable-area experiment (Fig. 5, App. C.1) judges the final trajectories, which stage 2
# decodes from these plans (tutorial 04), with `barricade.mass_entering` as the measure.
#
# **Summary.** Stage 1 is an encoder whose output is a reward map: agents, lanes and the drivable
# area are read as graphs, the adaptor puts the DA features on a grid (zeros off the road), and the
# reward head + MaxEnt IRL turn them into a policy whose gradient is the visitation difference of
# Eq. 3. Because the reward is computed from the drivable area of the scene at hand, a barricade
# changes it without retraining.
