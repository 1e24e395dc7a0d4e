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
# # 05 · The full pipeline, one step at a time
#
# This notebook runs GoIRL end to end on synthetic intersections, calling the library's functions
# one step at a time. The steps follow the paper's overview figure (Fig. 2) from left to right:
#
# | step | paper | goirl-ref |
# |---|---|---|
# | 1. scenes: context $\mathcal{C} = \{\mathcal{X}, \mathcal{O}, \mathcal{M}\}$ and future $\mathcal{Y}$ | Sec. 3.1 | `scene.synthetic.make_scenarios` |
# | 2. agent-centric frame, lane graph, drivable-area lattice, grids | Sec. 3.3, Sec. 4.1, App. A.1 | `scene.preprocess.preprocess`, `experiments.prepare` |
# | 3. stage 1: encoder + feature adaptor + reward head, trained by MaxEnt IRL | Sec. 3.3, 3.4, 3.6 | `model.stage1_loss`, `experiments.train_stage1` |
# | 4. the MaxEnt policy and $L$ sampled plans | Sec. 3.4 (Alg. 1), Sec. 3.5 | `model.stage1_outputs`, `model.sample_from_policy` |
# | 5. stage 2: the hierarchical decoder on the frozen stage 1 | Sec. 3.5, 3.6 | `experiments.train_stage2` |
# | 6. $K$ predictions with probabilities | Sec. 3.5 | `model.predict_from_stage1`, `viz.plot_predictions` |
# | 7. metrics on held-out scenes vs constant velocity | Sec. 4.1 | `metrics.forecasting_metrics`, `baselines` |
#
# Equations are cited by name and by their number in the paper: the plan probability Eq. (2), the
# MaxEnt gradient Eq. (3), the policy Eq. (4), the state embedding Eq. (5), the control-point GRU
# decoder Eq. (6)-(7), the Bézier curve Eq. (8)-(9), the refined trajectory Eq. (10), the fused
# probability Eq. (11) and the stage-2 loss Eq. (12).
#
# Everything is small: a few dozen scenes and a few dozen optimizer steps (the paper trains on
# 206k scenes on eight GPUs). The point is to see each piece work and to check its invariants;
# notebook 06 runs the scaled-down dataset experiment.

# %%
# %matplotlib inline
import json
import os
import tempfile
import time
import warnings
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display
from matplotlib.collections import LineCollection
from threadpoolctl import threadpool_limits

warnings.filterwarnings("ignore", message="IProgress not found")   # tqdm without ipywidgets
from goirl_ref import experiments as ex
from goirl_ref import model, viz
from goirl_ref.baselines import constant_velocity, constant_velocity_multimodal
from goirl_ref.encoder.stage1 import collate
from goirl_ref.irl import END, MOVES, demo_visitation, expected_svf, maxent_nll, soft_value_iteration
from goirl_ref.metrics import forecasting_metrics, metric_table, mode_spread, summarize
from goirl_ref.model import stage1_loss, stage1_validation
from goirl_ref.scene import synthetic
from goirl_ref.scene.preprocess import preprocess

FAST = os.environ.get("GOIRL_FAST") == "1"
plt.rcParams["figure.dpi"] = 72          # keeps the committed notebook small
N_TRAIN, N_VAL, N_TEST = (20, 8, 8) if FAST else (64, 16, 32)
STAGE1_STEPS, STAGE2_STEPS = (16, 40) if FAST else (30, 150)
BATCH = 2 if FAST else 4                                  # scenes per stage-1 step
RUN_DIR = Path(tempfile.mkdtemp(prefix="goirl_05_"))      # checkpoints and logs of this notebook
config = model.GoIRLConfig.named("small")
rng = np.random.default_rng(5)
t_start = time.process_time()
print(f"FAST={FAST}: {N_TRAIN} train / {N_VAL} val / {N_TEST} test scenes, "
      f"{STAGE1_STEPS} stage-1 and {STAGE2_STEPS} stage-2 steps; run folder {RUN_DIR}")

# %% [markdown]
# ## 1. Scenes (Sec. 3.1)
#
# A scene holds the target agent's 2 s history $\mathcal{X}$ (20 steps at 10 Hz), the other agents'
# histories $\mathcal{O}$, the map $\mathcal{M}$ (lane segments and drivable-area polygons) and the
# 3 s ground-truth future $\mathcal{Y}$ (30 steps) we want to predict. `make_scenarios` draws random
# layouts (straight roads, T-junctions, crossings, curves, merges, Y-splits) and drives traffic on
# them; each scene is centred on one focal vehicle. Orange-red: the focal history, magenta: its
# ground truth, blue-grey: the other agents.

# %%
with threadpool_limits(1):
    scenarios = synthetic.make_scenarios(rng, int(1.1 * (N_TRAIN + N_VAL + N_TEST)) + 4)
layouts = [s.city.split(":")[1] for s in scenarios]
print(f"{len(scenarios)} scenes; layouts:", {name: layouts.count(name) for name in synthetic.LAYOUTS})

examples = [next(s for s in scenarios if s.city.endswith(name)) for name in ("crossing", "t_junction", "merge")]
fig, axes = plt.subplots(1, 3, figsize=(12, 4))
for ax, scenario in zip(axes, examples):
    viz.plot_scenario(scenario, ax=ax, title=f"{scenario.city.split(':')[1]}: {scenario.n_agents} agents")
    centre = scenario.positions[scenario.focal_index, scenario.n_observed - 1]
    ax.set_xlim(centre[0] - 50, centre[0] + 50), ax.set_ylim(centre[1] - 50, centre[1] + 50)
plt.tight_layout()
assert all(s.n_observed == 20 and s.n_steps == 50 for s in scenarios)

# %% [markdown]
# ## 2. Preprocessing (Sec. 3.3, Sec. 4.1, App. A.1)
#
# `preprocess` moves everything into the target-centric frame (origin at the focal agent's present
# position, +x along its heading, Sec. 4.1) and builds the inputs of the graph-oriented encoder: the
# agents' per-step displacements, the lane graph with its dilated predecessor / successor matrices,
# the drivable-area (DA) lattice with 8-neighbour edges, the fine 100 x 100 grid (1 m cells) with the
# feature adaptor's nearest-DA-node index, the coarse 25 x 25 MDP grid (4 m cells), and the
# demonstration: the ground-truth future quantized into coarse cells (Sec. 3.4), padded to the
# horizon $\mathcal{H} = 25$. Notebook 02 shows each of these in detail.
#
# `experiments.prepare` runs it over a list and keeps the scenes whose focal future is observed for
# all 30 steps (the metrics need the full ground truth).

# %%
inputs = preprocess(scenarios[0], config.preprocess)
for name in ("agent_features", "agent_history", "focal_future", "lane_nodes", "da_nodes", "da_edges",
             "adaptor_index", "demo_cells"):
    print(f"{name:15s} {getattr(inputs, name).shape}")
print("fine grid", inputs.fine_grid.shape, "| coarse grid", inputs.coarse_grid.shape,
      "| demo length", inputs.demo_length)

with threadpool_limits(1):
    scenes, kept, skipped = ex.prepare(scenarios, config)
train = scenes[:N_TRAIN]
val = scenes[N_TRAIN:N_TRAIN + N_VAL]
test = scenes[N_TRAIN + N_VAL:N_TRAIN + N_VAL + N_TEST]
print(f"kept {len(scenes)} of {len(scenarios)} scenes (skipped: {skipped}) -> "
      f"{len(train)} train, {len(val)} val, {len(test)} test")
assert len(test) == N_TEST
assert inputs.fine_grid.shape == (100, 100) and inputs.coarse_grid.shape == (25, 25)
assert inputs.demo_cells.shape == (config.stage1.horizon, 2)
assert inputs.adaptor_index.shape == (100 * 100,)

# %% [markdown]
# ## 3. Stage 1: context encoder and reward, trained by MaxEnt IRL (Sec. 3.3, 3.4, 3.6)
#
# ### 3.1 One step by hand
#
# `stage1_loss` runs the whole first stage on a mini-batch (`collate` concatenates the scenes'
# graphs): the agent 1-D CNN + FPN, LaneConv on the lane graph, PointDA on the DA lattice, the
# fusion modules, the **feature adaptor** (fused DA features copied to their fine grid cells,
# zeros where undrivable: $\mathcal{C}_{fine}$), strided convolutions down to $\mathcal{C}_{coarse}$
# and a 1x1 convolution to the reward maps $\mathcal{R}$ and $\mathcal{R}_{goal}$ (the learned
# terminal-state reward; the paper notes the goal set is unknown and inferred by the network).
#
# The loss is the demonstrations' negative log-likelihood under the MaxEnt plan distribution
# $P(\tau) = \exp(\mathcal{R}(\tau)) / Z$ (Eq. (2)). Its gradient with respect to the reward map is
# the MaxEnt gradient (Eq. (3)): expected state visitation minus the demonstration's,
# $\partial \mathcal{L} / \partial \mathcal{R} = \mathbb{E}[\mu] - \mu_\mathcal{D}$; backpropagation
# carries it from there through every layer. Below we rebuild that gradient from its two parts:
# the value iteration's policy, its expected visitation (`expected_svf`) and the demonstration's
# visitation (`demo_visitation`).

# %%
params1_init, params2_init = model.init_goirl(np.random.default_rng([0, 1]), config)
batch = collate(train[:4])
with threadpool_limits(1):
    loss, grads, outputs = stage1_loss(params1_init, batch, config.stage1)
for name in ("C_A", "target_feature", "C_fine", "C_coarse", "reward", "goal_reward"):
    print(f"{name:15s} {getattr(outputs, name).shape}")
print(f"MaxEnt NLL of the 4 demonstrations at initialisation: {loss:.2f} nats per scene")

s1 = config.stage1
nll, d_reward, d_goal = maxent_nll(outputs.reward, outputs.goal_reward, batch.demo_cells,
                                   batch.demo_lengths, s1.n_iters, s1.horizon, time_dependent=s1.time_dependent)
vi = soft_value_iteration(outputs.reward, outputs.goal_reward, s1.n_iters, time_dependent=s1.time_dependent)
svf, goal_svf = expected_svf(vi.policy, batch.demo_cells[:, 0], s1.horizon)          # E[mu]
mu_demo, mu_demo_goal = demo_visitation(batch.demo_cells, batch.demo_lengths, (25, 25))   # mu_D
assert np.allclose(svf - mu_demo, d_reward) and np.allclose(goal_svf - mu_demo_goal, d_goal)
assert np.isclose(nll.mean(), loss)
assert set(grads) == set(params1_init)
assert np.all(outputs.reward <= 0) and np.all(outputs.goal_reward <= 0)   # logsigmoid head
np.testing.assert_allclose(d_goal.sum(axis=(1, 2)), 0.0, atol=1e-9)   # one plan end, expected and observed
print("expected moves per plan E[sum mu]:", svf.sum(axis=(1, 2)).round(2),
      "| demonstration moves:", mu_demo.sum(axis=(1, 2)))

# %% [markdown]
# The small configuration uses the exact finite-horizon (time-dependent) value iteration, for which
# $\mathbb{E}[\mu] - \mu_\mathcal{D}$ is the exact gradient of the NLL; the paper's Alg. 1 (a
# stationary policy, `time_dependent=False`) makes it an approximation (notebook 01 measures by how
# much). The rewards end in a log-sigmoid, so they are $\le 0$ and value iteration stays finite.
#
# ### 3.2 Training
#
# `experiments.train_stage1` repeats that step with AdamW on shuffled mini-batches (4 scenes; 2 in
# the small FAST setting), writes a
# resumable checkpoint and a log into the run folder, scores the validation NLL every few steps
# and returns the best parameters ("picked by validation"). The learning rate 3e-3, higher than the
# command line's default (`RunSettings().lr`, meant for runs of hundreds of steps), trains faster in
# this handful of steps.

# %%
settings1 = ex.RunSettings(stage1_steps=STAGE1_STEPS, batch_size=BATCH, lr=3e-3, validate_every=STAGE1_STEPS // 2,
                           n_val=N_VAL)
val_batches = [collate(val[i:i + 8]) for i in range(0, len(val), 8)]
t0 = time.process_time()
with threadpool_limits(1):
    val_init = stage1_validation(params1_init, val_batches, config.stage1)
    params1 = ex.train_stage1(train, val, config, RUN_DIR, settings1, progress=False)
print(f"stage 1: {STAGE1_STEPS} steps in {time.process_time() - t0:.0f} s CPU")
log1 = json.loads((RUN_DIR / "stage1" / "log.json").read_text())
losses1 = np.array(log1["losses"])
val_steps = [0] + [v["step"] for v in log1["validation"]]
val_nll = [val_init["nll"]] + [v["nll"] for v in log1["validation"]]
val_goal = [val_init["goal_mass_within_1"]] + [v["goal_mass_within_1"] for v in log1["validation"]]

fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
axes[0].plot(np.arange(1, len(losses1) + 1), losses1, label="training batch NLL")
axes[0].plot(val_steps, val_nll, "o-", label="validation NLL")
axes[0].set_xlabel("step"), axes[0].set_ylabel("nats per scene"), axes[0].legend()
axes[1].plot(val_steps, val_goal, "o-")
axes[1].set_xlabel("step"), axes[1].set_ylabel("plan-end mass within 1 cell of the true end")
plt.tight_layout()
print("validation NLL:", np.round(val_nll, 2), "| goal mass within one cell:", np.round(val_goal, 3))
first, last = losses1[:5].mean(), losses1[-5:].mean()
print(f"training NLL, mean of the first 5 steps {first:.1f} -> last 5 steps {last:.1f}")
assert last < 0.7 * first
assert min(val_nll) < 0.7 * val_nll[0]

# %% [markdown]
# The NLL counts nats per demonstration plan: at initialisation the reward is nearly flat, so the
# policy spreads its mass over many plans; after training it concentrates on the few plans that
# look like driving. The right panel is a noisier view of the same thing (a handful of validation
# scenes): the share of the plan-end distribution within one coarse cell (4 m) of the
# demonstration's last cell. Both are far from what a well-trained model reaches; the asserts only
# check that the NLL fell clearly (by more than 30 %).
#
# ## 4. The MaxEnt policy and sampled plans (Sec. 3.4, Alg. 1, Eq. (4))
#
# `model.stage1_outputs` runs the trained stage 1 (forward only) and returns what stage 2 reads:
# $\mathcal{C}_{fine}$, $\mathcal{C}_{coarse}$, $\mathcal{R}$, $\mathcal{R}_{goal}$, the target agent's
# fused feature, its start cell and history. `model.sample_from_policy` runs soft value iteration
# on the rewards, giving $\pi(a|s) = \exp(Q(s,a) - V(s))$ (Eq. (4)) over the nine actions (8 moves
# and END), and samples $L$ plans from the agent's cell: the paper's "MCMC" sampling (Sec. 3.5).
# The time-dependent policy has one slice per decision, shape (T, B, 9, H, W).
#
# This is where the problem formulation of Sec. 3.1 becomes concrete. Eq. (1) writes the prediction
# as a mixture over plans, $P(\hat{\mathcal{Y}}|\mathcal{C}) = \sum_{\hat\tau} P(\hat{\mathcal{Y}}|\hat\tau,
# \mathcal{C}) P(\hat\tau|\mathcal{C})$: the policy gives $P(\hat\tau|\mathcal{C})$, stage 2 will give
# $P(\hat{\mathcal{Y}}|\hat\tau, \mathcal{C})$, and sampling $L$ plans replaces the sum by a Monte Carlo
# average.

# %%
show = test[:3]
with threadpool_limits(1):
    s1out = model.stage1_outputs(params1, show, config)
    vi, plan_cells, plan_lengths = model.sample_from_policy(s1out, config, np.random.default_rng(0), n_plans=600)
policy = vi.policy
print("reward", s1out["reward"].shape, "| policy", policy.shape, "| plans", plan_cells.shape,
      "| plan lengths", plan_lengths.shape)
np.testing.assert_allclose(policy.sum(axis=2), 1.0, atol=1e-12)         # a distribution over 9 actions
assert np.all(policy >= 0)
up = np.flatnonzero(MOVES[:, 0] == -1)                                    # moves to row - 1
assert np.all(policy[:, :, up, 0, :] == 0)                                # leave the grid: exactly 0
assert policy.shape == (s1.horizon, 3, 9, 25, 25) and plan_cells.shape == (3, 600, s1.horizon, 2)
assert np.all((plan_lengths >= 1) & (plan_lengths <= s1.horizon))
assert np.array_equal(plan_cells[:, :, 0], np.repeat(s1out["start"][:, None], 600, axis=1))   # start at the agent

b = 0
coarse = show[b].coarse_grid
fig, axes = plt.subplots(1, 3, figsize=(12, 4))
viz.plot_reward(s1out["reward"][b], coarse, ax=axes[0], title="reward R")
viz.plot_reward(s1out["goal_reward"][b], coarse, ax=axes[1], goal=True, title="goal reward R_goal")
viz.plot_policy(policy[0, b], coarse, ax=axes[2], end_scale=8.0, title="policy (first decision): moves, END dots")
for ax in axes:
    ax.plot(*show[b].focal_future.T, color=viz.GROUND_TRUTH_COLOR, lw=1.5)
plt.tight_layout()

# %% [markdown]
# Left: the reward map on the 25 x 25 grid (brighter = higher); the drivable road stands out from
# the undrivable cells. Middle: the goal reward, where plans are rewarded for stopping. Right: the
# policy at the first decision as the expected move per cell (arrows) and the END probability
# (dot area). Magenta: the ground truth, which the model was never shown for this test scene. Below,
# 150 of the 600 sampled plans per scene through the cell centres (slightly jittered so overlapping
# plans show; dots mark where plans end), over the scene's DA lattice and lane graph. After a few
# dozen stage-1 steps the plans still scatter in many directions: the policy has learnt where the
# road is, less where this driver is going.

# %%
fig, axes = plt.subplots(1, 3, figsize=(12, 4))
for b, ax in enumerate(axes):
    viz.plot_scene_inputs(show[b], ax=ax, show_agents=False, title=f"{show[b].scenario_id[4:]}")
    viz.plot_plans(plan_cells[b, :150], plan_lengths[b, :150], show[b].coarse_grid, ax=ax, alpha=0.15,
                   jitter=0.4, rng=np.random.default_rng(b))
    ax.plot(*show[b].agent_history[0].T, color=viz.HISTORY_COLOR, lw=2)
    ax.plot(*show[b].focal_future.T, color=viz.GROUND_TRUTH_COLOR, lw=2)
    ax.set_xlim(-30, 50), ax.set_ylim(-40, 40)
plt.tight_layout()
ends = plan_cells[np.arange(3)[:, None], np.arange(600)[None], plan_lengths - 1]        # 3,600,2
print("distinct plan end cells per scene:", [len(np.unique(e, axis=0)) for e in ends],
      "| mean plan length:", plan_lengths.mean(axis=1).round(1))

# %% [markdown]
# ## 5. Stage 2: the hierarchical decoder (Sec. 3.5, 3.6)
#
# Stage 2 freezes stage 1 (no gradient reaches the encoder maps or the reward), so its outputs are
# computed once per scene (`experiments.Stage1Memo`); only the agent-side fusion (L2A, A2A), which
# lies solely on the path to the decoder's agent feature, is trained on with the decoder
# (`Stage2Config.train_agent_fusion`, a miniature default). Per training step and scene the decoder gets $L = 32$ fresh
# plans and, for each, embeds every state from $\mathcal{C}_{coarse}$, $\mathcal{R}$ and its
# location (Eq. (5)), runs a BiGRU over the plan, and a GRU with soft attention emits $n + 1 = 6$
# Bézier control points (Eq. (6)-(7)) that become a 30-step proposal (Eq. (8)-(9)).
# K-means groups the $L$ proposals into $K = 6$ modes; $\mathcal{P}_{mcmc}$ is each cluster's share.
# The refinement reads $\mathcal{C}_{fine}$ along each mode's complete trajectory and adds offsets
# (Eq. (10)) and a classification probability $\mathcal{P}_{cls}$, fused with $\mathcal{P}_{mcmc}$
# (Eq. (11)). The loss (Sec. 3.6, Eq. (12)) is
# $\mathcal{L} = \mathcal{L}_{reg}^P + \alpha \mathcal{L}_{reg}^T + \beta \mathcal{L}_{reg}^G + \gamma \mathcal{L}_{cls}$,
# $\alpha = \beta = 1$, $\gamma = 3$: Huber losses of the winning proposal, trajectory and goal point
# (winner-takes-all) and a hinge loss on $\mathcal{P}_{cls}$. The model kept is the one with the
# best validation brier-minFDE$_6$. Stage 2 is cheap per step, and a learning rate of 1e-2 works
# at these step counts.

# %%
settings2 = ex.RunSettings(stage2_steps=STAGE2_STEPS, lr=1e-2, validate_every=STAGE2_STEPS // 4, n_val=N_VAL)
t0 = time.process_time()
with threadpool_limits(1):
    cache = ex.Stage1Memo(params1, train, config).fill()
    val_cache = ex.Stage1Memo(params1, val, config)
    params2 = ex.train_stage2(params1, train, val, config, RUN_DIR, settings2, "full", cache, val_cache,
                              progress=False)
print(f"stage 2: {STAGE2_STEPS} steps in {time.process_time() - t0:.0f} s CPU")
log2 = json.loads((RUN_DIR / "stage2_full" / "log.json").read_text())
losses2 = np.array(log2["losses"])
fig, ax = plt.subplots(figsize=(6, 3.5))
ax.plot(np.arange(1, len(losses2) + 1), losses2, label="training loss")
ax.plot([v["step"] for v in log2["validation"]], [v["brier_min_fde6"] for v in log2["validation"]], "o-",
        label="validation brier-minFDE6 (m)")
ax.set_xlabel("step"), ax.legend()
first, last = losses2[:5].mean(), losses2[-5:].mean()
print(f"stage-2 loss, mean of the first 5 steps {first:.1f} -> last 5 steps {last:.1f}")
print("validation brier-minFDE6:", [(v["step"], round(v["brier_min_fde6"], 2)) for v in log2["validation"]])
assert last < 0.95 * first            # measured: ~0.79 (default), ~0.85 (FAST)

# %% [markdown]
# ## 6. Predictions (Sec. 3.5)
#
# `model.predict_from_stage1` does the same at test time with the paper's $L = 600$ plans. Its
# extras hold every intermediate: the proposals $\hat{\bar{\mathcal{Y}}}$ of all plans, the K-means
# assignments, the cluster means, $\mathcal{P}_{mcmc}$, the offsets $\Delta\hat{\mathcal{Y}}$ and
# $\mathcal{P}_{cls}$. We check Eq. (10) and Eq. (11) and the cluster shares against them.

# %%
grids = (test[0].coarse_grid, test[0].fine_grid)
with threadpool_limits(1):
    s1_show = ex.Stage1Memo(params1, show, config).all()
    pred, p, extras = model.predict_from_stage1(params2, s1_show, grids, config, np.random.default_rng(1))
out2 = extras["stage2"]
K, L = config.stage2.n_modes, config.stage2.n_plans_eval
print("proposals", out2.proposals.shape, "| modes", out2.modes.shape, "| trajectories", pred.shape,
      "| p", p.shape)
assert pred.shape == (3, K, 30, 2) and p.shape == (3, K) and out2.proposals.shape == (3, L, 30, 2)
assert np.allclose(pred, out2.modes + out2.offsets)                                   # Eq. (10)
fused = out2.p_cls * out2.p_mcmc
assert np.allclose(p, fused / fused.sum(axis=1, keepdims=True))                       # Eq. (11)
share = np.stack([np.bincount(a, minlength=K) / L for a in out2.assignments])
assert np.allclose(out2.p_mcmc, share)                                                # P_mcmc = cluster share
np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-12)
assert np.all(p >= 0) and np.all(np.isfinite(pred))
print("P_mcmc:", out2.p_mcmc[0].round(3), "\nP_cls: ", out2.p_cls[0].round(3), "\nP:     ", p[0].round(3))

fig, ax = plt.subplots(figsize=(9, 5.5))
viz.plot_prediction_scene(show[0], pred[0], p[0], ax=ax, ground_truth=show[0].focal_future,
                          method="every 5th proposal (grey), K = 6 refined modes (green)")
ax.add_collection(LineCollection(out2.proposals[0, ::5], colors="#4D4D4D", linewidths=0.5, alpha=0.3, zorder=4))
corners = np.concatenate([pred[0, :, -1], show[0].focal_future[-1:], np.zeros((1, 2))])
ax.set_xlim(corners[:, 0].min() - 8, corners[:, 0].max() + 8)
ax.set_ylim(corners[:, 1].min() - 8, corners[:, 1].max() + 8)

fig, axes = plt.subplots(1, 3, figsize=(13.5, 5.2))
for b, ax in enumerate(axes):
    viz.plot_prediction_scene(show[b], pred[b], p[b], ax=ax, ground_truth=show[b].focal_future, method="GoIRL",
                              view=viz.fit_view(show[b].agent_history[0], show[b].focal_future, pred[b]))
plt.tight_layout()

# %% [markdown]
# The Argoverse look: drivable area grey, lane centerlines with arrows in the direction of travel,
# focal history orange-red, ground truth magenta, the $K = 6$ predictions green, darker and thicker the
# higher their fused probability $\mathcal{P}$ (the legend lists the modes by $\mathcal{P}$; the title
# names the layout and the manoeuvre of the ground truth). The thin grey lines are every fifth of the 600 Bézier
# proposals the plans produced before clustering and refinement. At this training size the modes
# mostly differ in speed along the current lane; turns (like the left turn in the middle panel) are
# rarely among them.
#
# ## 7. Metrics on the held-out scenes (Sec. 4.1)
#
# The test scenes were used neither for training nor for model picking. Metrics follow the Argoverse 1
# definitions (`goirl_ref.metrics`): the best of the top-$K$ modes is the one with the smallest final
# displacement; minADE$_K$ is that mode's average displacement, MR$_K$ the share of scenes where it
# misses the true endpoint by more than 2 m, and brier-minFDE$_K$ adds $(1 - p_{best})^2$. The
# baselines extrapolate the last observed velocity: once (K = 1), or six times with varied speed and
# yaw rate (K = 6). For scale we also score the decoder with its initial (untrained) parameters on
# the trained stage 1.

# %%
gt, _ = model.focal_future(test, config.stage2.t_f)
history = model.focal_history(test)
history_valid = np.stack([s.agent_history_valid[0] for s in test])
t0 = time.process_time()
with threadpool_limits(1):
    test_cache = ex.Stage1Memo(params1, test, config)
    pred_goirl, prob_goirl = ex.goirl_predict_all(params2, test_cache, test, config, seed=0)
    pred_init, prob_init = ex.goirl_predict_all(params2_init, test_cache, test, config, seed=0)
print(f"predicted {len(test)} test scenes twice in {time.process_time() - t0:.0f} s CPU")
methods = {
    "GoIRL": (pred_goirl, prob_goirl),
    "GoIRL, decoder untrained": (pred_init, prob_init),
    "constant velocity (K=6: speed x yaw rate)": constant_velocity_multimodal(history, 30, valid=history_valid),
    "constant velocity (K=1)": constant_velocity(history, 30, valid=history_valid),
}
rows = {name: {"k6": summarize(forecasting_metrics(pr, pb, gt, k=6)),
               "k1": summarize(forecasting_metrics(pr, pb, gt, k=1))} for name, (pr, pb) in methods.items()}
display(Markdown(metric_table(rows)))
np.testing.assert_allclose(prob_goirl.sum(axis=1), 1.0, atol=1e-12)
assert pred_goirl.shape == (N_TEST, K, 30, 2)

# %% [markdown]
# What the table says, in the run rendered here (default settings; the small FAST setting gives
# the same picture with larger errors):
#
# * **Training helps, but less than it used to**: the trained decoder's minFDE$_6$ is below the
#   untrained one's, and the untrained decoder is no longer useless: anchored to its plans
#   (`Stage2Config.plan_anchor`, section 8) it already drives every sampled plan from the agent to
#   the plan's last cell at constant speed.
# * **The best of six is much better than the most probable mode** (minFDE$_6$ vs minFDE$_1$): the
#   fused probabilities are still flat (a Brier score near 0.6), so the most probable mode is often
#   not the closest one.
# * **GoIRL does not beat constant velocity here.** With a few dozen training scenes and tens of
#   steps, the six-mode constant-velocity baseline, which gets the physics of a 3-s extrapolation for
#   free, has the lower minFDE$_6$ and brier-minFDE$_6$, and single-mode constant velocity beats
#   GoIRL's most probable mode. (GoIRL's best of six beats the *single* constant-velocity guess, but
#   that compares six guesses with one.) The paper's gains come from 206k training scenes; notebook
#   06 runs the scaled-down dataset experiment, where the comparison means more.
#
# The asserts check the relations that held with a margin in both the FAST and the default setting:
# trained vs untrained decoder (minFDE$_6$ ratio ~0.8 default, ~0.7 FAST), and (honestly) six-mode constant velocity ahead of GoIRL at this
# size. If a better library makes the last one fail, the text above needs updating too.

# %%
g6, g1 = rows["GoIRL"]["k6"], rows["GoIRL"]["k1"]
u6 = rows["GoIRL, decoder untrained"]["k6"]
cv6 = rows["constant velocity (K=6: speed x yaw rate)"]["k6"]
cv1 = rows["constant velocity (K=1)"]["k6"]
print(f"minFDE6: GoIRL {g6['min_fde']:.2f} m, untrained decoder {u6['min_fde']:.2f} m, "
      f"CV K=6 {cv6['min_fde']:.2f} m; GoIRL minFDE1 {g1['min_fde']:.2f} m, CV K=1 {cv1['min_fde']:.2f} m")
assert g6["min_fde"] < 0.9 * u6["min_fde"]                  # measured: ~0.81 (default), ~0.68 (FAST)
assert cv6["min_fde"] < 0.85 * g6["min_fde"]                # measured: ~0.45 (default), ~0.52 (FAST)
for r in rows.values():
    assert all(np.isfinite(v) for v in r["k6"].values())

# %% [markdown]
# ## 8. Does the decoder follow its plans?
#
# GoIRL's premise (Eq. (1)) is that the trajectory comes *from* the plan: $P(\hat{\mathcal{Y}}|\hat\tau,
# \mathcal{C})$. A direct test: hand the decoder the **demonstration plan** (the ground truth quantized
# into coarse cells, a plan known to be right) as all of its plans and measure the final displacement
# of what it decodes (`model.demonstration_fde`; `demo_fde_proposal` before refinement, `demo_fde`
# after). The demonstration's last cell centre itself (`demo_plan_end`) is where a perfectly
# plan-following decoder would end, within half a cell diagonal of the truth. We measure it on the
# test scenes before stage 2 (a fresh decoder, `model.init_stage2_for`, the initialisation
# `train_stage2` starts from) and after, for the default decoder and for the paper's decoder
# (`GoIRLConfig.with_ablation("paper")`: no plan anchors, random-initialised refinement, the
# cluster-mean $\mathcal{L}^P$, no demonstration term), trained the same way.

# %%
t0 = time.process_time()
test_rows = test_cache.all()
variants = {"default": config, "paper switches": config.with_ablation("paper")}
faithfulness = {}
with threadpool_limits(1):
    params2_paper = ex.train_stage2(params1, train, val, config, RUN_DIR, settings2, "paper", cache, val_cache,
                                    progress=False)
    for name, cfg in variants.items():
        fresh = model.init_stage2_for(np.random.default_rng([settings2.seed, 2]), cfg, params1)
        trained = params2 if name == "default" else params2_paper
        faithfulness[name] = {when: model.demonstration_fde(weights, test_rows, gt, grids, cfg)
                              for when, weights in (("before", fresh), ("after", trained))}
print(f"paper decoder trained and both decoders scored in {time.process_time() - t0:.0f} s CPU")
print(f"demonstration plan decoded on the {N_TEST} test scenes, mean FDE (m); its last cell centre is "
      f"{faithfulness['default']['before']['demo_plan_end']:.2f} m from the true end")
print(f"{'decoder':15s} {'stage 2':8s} {'proposal':>9s} {'refined':>8s}")
for name, by_when in faithfulness.items():
    for when, m in by_when.items():
        print(f"{name:15s} {when:8s} {m['demo_fde_proposal']:9.2f} {m['demo_fde']:8.2f}")
default, paper = faithfulness["default"], faithfulness["paper switches"]
plan_end = default["before"]["demo_plan_end"]
assert np.isclose(default["before"]["demo_fde_proposal"], plan_end, atol=1e-9)     # untrained, anchored: on the plan
assert default["after"]["demo_fde_proposal"] < 1.5 * plan_end       # measured: ~1.07 x (default), ~1.02 x (FAST)
assert paper["after"]["demo_fde_proposal"] < 0.7 * paper["before"]["demo_fde_proposal"]   # ~0.45, ~0.40
assert default["after"]["demo_fde_proposal"] < 0.5 * paper["after"]["demo_fde_proposal"]  # ~0.14, ~0.20
assert default["after"]["demo_fde"] < 3.0 * plan_end                # the refined one: 1.30 x (full), 2.56 x (FAST)
assert all(np.isfinite(v) for by_when in faithfulness.values() for m in by_when.values() for v in m.values())

# %% [markdown]
# What the table says (both settings show the same pattern):
#
# * **The anchored proposal follows its plan.** Untrained, it ends exactly at the demonstration's
#   last cell centre (the first row equals `demo_plan_end`); after training it stays within ~10 % of
#   that (about 1.1-1.6 m from the truth).
# * **The paper's decoder has to learn to follow the plan**, and after this little training it has
#   not: its untrained proposals stay near the agent (~18-21 m off), trained they are ~8 m off.
# * **The refinement keeps to it.** The default decoder's *refined* demonstration ends about as close
#   to the truth as its proposal (1.40 m against 1.10 m in the rendered run; under FAST, a few dozen
#   steps, 4.0 m against 1.6 m: the term needs training to take hold). That needs the
#   teacher-forcing term on the refinement (`Stage2Config.demo_refine_weight`, [docs/choices.md](../docs/choices.md#the-decoder-levers)):
#   without it the refinement learns only from the winning K-means mode, which is usually far from
#   the truth, and its offsets of several metres carried a correct plan away (15 m in this notebook's
#   default setting without the term).

# %% [markdown]
# ### The modes at a junction
#
# The test scene whose ground truth ends farthest to the side (largest final $|y|$ in the agent
# frame: a turn), with the plans sampled from its policy (blue, every 4th of 600, jittered) and the
# six refined modes. Each mode is labelled by where it heads at 3 s (its direction of motion over the
# last 0.5 s: more than 30° to the left or right of the present heading, else straight). Below it, the spread of the modes: the
# mean pairwise distance between the $K = 6$ endpoints (`metrics.mode_spread`), GoIRL beside six-mode
# constant velocity, whose modes differ by construction (speed factors 0.5-1.25, yaw rates ±0.25 rad/s).
#
# In the runs rendered here (and under FAST) GoIRL's modes are *not* collapsed any more, their endpoints
# lie further apart than constant velocity's, but they do not take different exits: here the ground
# truth turns left and all six modes head straight on (under FAST one bends right at its end). They
# fan out in speed and lateral position around the agent's heading, although the sampled plans (still
# diffuse after a few dozen stage-1 steps) go everywhere. Separate turning modes need more stage-1
# training (sharper plans) and a refinement that keeps to them.

# %%
j = int(np.argmax(np.abs(gt[:, -1, 1])))
with threadpool_limits(1):
    pred_j, p_j, extras_j = model.predict_from_stage1(params2, test_cache.rows(slice(j, j + 1)), grids, config,
                                                      np.random.default_rng(2))


def heading(trajectory):
    """'left' / 'right' / 'straight' from the direction of motion over the last 0.5 s (+x = present heading)."""
    move = trajectory[..., -1, :] - trajectory[..., -6, :]
    angle = np.degrees(np.arctan2(move[..., 1], move[..., 0]))
    return np.where(angle > 30, "left", np.where(angle < -30, "right", "straight"))


exits = heading(pred_j[0])
print(f"junction scene {test[j].scenario_id[4:]}: ground truth ends at {np.round(gt[j, -1], 1)} "
      f"({heading(gt[j])}); modes head {dict(zip(*np.unique(exits, return_counts=True)))}")
for k in range(K):
    print(f"  mode {k}: P = {p_j[0, k]:.2f}, ends at {np.round(pred_j[0, k, -1], 1)} ({exits[k]}), "
          f"FDE {np.linalg.norm(pred_j[0, k, -1] - gt[j, -1]):.1f} m")
fig, ax = plt.subplots(figsize=(8, 6))
viz.plot_prediction_scene(test[j], pred_j[0], p_j[0], ax=ax, ground_truth=gt[j],
                          method="sampled plans (blue) and the K = 6 modes")
viz.plot_plans(extras_j["plan_cells"][0, ::4], extras_j["plan_lengths"][0, ::4], test[j].coarse_grid, ax=ax,
               alpha=0.08, jitter=0.4, rng=np.random.default_rng(0))
corners = np.concatenate([pred_j[0, :, -1], gt[j, -1:], np.zeros((1, 2))])
ax.set_xlim(corners[:, 0].min() - 15, corners[:, 0].max() + 15)
ax.set_ylim(corners[:, 1].min() - 15, corners[:, 1].max() + 15)

spread = {"GoIRL": mode_spread(pred_goirl, prob_goirl, k=6),
          "constant velocity (K=6)": mode_spread(*methods["constant velocity (K=6: speed x yaw rate)"], k=6)}
for name, values in spread.items():
    print(f"mode spread (mean pairwise endpoint distance) {name:24s} mean {values.mean():5.2f} m, "
          f"median {np.median(values):5.2f} m over {N_TEST} test scenes")
assert np.all(np.isfinite(pred_j)) and all(np.all(np.isfinite(v)) and np.all(v >= 0) for v in spread.values())
assert spread["GoIRL"].mean() > 1.2 * spread["constant velocity (K=6)"].mean()   # measured: ~1.7 x, ~1.6 x (FAST)
print(f"notebook CPU time: {time.process_time() - t_start:.0f} s")
