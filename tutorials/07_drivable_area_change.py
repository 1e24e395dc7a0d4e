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
# # 07 · A barricade at test time: does the predictor re-plan?
#
# The paper motivates GoIRL with one picture (Fig. 1): at a T-junction the recorded driver went
# straight, but at test time a temporary barricade blocks the straight arm, so a predictor should now
# forecast the left turn. Sec. 4.3 ("IRL-based v.s. BC-based predictor") runs this experiment on
# Argoverse scenes, turning a free region into an undrivable one, and shows qualitatively (Fig. 5,
# more in App. C.1, Fig. 8) that GoIRL's predictions move out of the blocked region while those of
# the supervised DSP do not.
#
# **The argument (App. D, "Handling Distribution Shift").** A behaviour-cloning (BC) predictor fits
# the map *scene -> trajectories* on the training distribution. A barricaded scene lies outside that
# distribution (covariate shift): no training scene showed what a missing patch of drivable area in
# the middle of a road means for the trajectory, so nothing makes the output change the right way.
# IRL instead learns a *reward*, a local function of the scene features, and gets the behaviour from
# it by planning (soft value iteration, Alg. 1; the policy of Eq. 4). To the reward head the blocked
# cells look like any off-road cell, and it has seen plenty of those; value iteration then turns
# that local change into a global one, and the policy routes around the region.
#
# In goirl-ref both models use the **same stage-1 encoder architecture** (agents, lanes,
# drivable-area graph, fusion; each model trains its own copy). GoIRL adds the feature adaptor, the
# reward head, value iteration, plan sampling and the hierarchical decoder (Sec. 3.3-3.5); the BC
# baseline adds a LaneGCN-style regression head on the target agent's feature
# (`goirl_ref.baselines.bc_forward`). Both get the barricade as input, since preprocessing drops the DA
# nodes inside it; only GoIRL plans on it.
#
# This notebook
#
# 1. builds junction scenes and the barricade (`scene.barricade.arm_barricade`, `scene.scenario.block`),
# 2. trains GoIRL (stage 1, stage 2) and BC into a temporary run folder (`goirl_ref.experiments`),
# 3. looks inside GoIRL: reward map, policy and plans before and after,
# 4. compares both models' predictions before and after,
# 5. measures, over all test scenes, the probability mass of predicted trajectories entering the
#    blocked region (`experiments.barricade_experiment`, `scene.barricade.mass_entering`),
# 6. separates planning from decoding with a counterfactual reward map,
# 7. sums up what this miniature does and does not reproduce.
#
# Settings: `GOIRL_FAST=1` (CI) trains for a few steps only, so its numbers show the mechanics and
# nothing more. The committed notebook is the full setting: 96 training scenes, 80 steps of stage 1
# and of BC, 200 of stage 2 (about 4 minutes on one core). The paper trains on 200k Argoverse scenes.

# %%
# %matplotlib inline
import os
import tempfile
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.path import Path as PolygonPath
from threadpoolctl import threadpool_limits

from goirl_ref import experiments as ex
from goirl_ref import model, viz
from goirl_ref.irl import expected_svf, soft_value_iteration
from goirl_ref.scene import synthetic
from goirl_ref.scene.barricade import arm_barricade, mass_entering
from goirl_ref.scene.preprocess import preprocess
from goirl_ref.scene.scenario import block

FAST = os.environ.get("GOIRL_FAST") == "1"
plt.rcParams["figure.dpi"] = 72          # keeps the committed notebook small
T_START = time.process_time()
config = model.GoIRLConfig.named("small")
N_TRAIN, N_VAL, N_TEST = (12, 4, 4) if FAST else (96, 16, 16)
settings = ex.RunSettings(stage1_steps=6 if FAST else 80, stage2_steps=24 if FAST else 200,
                          bc_steps=6 if FAST else 80, batch_size=4, lr=3e-3, validate_every=50,
                          n_val=N_VAL, seed=0, ablations=("full",))
print(settings)

# %% [markdown]
# ## 1. Junction scenes and the barricade
#
# Training and validation scenes come from the synthetic T-junction and crossing layouts
# (`synthetic.make_scenarios`), so both models see junctions and turns. Test scenes are fresh
# T-junctions (other random maps and traffic) in which the focal agent's ground truth enters the
# junction: `arm_barricade` returns a corridor (about one lane wide) over the later part of the
# ground-truth path through the junction, extended a few metres straight on, or None when the
# ground truth does not reach the junction. `block(scenario, polygon)` marks the corridor
# undrivable; preprocessing the blocked scenario drops the drivable-area (DA) nodes inside it. The
# lane graph is left as it is (a barricade does not erase the lane markings): the models learn about
# the barricade only through the DA graph, as in the paper, where only the drivable attribute of the
# scene is changed.

# %%
with threadpool_limits(1):
    rng = np.random.default_rng(0)
    half = (N_TRAIN + N_VAL) // 2
    pool = (synthetic.make_scenarios(rng, half, layout="t_junction")
            + synthetic.make_scenarios(rng, N_TRAIN + N_VAL - half, layout="crossing"))
    pool = [pool[i] for i in np.random.default_rng(1).permutation(len(pool))]
    scenes, _, skipped = ex.prepare(pool, config)
    train_scenes, val_scenes = scenes[:N_TRAIN], scenes[N_TRAIN:]

    candidates = synthetic.make_scenarios(np.random.default_rng(2), 3 * N_TEST, layout="t_junction")
    with_arm = [s for s in candidates if arm_barricade(s) is not None]
    test_scenes, test_scenarios, _ = ex.prepare(with_arm, config)
    test_scenes, test_scenarios = test_scenes[:N_TEST], test_scenarios[:N_TEST]
    barricades = [arm_barricade(s) for s in test_scenarios]                      # world frame
    blocked_scenarios = [block(s, b) for s, b in zip(test_scenarios, barricades)]
    blocked_scenes = [preprocess(s, config.preprocess) for s in blocked_scenarios]
    regions = [scene.to_agent_frame(b) for scene, b in zip(test_scenes, barricades)]  # agent frame

removed = np.array([len(a.da_nodes) - len(b.da_nodes) for a, b in zip(test_scenes, blocked_scenes)])
print(f"train {len(train_scenes)}, val {len(val_scenes)}, test {len(test_scenes)} "
      f"({len(with_arm)} of {len(candidates)} generated T-junction scenes have an arm to block)")
print("DA nodes removed by the barricade per test scene:", removed.tolist())
assert len(test_scenes) == N_TEST
assert np.all(removed > 0)                                            # the barricade removes DA nodes
assert all(len(a.lane_nodes) == len(b.lane_nodes) for a, b in zip(test_scenes, blocked_scenes))
assert all(len(b.da_nodes) == np.sum(~PolygonPath(r).contains_points(a.da_nodes))
           for a, b, r in zip(test_scenes, blocked_scenes, regions))  # exactly the nodes inside are gone

# %% [markdown]
# One test scene in its world frame (left: as recorded; right: with the barricade, hatched red with
# a STOP sign; orange-red: the focal agent's 2 s history, magenta: its 3 s ground truth), and its DA
# lattice in the agent frame before and after.

# %%
def draw_barricade(ax, region):
    """The blocked region in the agent frame, hatched red (as viz.plot_scenario draws it)."""
    ax.fill(*region.T, facecolor=(0.84, 0.15, 0.16, 0.12), edgecolor=viz.BLOCKED_COLOR, hatch="///",
            lw=1.5, zorder=4)


fig, axes = plt.subplots(1, 4, figsize=(12, 3.4))
viz.plot_scenario(test_scenarios[0], ax=axes[0], title="recorded")
viz.plot_scenario(blocked_scenarios[0], ax=axes[1], title="barricade at test time")
centre = test_scenarios[0].positions[test_scenarios[0].focal_index, test_scenarios[0].n_observed - 1]
for ax in axes[:2]:
    ax.set_xlim(centre[0] - 40, centre[0] + 40), ax.set_ylim(centre[1] - 40, centre[1] + 40)
for ax, scene, title in ((axes[2], test_scenes[0], f"DA nodes: {len(test_scenes[0].da_nodes)}"),
                         (axes[3], blocked_scenes[0], f"blocked: {len(blocked_scenes[0].da_nodes)}")):
    viz.plot_scene_inputs(scene, ax=ax, show_lanes=False, title=title)
    draw_barricade(ax, regions[0])
    ax.set_xlim(-20, 45), ax.set_ylim(-32, 32)
plt.tight_layout()

# %% [markdown]
# ## 2. Training GoIRL and BC
#
# `experiments.train_stage1` trains the encoder and reward head with the MaxEnt objective (Eq. 2-3);
# `train_stage2` freezes them and trains the decoder on plans sampled from the policy (Sec. 3.6);
# `train_bc` trains the same encoder architecture end to end with the regression head and the WTA
# loss (the stage-2 loss without the proposal term). Each keeps the parameters that score best on
# the validation scenes (`best.npz`). The run folder is a temporary directory.

# %%
run_dir = Path(tempfile.mkdtemp(prefix="goirl07_"))
timings = {}
with threadpool_limits(1):
    t0 = time.process_time()
    params1 = ex.train_stage1(train_scenes, val_scenes, config, run_dir, settings, progress=False)
    timings["stage 1"] = time.process_time() - t0
    t0 = time.process_time()
    params2 = ex.train_stage2(params1, train_scenes, val_scenes, config, run_dir, settings, progress=False)
    timings["stage 2"] = time.process_time() - t0
    t0 = time.process_time()
    params_bc = ex.train_bc(train_scenes, val_scenes, config, run_dir, settings, progress=False)
    timings["BC"] = time.process_time() - t0
for name, folder in (("stage 1 (val NLL)", "stage1"), ("stage 2 (val brier-minFDE6)", "stage2_full"),
                     ("BC (val brier-minFDE6)", "bc")):
    log = ex.log_steps(run_dir / folder)
    best = (run_dir / folder / "best.json").read_text()
    print(f"{name:28s} train loss {log[0]:7.3f} -> {log[-1]:7.3f}   best {best}")
print({k: f"{v:.0f} s" for k, v in timings.items()})

# %% [markdown]
# ## 3. Inside GoIRL: the reward map changes, value iteration re-plans
#
# Stage 1 turns each scene into a reward map $R$ and a goal reward $R_{goal}$ on the 25 x 25 coarse
# grid (4 m cells). The feature adaptor writes zeros into fine cells with no DA node within 1 m,
# which is what every off-road cell looks like, so the blocked cells should get an off-road reward.
# Soft value iteration (Alg. 1) on the new map gives a new policy $\pi(a|s)$ (Eq. 4), and the plans
# sampled from it are what the decoder turns into trajectories.
#
# We call a coarse cell *blocked* when at least half of its 16 fine cells lie inside the barricade.

# %%
coarse, fine = test_scenes[0].coarse_grid, test_scenes[0].fine_grid
factor = fine.height // coarse.height             # fine cells per coarse cell side (4)


def blocked_cells(region):
    """(25, 25) bool: coarse cells with at least half of their fine cells inside ``region``."""
    inside = PolygonPath(region).contains_points(fine.cell_centers().reshape(-1, 2)).reshape(fine.shape)
    share = inside.reshape(coarse.height, factor, coarse.width, factor).mean(axis=(1, 3))
    return share >= 0.5


with threadpool_limits(1):
    s1_before = ex.Stage1Memo(params1, test_scenes, config).all()
    s1_after = ex.Stage1Memo(params1, blocked_scenes, config).all()
masks = np.stack([blocked_cells(r) for r in regions])                               # N,25,25


def mean_in(maps, cells):
    """Per scene: the mean of maps (N, 25, 25) over its cells (N, 25, 25) bool."""
    return (maps * cells).sum(axis=(1, 2)) / cells.sum(axis=(1, 2))


reward_change = {key: (mean_in(s1_before[key], masks), mean_in(s1_after[key], masks))
                 for key in ("reward", "goal_reward")}
change_inside = mean_in(np.abs(s1_after["reward"] - s1_before["reward"]), masks)
change_elsewhere = mean_in(np.abs(s1_after["reward"] - s1_before["reward"]), ~masks)
print("blocked coarse cells per scene:", masks.sum(axis=(1, 2)).tolist())
for key, (before, after) in reward_change.items():
    print(f"mean {key:11s} in the blocked cells, before: {np.round(before, 2).tolist()}")
    print(f"{'':16s}                    after:  {np.round(after, 2).tolist()}")
drop = reward_change["reward"][1] - reward_change["reward"][0]
print(f"R in the blocked cells drops by more than 0.05 in {np.sum(drop < -0.05)} of {len(drop)} scenes, "
      f"rises by more than 0.05 in {np.sum(drop > 0.05)}; mean change {drop.mean():+.3f}")
print("mean |change of R| in the blocked cells:", np.round(change_inside, 3).tolist())
print("mean |change of R| in all other cells:  ", np.round(change_elsewhere, 4).tolist())
assert np.all(masks.sum(axis=(1, 2)) > 0)
assert np.all(change_inside > 3 * change_elsewhere)         # the reward map changes where the barricade is

# %% [markdown]
# Value iteration on both maps of every test scene, and L = 600 plans from each policy, drawn with
# the same random numbers before and after (so the two plan sets differ only because the policy
# does). The number that matters for IRL: the share of plans that visit a blocked cell.

# %%
L = config.stage2.n_plans_eval
with threadpool_limits(1):
    vi_before, plans_before, lengths_before = model.sample_from_policy(
        s1_before, config, np.random.default_rng(5), L)
    vi_after, plans_after, lengths_after = model.sample_from_policy(
        s1_after, config, np.random.default_rng(5), L)
rows = np.arange(len(masks))[:, None, None]
plan_share_before = masks[rows, plans_before[..., 0], plans_before[..., 1]].any(axis=2).mean(axis=1)  # N
plan_share_after = masks[rows, plans_after[..., 0], plans_after[..., 1]].any(axis=2).mean(axis=1)
print("share of plans visiting a blocked cell, before:", np.round(plan_share_before, 2).tolist())
print("                                        after: ", np.round(plan_share_after, 2).tolist())
print(f"mean over the test scenes: {plan_share_before.mean():.3f} -> {plan_share_after.mean():.3f}")
SHOW = int(np.argmax(plan_share_before - plan_share_after))    # the close-up: where the plans change most
print("close-up: test scene", SHOW)

# %% [markdown]
# Up close, the test scene whose plans change most (the numbers above cover all of them): the
# reward map before, after, and the change (the blocked region outlined red) ...

# %%
fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
R0, R1 = s1_before["reward"][SHOW], s1_after["reward"][SHOW]
for ax, R, title in ((axes[0], R0, "reward R, recorded scene"), (axes[1], R1, "reward R, blocked")):
    viz.plot_reward(R, coarse, ax=ax, title=title)
    ax.images[0].set_clim(min(R0.min(), R1.min()), max(R0.max(), R1.max()))
change = R1 - R0
viz.plot_grid_feature(change, coarse, ax=axes[2], cmap="RdBu", vmin=-np.abs(change).max(),
                      vmax=np.abs(change).max(), title="change of R (after - before)")
for ax in axes:
    ax.fill(*regions[SHOW].T, facecolor="none", edgecolor=viz.BLOCKED_COLOR, lw=1.5, zorder=8)
    ax.set_xlim(-20, 45), ax.set_ylim(-32, 32)
plt.tight_layout()

# %% [markdown]
# ... and the policy's first decision (arrows: the expected move per cell; magenta dots: the
# probability of ending there) before and after, with 100 of the 600 plans before (blue) and after
# (green).

# %%
fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
for ax, vi, title in ((axes[0], vi_before, "policy, recorded scene"), (axes[1], vi_after, "policy, blocked")):
    viz.plot_policy(vi.policy[0, SHOW], coarse, ax=ax, end_scale=8.0, title=title)
for plans, lengths, color in ((plans_before, lengths_before, viz.PLAN_COLOR),
                              (plans_after, lengths_after, viz.PREDICTION_COLOR)):
    viz.plot_plans(plans[SHOW, :100], lengths[SHOW, :100], coarse, ax=axes[2], color=color, alpha=0.15,
                   jitter=0.5, title=f"plans in the region: {plan_share_before[SHOW]:.2f} -> "
                                     f"{plan_share_after[SHOW]:.2f}")
for ax in axes:
    ax.fill(*regions[SHOW].T, facecolor="none", edgecolor=viz.BLOCKED_COLOR, lw=1.5, zorder=8)
    ax.set_xlim(-20, 45), ax.set_ylim(-32, 32)
plt.tight_layout()

# %% [markdown]
# ## 4. Predictions before and after, GoIRL and BC
#
# `experiments.barricade_experiment` reads the run folder, blocks the arm of every test scene whose
# ground truth enters one, predicts with GoIRL (L = 600 plans, K = 6 modes) and with BC on the
# recorded and on the blocked scene, and measures the mass entering the blocked region. Below, the
# first test scene and the close-up scene of section 3: predictions in green (alpha rising with
# probability, $p$ at the endpoint), history orange-red, ground truth magenta, barricade hatched red.

# %%
with threadpool_limits(1):
    t0 = time.process_time()
    summary, examples = ex.barricade_experiment(run_dir, config, test_scenarios, test_scenes, settings)
    timings["barricade experiment"] = time.process_time() - t0
shown = [0, SHOW] if SHOW != 0 else [0, 1]                   # the first test scene and the close-up
fig, axes = plt.subplots(2, 4, figsize=(12, 5))
for r, name in enumerate(("GoIRL", "BC (same encoder)")):
    pred_b, prob_b, pred_a, prob_a = examples[name]
    for col, j in enumerate(shown):
        cases = ((examples["before"][j], pred_b[j], prob_b[j], "recorded"),
                 (examples["after"][j], pred_a[j], prob_a[j], "blocked"))
        for c, (scene, pred, prob, tag) in enumerate(cases):
            ax = axes[r, 2 * col + c]
            viz.plot_scene_inputs(scene, ax=ax, show_agents=False, show_lanes=False)
            draw_barricade(ax, examples["regions"][j])
            mass = mass_entering(pred, prob, examples["regions"][j])
            viz.plot_predictions(pred, prob, ax=ax, history=scene.agent_history[0],
                                 ground_truth=scene.focal_future[:config.stage2.t_f],
                                 title=f"{name.split()[0]}, {tag}: mass {mass:.2f}")
            ax.set_xlim(-20, 45), ax.set_ylim(-32, 32)
            ax.set_xticks([]), ax.set_yticks([])
plt.tight_layout()

# %% [markdown]
# ## 5. The measure: probability mass entering the blocked region
#
# For a scene with K predicted trajectories $Y^k$ and probabilities $p_k$,
# $m = \sum_k p_k \, [\exists t: Y^k_t \in \text{region}] / \sum_k p_k$. Here as a readable loop over the
# modes of one scene, checked against `mass_entering`:

# %%
pred_a, prob_a = examples["GoIRL"][2][0], examples["GoIRL"][3][0]
region_path = PolygonPath(examples["regions"][0])
loop_mass = 0.0
for k in range(len(pred_a)):
    if any(region_path.contains_point(point) for point in pred_a[k]):
        loop_mass += prob_a[k]
loop_mass /= prob_a.sum()
assert np.allclose(loop_mass, mass_entering(pred_a, prob_a, examples["regions"][0]))

# %% [markdown]
# Over all the test scenes (means; the per-scene numbers below):

# %%
def masses(pred, prob):
    """Per test scene: the mass of its predictions entering its blocked region."""
    return np.array([mass_entering(p, q, r) for p, q, r in zip(pred, prob, examples["regions"])])


per_scene = {}
for name in ("GoIRL", "BC (same encoder)"):
    pred_b, prob_b, pred_a, prob_a = examples[name]
    per_scene[name] = (masses(pred_b, prob_b), masses(pred_a, prob_a))
print(ex.barricade_table(summary))
for name, (before, after) in per_scene.items():
    print(f"{name:18s} before {np.round(before, 2).tolist()}")
    print(f"{'':18s} after  {np.round(after, 2).tolist()}")
    assert np.all((before >= 0) & (before <= 1) & (after >= 0) & (after <= 1))     # masses are in [0, 1]
    assert np.isclose(before.mean(), summary[name]["mass_before"])
pred_b, prob_b, pred_a, prob_a = examples["BC (same encoder)"]
print(f"BC: largest change of a predicted coordinate {np.abs(pred_a - pred_b).max():.2e} m, "
      f"of a probability {np.abs(prob_a - prob_b).max():.2e}")

# %% [markdown]
# ## 6. Where the effect gets lost: a counterfactual reward
#
# Two links of the chain can be tested separately. (a) *Planning*: MaxEnt planning is monotone in the
# reward. With $P(\tau) \propto \exp(\sum_t R(s_t) + R_{goal}(s_M))$ (Eq. 2), adding $\delta$ to $R$ and
# $R_{goal}$ on a set of cells $S$ gives $\frac{d}{d\delta} E[N_S] = \mathrm{Var}(N_S) \ge 0$, $N_S$ the
# number of states of a plan in $S$: lowering the reward of the blocked cells can only lower their
# expected visits (`irl.expected_svf`: moves from a cell + ends in it). (b) *Decoding*: do the
# trajectories follow the plans? We give the blocked cells of each recorded scene the lowest reward
# (and goal reward) found anywhere in that scene's map, what a reward head that had fully learned
# "no drivable area = off-road" would produce, and run value iteration, the plans and the decoder on it.

# %%
counterfactual = dict(s1_before)
for key in ("reward", "goal_reward"):
    lowest = s1_before[key].min(axis=(1, 2), keepdims=True)                         # N,1,1
    counterfactual[key] = np.where(masks, lowest, s1_before[key])


def expected_visits(s1out):
    """Per scene: expected number of plan states in the blocked cells (exact, from the policy)."""
    vi = soft_value_iteration(s1out["reward"], s1out["goal_reward"], config.stage1.n_iters,
                              time_dependent=config.stage1.time_dependent)
    svf, goal_svf = expected_svf(vi.policy, s1out["start"], config.stage1.horizon)
    return ((svf + goal_svf) * masks).sum(axis=(1, 2))


with threadpool_limits(1):
    visits = {name: expected_visits(c) for name, c in
              (("recorded", s1_before), ("blocked", s1_after), ("counterfactual", counterfactual))}
    _, plans_cf, _ = model.sample_from_policy(counterfactual, config, np.random.default_rng(5), L)
    pred_cf, prob_cf = ex.goirl_predict_all(params2, ex.Stage1Memo.of_outputs(counterfactual), test_scenes, config,
                                            seed=settings.seed)
plan_share_cf = masks[rows, plans_cf[..., 0], plans_cf[..., 1]].any(axis=2).mean(axis=1)
mass_cf = masses(pred_cf, prob_cf)
for name, v in visits.items():
    print(f"expected visits of the blocked cells, {name:14s}: {np.round(v, 3).tolist()}")
print(f"share of plans visiting a blocked cell: recorded {plan_share_before.mean():.3f}, "
      f"blocked {plan_share_after.mean():.3f}, counterfactual {plan_share_cf.mean():.3f}")
print(f"GoIRL trajectory mass entering: recorded {per_scene['GoIRL'][0].mean():.3f}, "
      f"blocked {per_scene['GoIRL'][1].mean():.3f}, counterfactual {mass_cf.mean():.3f}")
assert np.all(visits["counterfactual"] < visits["recorded"])   # lower reward on S -> fewer visits of S
assert np.all((mass_cf >= 0) & (mass_cf <= 1))
print({k: f"{v:.0f} s" for k, v in timings.items()},
      f"| whole notebook {time.process_time() - T_START:.0f} s CPU")

# %% [markdown]
# ## 7. What this miniature shows, and what it does not
#
# **Asserted** (holds in both settings): the barricade removes exactly the DA nodes inside it and
# leaves the lane graph alone; GoIRL's reward map changes where the barricade is (in every scene
# the mean $|\Delta R|$ on the blocked cells is more than 3 times that on the other cells; at least
# 5 times in the committed run); lowering the reward of the blocked cells lowers their expected
# visits (the monotonicity of section 6); every mass lies in [0, 1].
#
# **Measured**, in the full setting (the outputs above):
#
# * *The reward.* $R$ on the blocked cells drops in 12 of the 16 scenes (by 0.20 on average), so
#   the reward head has learned that cells without DA features are bad places to drive. It learns
#   this from the MaxEnt gradient $E[\mu] - \mu_D$ (Eq. 3), which pushes the reward down wherever the
#   policy goes and the demonstrations do not, and that is mostly off the road. It is learned, not
#   built in: in the FAST setting (6 steps) the barely trained head gives the zero-feature cells a
#   *higher* reward $R$ (their goal reward drops, but $R$ wins), and the plans go there more often.
#   So the notebook prints the sign of the change and asserts nothing about it.
# * *The plans.* Value iteration re-plans: on average the share of the 600 plans that visit a
#   blocked cell falls from 0.44 to 0.35, and from 0.96 to 0.48 in the close-up scene. It does not
#   fall to zero because the learned drop is small next to the reward differences along the road.
#   With the blocked cells set to the map's lowest reward (the counterfactual) it falls to 0.006.
# * *The trajectories.* GoIRL's mass entering the region goes from 0.72 to 0.69 (4 % relative).
#   BC's stays at 0.49: none of its predicted points moves by more than $10^{-4}$ m. The
#   direction agrees with the paper's Fig. 5 (GoIRL reacts, BC does not), but the size is far
#   smaller: most of GoIRL's predicted mass still drives through the barricade. The counterfactual
#   shows where the effect is lost. Even when almost no plan visits the blocked cells, 0.56 of the
#   trajectory mass still enters them: the decoder, trained for 200 steps on 96 scenes, follows its
#   plans only partly and leans on the history and the lanes. This part of the result is also
#   fragile. While preparing this notebook, a run with 300 stage-2 steps (a later best checkpoint)
#   showed no drop at all.
# * *Why BC does not move at all.* The BC head reads only the target agent's fused feature $C_A$.
#   In Fig. 6's order (A2L, L2L, D2L, L2D, D2D, L2A, A2A) DA information enters the lanes through
#   D2L (lane nodes within 2 m) *after* L2L, so it does not travel along the lanes. It reaches an
#   agent only through L2A (lanes within 6 m of the agent) and then A2A. A barricade 10-30 m ahead
#   of the target changes $C_A$ only through the other agents near it, that is almost not at all.
#   This is the paper's "cannot react" in its most literal form, but it says as much about this
#   encoder's receptive field as about behaviour cloning. A BC head that attended to the DA graph
#   could in principle react; the covariate-shift argument of App. D is that training would not
#   have taught it how.
#
# **Not asserted:** "GoIRL's mass drops more than BC's". In the FAST setting neither model's
# mass moves. In the full setting the margin (0.03) is about as large as what the choice of
# stage-2 checkpoint alone changes. To see Fig. 5 at full size with this code, stage 1 has to train
# long enough for the reward to separate blocked cells clearly from drivable ones, and stage 2 long
# enough for its trajectories to follow the plans (e.g. `python -m goirl_ref run` on a generated
# dataset).
