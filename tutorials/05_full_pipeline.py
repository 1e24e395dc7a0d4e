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
# This notebook runs GoIRL end to end on synthetic intersections, calling the library's functions one
# step at a time, in the order of the paper's overview figure (Fig. 2):
#
# | step | paper (Sec.) | goirl-ref |
# |---|---|---|
# | 1. scenes: context $\mathcal{C}$ (history, other agents, map) and future $\mathcal{Y}$ | 3.1 | `make_scenarios` |
# | 2. agent-centric frame, lane graph, drivable-area lattice, grids | 3.3, 4.1, A.1 | `preprocess`, `prepare` |
# | 3. stage 1: encoder + feature adaptor + reward head, trained by MaxEnt IRL | 3.3, 3.4, 3.6 | `model.stage1_loss` |
# | 4. the MaxEnt policy and $L$ sampled plans | 3.4 (Alg. 1), 3.5 | `stage1_outputs`, `sample_from_policy` |
# | 5. stage 2: the hierarchical decoder on the frozen stage 1 | 3.5, 3.6 | `model.stage2_loss_and_grads` |
# | 6. $K$ predictions with probabilities | 3.5 | `model.predict_from_stage1`, `viz.plot_predictions` |
# | 7. metrics on held-out scenes vs constant velocity | 4.1 | `metrics.forecasting_metrics`, `baselines` |
#
# Equations are cited by their number in the paper. The model is the **pre-trained checkpoint**
# (`checkpoint.load_pretrained`: config `small_da2`, both stages trained by `python -m goirl_ref run` on
# 2000 synthetic scenes); each training stage is shown as one step by hand, tutorial 06 runs the training.

# %%
# %matplotlib inline
import json
import os

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display
from matplotlib.collections import LineCollection
from threadpoolctl import threadpool_limits

from goirl_ref import experiments as ex
from goirl_ref import model, viz
from goirl_ref.baselines import constant_velocity, constant_velocity_multimodal
from goirl_ref.checkpoint import CHECKPOINT_DIR, load_pretrained
from goirl_ref.encoder.stage1 import collate
from goirl_ref.irl import MOVES, demo_visitation, expected_svf, maxent_nll, soft_value_iteration
from goirl_ref.metrics import forecasting_metrics, metric_table, mode_spread, summarize
from goirl_ref.scene import synthetic
from goirl_ref.scene.preprocess import preprocess

FAST = os.environ.get("GOIRL_FAST") == "1"
plt.rcParams["figure.dpi"] = 72          # keeps the committed notebook small
N_TEST = 8 if FAST else 40               # held-out scenes for the metrics
config, params1, params2 = load_pretrained()
meta = json.loads((CHECKPOINT_DIR / "meta.json").read_text())
print(f"the checkpoint: {meta['commands'][1]}; kept steps {meta['kept']}")

# %% [markdown]
# ## 1. Scenes (Sec. 3.1)
#
# A scene holds the target agent's 2 s history $\mathcal{X}$ (20 steps at 10 Hz), the other agents'
# histories $\mathcal{O}$, the map $\mathcal{M}$ (lane segments and drivable-area polygons) and the 3 s
# ground-truth future $\mathcal{Y}$ (30 steps) to predict. `make_scenarios` draws random layouts
# (straight roads, T-junctions, crossings, curves, merges, Y-splits) and drives traffic on them; each
# scene is centred on one focal vehicle. Orange-red: the focal history, magenta: its ground truth,
# blue-grey: the other agents. These scenes come from a generator seed of their own: the checkpoint
# never saw them.

# %%
with threadpool_limits(1):
    scenarios = synthetic.make_scenarios(np.random.default_rng(5), int(1.1 * N_TEST) + 4)
layouts = [s.city.split(":")[1] for s in scenarios]
print(f"{len(scenarios)} scenes; layouts:", {name: layouts.count(name) for name in synthetic.LAYOUTS})
examples = [next(s for s in scenarios if s.city.endswith(name)) for name in dict.fromkeys(layouts)][:3]
fig, axes = plt.subplots(1, 3, figsize=(12, 4))
for ax, scenario in zip(axes, examples):
    viz.plot_scenario(scenario, ax=ax, title=f"{scenario.city.split(':')[1]}: {scenario.n_agents} agents")
    viz.zoom_to(ax, scenario.positions[scenario.focal_index, scenario.n_observed - 1], margin=50.0)
plt.tight_layout()
assert all(s.n_observed == 20 and s.n_steps == 50 for s in scenarios)

# %% [markdown]
# ## 2. Preprocessing (Sec. 3.3, Sec. 4.1, App. A.1)
#
# `preprocess` moves everything into the target-centric frame (origin at the focal agent's present
# position, +x along its heading, Sec. 4.1) and builds the inputs of the graph-oriented encoder: the
# agents' per-step displacements, the lane graph with its dilated predecessor / successor matrices, the
# drivable-area (DA) lattice with 8-neighbour edges (every 2 m in `small_da2`), the fine 100 x 100 grid
# (1 m cells) with the feature adaptor's nearest-DA-node index, the coarse 25 x 25 MDP grid (4 m cells),
# and the demonstration: the ground-truth future quantized into coarse cells (Sec. 3.4), padded to the
# horizon $\mathcal{H} = 25$. Notebook 02 shows each of these in detail. `experiments.prepare` runs it
# over a list and keeps the scenes whose focal future is observed for all 30 steps.

# %%
inputs = preprocess(scenarios[0], config.preprocess)
for name in ("agent_features", "agent_history", "focal_future", "lane_nodes", "da_nodes", "da_edges",
             "adaptor_index", "demo_cells"):
    print(f"{name:15s} {getattr(inputs, name).shape}")
print("fine grid", inputs.fine_grid.shape, "| coarse", inputs.coarse_grid.shape, "| demo length", inputs.demo_length)
with threadpool_limits(1):
    scenes, kept, skipped = ex.prepare(scenarios, config)
test = scenes[:N_TEST]
print(f"kept {len(scenes)} of {len(scenarios)} scenes (skipped: {skipped}); {len(test)} test scenes")
assert len(test) == N_TEST and inputs.fine_grid.shape == (100, 100) and inputs.coarse_grid.shape == (25, 25)
assert inputs.demo_cells.shape == (config.stage1.horizon, 2) and inputs.adaptor_index.shape == (100 * 100,)

# %% [markdown]
# ## 3. Stage 1: context encoder and reward, trained by MaxEnt IRL (Sec. 3.3, 3.4, 3.6)
#
# `stage1_loss` runs the whole first stage on a mini-batch (`collate` concatenates the scenes' graphs):
# the agent 1-D CNN + FPN, LaneConv on the lane graph, PointDA on the DA lattice, the fusion modules,
# the **feature adaptor** (fused DA features copied to their fine grid cells, zeros where undrivable:
# $\mathcal{C}_{fine}$), strided convolutions down to $\mathcal{C}_{coarse}$ and a 1x1 convolution to
# the reward maps $\mathcal{R}$ and $\mathcal{R}_{goal}$ (the learned terminal-state reward; the paper
# notes the goal set is unknown and inferred by the network).
#
# The loss is the demonstrations' negative log-likelihood under the MaxEnt plan distribution
# $P(\tau) = \exp(\mathcal{R}(\tau)) / Z$ (Eq. (2)). Its gradient with respect to the reward map is the
# MaxEnt gradient (Eq. (3)), expected state visitation minus the demonstration's,
# $\partial \mathcal{L} / \partial \mathcal{R} = \mathbb{E}[\mu] - \mu_\mathcal{D}$; backpropagation
# carries it from there through every layer. Below, one training step at the network's initialisation
# and at the checkpoint: we rebuild that gradient from its two parts (the value iteration's policy and
# its expected visitation `expected_svf`, the demonstration's visitation `demo_visitation`).

# %%
params1_init, batch, s1 = model.init_goirl(np.random.default_rng([0, 1]), config)[0], collate(test[:4]), config.stage1
for name, weights in (("initialisation", params1_init), ("checkpoint", params1)):
    with threadpool_limits(1):
        loss, grads, outputs = model.stage1_loss(weights, batch, s1)
        nll, d_reward, d_goal = maxent_nll(outputs.reward, outputs.goal_reward, batch.demo_cells, batch.demo_lengths,
                                           s1.n_iters, s1.horizon, time_dependent=s1.time_dependent)
        vi = soft_value_iteration(outputs.reward, outputs.goal_reward, s1.n_iters, time_dependent=s1.time_dependent)
    svf, goal_svf = expected_svf(vi.policy, batch.demo_cells[:, 0], s1.horizon)            # E[mu]
    mu_demo, mu_demo_goal = demo_visitation(batch.demo_cells, batch.demo_lengths, (25, 25))  # mu_D
    assert np.allclose(svf - mu_demo, d_reward) and np.allclose(goal_svf - mu_demo_goal, d_goal)
    assert np.isclose(nll.mean(), loss) and set(grads) == set(weights)
    assert np.all(outputs.reward <= 0) and np.all(outputs.goal_reward <= 0)             # logsigmoid head
    np.testing.assert_allclose(d_goal.sum(axis=(1, 2)), 0.0, atol=1e-9)   # one plan end, expected and observed
    print(f"{name:14s} NLL of the 4 demonstrations {loss:6.2f} nats per scene | expected moves per plan "
          f"{svf.sum(axis=(1, 2)).round(1)} | demonstration moves {mu_demo.sum(axis=(1, 2))} | "
          f"|gradient| {np.sqrt(sum((g ** 2).sum() for g in grads.values())):.2f}")
for name in ("C_A", "target_feature", "C_fine", "C_coarse", "reward", "goal_reward"):
    print(f"{name:15s} {getattr(outputs, name).shape}")

# %% [markdown]
# The exact finite-horizon (time-dependent) value iteration makes $\mathbb{E}[\mu] - \mu_\mathcal{D}$ the
# exact gradient of the NLL; the paper's stationary Alg. 1 makes it an approximation (notebook 01
# measures by how much). At initialisation the reward is nearly flat, the policy spreads its mass over
# many long plans and a demonstration costs tens of nats; the checkpoint's expected plan lengths match
# the demonstrations'. Training (`experiments.train_stage1`, tutorial 06) repeats the step with AdamW
# and keeps the parameters with the best validation NLL: step 1050 of 1200 for the checkpoint.
#
# ## 4. The MaxEnt policy and sampled plans (Sec. 3.4, Alg. 1, Eq. (4))
#
# `model.stage1_outputs` runs the trained stage 1 (forward only) and returns what stage 2 reads:
# $\mathcal{C}_{fine}$, $\mathcal{C}_{coarse}$, $\mathcal{R}$, $\mathcal{R}_{goal}$, the target agent's
# fused feature, its start cell and history. `model.sample_from_policy` runs soft value iteration on the
# rewards, giving $\pi(a|s) = \exp(Q(s,a) - V(s))$ (Eq. (4)) over the nine actions (8 moves and END), and
# samples $L$ plans from the agent's cell: the paper's "MCMC" sampling (Sec. 3.5). The time-dependent
# policy has one slice per decision, shape (T, B, 9, H, W).
#
# This is where the problem formulation of Sec. 3.1 becomes concrete. Eq. (1) writes the prediction as
# a mixture over plans, $P(\hat{\mathcal{Y}}|\mathcal{C}) = \sum_{\hat\tau} P(\hat{\mathcal{Y}}|\hat\tau,
# \mathcal{C}) P(\hat\tau|\mathcal{C})$: the policy gives $P(\hat\tau|\mathcal{C})$, stage 2 gives
# $P(\hat{\mathcal{Y}}|\hat\tau, \mathcal{C})$, and sampling $L$ plans replaces the sum by a Monte Carlo
# average.

# %%
show = [test[i] for i in range(min(3, N_TEST))]
with threadpool_limits(1):
    s1out = model.stage1_outputs(params1, show, config)
    vi, plan_cells, plan_lengths = model.sample_from_policy(s1out, config, np.random.default_rng(0), n_plans=600)
policy = vi.policy
print("reward", s1out["reward"].shape, "| policy", policy.shape, "| plans", plan_cells.shape,
      "| plan lengths", plan_lengths.shape)
np.testing.assert_allclose(policy.sum(axis=2), 1.0, atol=1e-12)         # a distribution over 9 actions
up = np.flatnonzero(MOVES[:, 0] == -1)                                    # moves to row - 1
assert np.all(policy >= 0) and np.all(policy[:, :, up, 0, :] == 0)        # leave the grid: exactly 0
assert policy.shape == (s1.horizon, 3, 9, 25, 25) and plan_cells.shape == (3, 600, s1.horizon, 2)
assert np.all((plan_lengths >= 1) & (plan_lengths <= s1.horizon))
assert np.array_equal(plan_cells[:, :, 0], np.repeat(s1out["start"][:, None], 600, axis=1))   # start at the agent

coarse = show[0].coarse_grid
fig, axes = plt.subplots(2, 3, figsize=(12, 8))
viz.plot_reward(s1out["reward"][0], coarse, ax=axes[0, 0], title="reward R")
viz.plot_reward(s1out["goal_reward"][0], coarse, ax=axes[0, 1], goal=True, title="goal reward R_goal")
viz.plot_policy(policy[0, 0], coarse, ax=axes[0, 2], end_scale=8.0, title="policy (first decision)")
for ax in axes[0]:
    ax.plot(*show[0].focal_future.T, color=viz.GROUND_TRUTH_COLOR, lw=1.5)
for b, ax in enumerate(axes[1]):
    viz.plot_scene_inputs(show[b], ax=ax, show_agents=False, title=f"{show[b].scenario_id[4:]}")
    viz.plot_plans(plan_cells[b, :150], plan_lengths[b, :150], show[b].coarse_grid, ax=ax, alpha=0.15,
                   jitter=0.4, rng=np.random.default_rng(b))
    ax.plot(*show[b].agent_history[0].T, color=viz.HISTORY_COLOR, lw=2)
    ax.plot(*show[b].focal_future.T, color=viz.GROUND_TRUTH_COLOR, lw=2)
    ax.set_xlim(-30, 50), ax.set_ylim(-40, 40)
plt.tight_layout()
ends = plan_cells[np.arange(3)[:, None], np.arange(600)[None], plan_lengths - 1]        # 3, 600, 2
print("distinct plan end cells per scene:", [len(np.unique(e, axis=0)) for e in ends],
      "| mean plan length:", plan_lengths.mean(axis=1).round(1))

# %% [markdown]
# Top: the reward map of the first scene on the 25 x 25 grid (brighter = higher), high along the road
# ahead; the goal reward, where plans are rewarded for stopping; the policy at the first decision as the
# expected move per cell (arrows) and the END probability (dot area). Magenta: the ground truth, which
# the model never saw. Bottom: 150 of the 600 sampled plans per scene through the cell centres
# (slightly jittered so overlapping plans show; dots mark where plans end), over the scene's DA lattice
# and lane graph: they follow the lanes (the last section shows them splitting over a crossing's exits).
#
# ## 5. Stage 2: the hierarchical decoder (Sec. 3.5, 3.6)
#
# Stage 2 freezes stage 1, so its outputs are computed once per scene (`experiments.Stage1Memo`) and the
# decoder reads the target agent's fused feature as stage 1 left it. Per step and scene the decoder gets $L = 32$
# fresh plans, embeds every state from $\mathcal{C}_{coarse}$, $\mathcal{R}$ and its location (Eq. (5)),
# runs a BiGRU over the plan, and a GRU with soft attention emits $n + 1 = 6$ Bézier control points
# (Eq. (6)-(7)) of a 30-step proposal (Eq. (8)-(9)). K-means groups the proposals into $K = 6$ modes
# ($\mathcal{P}_{mcmc}$: each cluster's share); the refinement reads $\mathcal{C}_{fine}$ along each
# mode and adds offsets (Eq. (10)) and $\mathcal{P}_{cls}$, fused with $\mathcal{P}_{mcmc}$ (Eq. (11)).
# The loss (Eq. (12)) is $\mathcal{L}_{reg}^P + \alpha \mathcal{L}_{reg}^T + \beta \mathcal{L}_{reg}^G +
# \gamma \mathcal{L}_{cls}$: winner-takes-all Huber terms and a hinge on $\mathcal{P}_{cls}$ (tutorial 04
# recomputes each part by hand). One step of it, `model.stage2_loss_and_grads`, for a fresh decoder
# (`model.init_stage2_for`, where `experiments.train_stage2` starts) and for the checkpoint's:

# %%
gt, _ = model.focal_future(test, config.stage2.t_f)
grids = (test[0].coarse_grid, test[0].fine_grid)
with threadpool_limits(1):
    test_cache = ex.Stage1Memo(params1, test, config)
    params2_init = model.init_stage2_for(np.random.default_rng([0, 2]), config)
    for name, weights in (("fresh decoder", params2_init), ("checkpoint", params2)):
        loss, parts, grads = model.stage2_loss_and_grads(weights, test_cache.rows(np.arange(4)), gt[:4], grids,
                                                         config, np.random.default_rng(3))
        print(f"{name:13s} loss {loss:6.2f} =", " + ".join(f"{k} {v:.2f}" for k, v in parts.items()
                                                             if k not in ("total", "winner")))
        assert set(grads) == set(weights) and all(np.all(np.isfinite(g)) for g in grads.values())

# %% [markdown]
# ## 6. Predictions (Sec. 3.5)
#
# `model.predict_from_stage1` does the same at test time with the paper's $L = 600$ plans, without the
# loss. Its extras hold every intermediate (tutorial 04 checks Eq. (9)-(11) on them). In the figure the
# thin grey lines are every fifth of the 600 Bézier proposals, before clustering and refinement; the
# $K = 6$ predictions are green with opacity rising with their fused probability $\mathcal{P}$.

# %%
with threadpool_limits(1):
    pred, p, extras = model.predict_from_stage1(params2, test_cache.rows(np.arange(len(show))), grids, config,
                                                np.random.default_rng(1))
out2 = extras["stage2"]
K, L = config.stage2.n_modes, config.stage2.n_plans_eval
print("proposals", out2.proposals.shape, "| modes", out2.modes.shape, "| trajectories", pred.shape, "| p", p.shape)
fused = out2.p_cls * out2.p_mcmc
assert np.allclose(pred, out2.modes + out2.offsets) and np.allclose(p, fused / fused.sum(axis=1, keepdims=True))
np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-12)
print("P_mcmc:", out2.p_mcmc[0].round(3), "\nP_cls: ", out2.p_cls[0].round(3), "\nP:     ", p[0].round(3))

fig, ax = plt.subplots(figsize=(9, 5.5))
viz.plot_prediction_scene(show[0], pred[0], p[0], ax=ax, ground_truth=show[0].focal_future,
                          method="every 5th proposal (grey), K = 6 refined modes (green)")
ax.add_collection(LineCollection(out2.proposals[0, ::5], colors="#4D4D4D", linewidths=0.5, alpha=0.3, zorder=4))
viz.zoom_to(ax, np.concatenate([pred[0, :, -1], show[0].focal_future[-1:], np.zeros((1, 2))]), margin=8.0)

# %% [markdown]
# ## 7. Metrics on the held-out scenes (Sec. 4.1)
#
# Metrics follow the Argoverse 1 definitions (`goirl_ref.metrics`): the best of the top-$K$ modes has the
# smallest final displacement; minADE$_K$ is its average displacement, MR$_K$ the share of scenes where it
# misses the true end by more than 2 m, brier-minFDE$_K$ adds $(1 - p_{best})^2$. The baselines extrapolate
# the last observed velocity once (K = 1) or six times with varied speed and yaw rate (K = 6); the fresh
# decoder on the trained stage 1 gives the scale.

# %%
history = model.focal_history(test)
history_valid = np.stack([s.agent_history_valid[0] for s in test])
with threadpool_limits(1):
    pred_goirl, prob_goirl = ex.goirl_predict_all(params2, test_cache, test, config, seed=0)
    methods = {"GoIRL (checkpoint)": (pred_goirl, prob_goirl),
               "GoIRL, decoder untrained": ex.goirl_predict_all(params2_init, test_cache, test, config, seed=0)}
methods |= {
    "constant velocity (K=6: speed x yaw rate)": constant_velocity_multimodal(history, 30, valid=history_valid),
    "constant velocity (K=1)": constant_velocity(history, 30, valid=history_valid)}
rows = {name: {"k6": summarize(forecasting_metrics(pr, pb, gt, k=6)),
               "k1": summarize(forecasting_metrics(pr, pb, gt, k=1))} for name, (pr, pb) in methods.items()}
display(Markdown(metric_table(rows)))
g6, g1 = rows["GoIRL (checkpoint)"]["k6"], rows["GoIRL (checkpoint)"]["k1"]
u6 = rows["GoIRL, decoder untrained"]["k6"]
cv6, cv1 = rows["constant velocity (K=6: speed x yaw rate)"]["k6"], rows["constant velocity (K=1)"]["k6"]
print(f"minFDE6: GoIRL {g6['min_fde']:.2f} m, untrained decoder {u6['min_fde']:.2f} m, CV K=6 {cv6['min_fde']:.2f} m"
      f"; GoIRL minFDE1 {g1['min_fde']:.2f} m, CV K=1 {cv1['min_fde']:.2f} m")
np.testing.assert_allclose(prob_goirl.sum(axis=1), 1.0, atol=1e-12)
assert g6["min_ade"] < 0.8 * u6["min_ade"]                  # measured: 0.65 (default), 0.50 (FAST)
assert g6["brier_min_fde"] < 0.98 * u6["brier_min_fde"]     # measured: 0.90 (default), 0.97 (FAST)
assert g6["min_fde"] < 0.95 * cv6["min_fde"]                # measured: 0.93 (default), 0.71 (FAST)
assert g6["brier_min_fde"] < cv6["brier_min_fde"]

# %% [markdown]
# What the table says (the rendered run, 40 scenes; the FAST setting's 8 scenes in brackets):
#
# * **The trained decoder earns its keep** over the fresh one, which anchored to its plans (section 8)
#   already drives every sampled plan from the agent to the plan's last cell at constant speed: a third
#   lower minADE$_6$ (half), a tenth lower brier-minFDE$_6$ (3 %) and minFDE$_6$ (level on 8 scenes).
# * **GoIRL beats six-mode constant velocity on the endpoint metrics** (minFDE$_6$, MR$_6$,
#   brier-minFDE$_6$): the plans know where the roads go. On these few scenes constant velocity keeps
#   the lower minADE$_6$, and single-mode constant velocity beats GoIRL's most probable mode: the fused
#   probabilities are flat (Brier above 0.5), so that mode is often not the closest one. Forty scenes
#   are an anecdote: `meta.json` records the checkpoint's metrics on its run's 300 test scenes, and the
#   documented dataset run ([docs/results.md](../docs/results.md#the-scaled-down-dataset-run)) compares
#   GoIRL with every baseline over three training seeds.
#
# ## 8. Does the decoder follow its plans?
#
# GoIRL's premise (Eq. (1)) is that the trajectory comes *from* the plan: $P(\hat{\mathcal{Y}}|\hat\tau,
# \mathcal{C})$. A direct test: hand the decoder the **demonstration plan** (the ground truth quantized
# into coarse cells, a plan known to be right) as all of its plans and measure the final displacement of
# what it decodes (`model.demonstration_fde`; `demo_fde_proposal` before refinement, `demo_fde` after).
# The demonstration's last cell centre itself (`demo_plan_end`) is where a perfectly plan-following
# decoder would end. We measure it for a fresh default decoder, the checkpoint's, and a fresh decoder
# with the paper's switches (`GoIRLConfig.with_ablation("paper")`: no plan anchors).

# %%
test_rows = test_cache.all()
paper_cfg = config.with_ablation("paper")
with threadpool_limits(1):
    faithfulness = {
        "default, fresh": model.demonstration_fde(params2_init, test_rows, gt, grids, config),
        "default, checkpoint": model.demonstration_fde(params2, test_rows, gt, grids, config),
        "paper switches, fresh": model.demonstration_fde(
            model.init_stage2_for(np.random.default_rng([0, 2]), paper_cfg), test_rows, gt, grids, paper_cfg)}
plan_end = faithfulness["default, fresh"]["demo_plan_end"]
print(f"demonstration plan decoded on the {N_TEST} test scenes, mean FDE (m); its last cell centre is "
      f"{plan_end:.2f} m from the true end")
print(f"{'decoder':22s} {'proposal':>9s} {'refined':>8s}")
for name, m in faithfulness.items():
    print(f"{name:22s} {m['demo_fde_proposal']:9.2f} {m['demo_fde']:8.2f}")
default, paper = faithfulness["default, checkpoint"], faithfulness["paper switches, fresh"]
assert np.isclose(faithfulness["default, fresh"]["demo_fde_proposal"], plan_end, atol=1e-9)   # on the plan
assert default["demo_fde_proposal"] < 1.2 * plan_end and default["demo_fde"] < 1.2 * plan_end   # ~1.13 x, ~1.04 x
assert paper["demo_fde_proposal"] > 5 * plan_end                                       # ~13 x

# %% [markdown]
# * **The anchored proposal follows its plan.** Fresh, it ends exactly at the demonstration's last cell
#   centre; the checkpoint's proposal ends some 13 % farther from the truth than that cell (6 % on 8
#   scenes), and its refinement brings it back to within 4 % (7 %).
# * **The paper's decoder has to learn to follow the plan**: fresh, its proposals stay near the agent,
#   some 20 m off. The documented dataset run trains it beside the default decoder and reports both
#   decoders' demonstration FDE after training ([docs/results.md](../docs/results.md#the-scaled-down-dataset-run)).
#
# ### The modes at a junction
#
# A few synthetic crossings whose focal vehicle turns at the junction (`FocalInfo`); each mode is labelled
# by where it heads at 3 s (its direction of motion over the last 0.5 s: more than 30° to the left or
# right of the present heading, else straight). The figure shows the scene whose modes take the most
# exits, with the plans sampled from its policy (blue, every 4th of 600, jittered). Last, the spread of
# the modes, the mean pairwise distance between the $K = 6$ endpoints (`metrics.mode_spread`), beside
# six-mode constant velocity, whose modes differ by construction (speed factors 0.5-1.25, yaw rates
# ±0.25 rad/s): about as wide, but GoIRL's modes spread over the exits, not over speeds and yaw rates.

# %%
def heading(trajectory):
    """'left' / 'right' / 'straight' from the direction of motion over the last 0.5 s (+x = present heading)."""
    move = trajectory[..., -1, :] - trajectory[..., -6, :]
    angle = np.degrees(np.arctan2(move[..., 1], move[..., 0]))
    return np.where(angle > 30, "left", np.where(angle < -30, "right", "straight"))


with threadpool_limits(1):
    crossings = synthetic.make_scenarios(np.random.default_rng(6), 12, layout="crossing", with_info=True)
    turning = ex.prepare([s for s, info in crossings if info.junction and info.maneuver in ("left", "right")],
                         config)[0]
    pred_t, p_t, extras_t = model.predict_from_stage1(params2, ex.Stage1Memo(params1, turning, config).all(),
                                                      grids, config, np.random.default_rng(2))
n_exits = [len(set(heading(modes).tolist())) for modes in pred_t]
j = int(np.argmax(n_exits))
scene_j, pred_j, p_j, gt_j, exits = turning[j], pred_t[j], p_t[j], turning[j].focal_future[:30], heading(pred_t[j])
print(f"exits the six modes take, per turning scene: {n_exits}; scene {scene_j.scenario_id[4:]}: ground truth "
      f"ends at {np.round(gt_j[-1], 1)} ({heading(gt_j)})")
for k in range(K):
    print(f"  mode {k}: P = {p_j[k]:.2f}, ends at {np.round(pred_j[k, -1], 1)} ({exits[k]}), "
          f"FDE {np.linalg.norm(pred_j[k, -1] - gt_j[-1]):.1f} m")
fig, ax = plt.subplots(figsize=(8, 6))
viz.plot_prediction_scene(scene_j, pred_j, p_j, ax=ax, ground_truth=gt_j,
                          method="sampled plans (blue) and the K = 6 modes")
viz.plot_plans(extras_t["plan_cells"][j, ::4], extras_t["plan_lengths"][j, ::4], scene_j.coarse_grid, ax=ax,
               alpha=0.08, jitter=0.4, rng=np.random.default_rng(0))
viz.zoom_to(ax, np.concatenate([pred_j[:, -1], gt_j[-1:], np.zeros((1, 2))]), margin=15.0)
spread = {"GoIRL": mode_spread(pred_goirl, prob_goirl, k=6),
          "constant velocity (K=6)": mode_spread(*methods["constant velocity (K=6: speed x yaw rate)"], k=6)}
for name, values in spread.items():
    print(f"mode spread {name:24s} mean {values.mean():5.2f} m, median {np.median(values):5.2f} m "
          f"over {N_TEST} test scenes")
assert np.all(np.isfinite(pred_t)) and all(np.all(np.isfinite(v)) and np.all(v >= 0) for v in spread.values())
assert max(n_exits) >= 2                               # modes on more than one exit
