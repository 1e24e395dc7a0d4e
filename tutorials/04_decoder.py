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
# # 04 · The decoder: from sampled plans to Bézier proposals, modes and probabilities
#
# Stage 1 of GoIRL (tutorials 01-03) ends in a MaxEnt policy $\pi(a|s)$ on the 25 x 25 coarse grid.
# Stage 2, the **hierarchical multimodal trajectory decoder** of paper Sec. 3.5, turns that policy into
# $K$ trajectories with probabilities, coarse to fine:
#
# 1. sample $L$ plans (cell sequences) from $\pi$ (the paper's "MCMC" sampling);
# 2. encode each plan (state embeddings $e(s_i)$, Eq. 5, and a BiGRU) and decode $n + 1$ control points
#    with a GRU + soft attention (Eq. 6-7); the **proposal** is the degree-$n$ Bézier curve through
#    them (Eq. 8-9);
# 3. cluster the $L$ proposals with K-means into $K$ **modes**; $P_{mcmc}$ = each cluster's share;
# 4. **refine** every mode with offsets read from the fine feature map $C_{fine}$ (Eq. 10) and a
#    classification head $P_{cls}$; fuse $P = P_{cls} P_{mcmc} / \sum P_{cls} P_{mcmc}$ (Eq. 11);
# 5. train with $\mathcal{L} = \mathcal{L}^P_{reg} + \alpha \mathcal{L}^T_{reg} + \beta \mathcal{L}^G_{reg}
#    + \gamma \mathcal{L}_{cls}$ (Sec. 3.6, Eq. 12; App. A.2), $\alpha = \beta = 1$, $\gamma = 3$.
#
# So that the pictures mean something, we first train both stages briefly on a few synthetic
# T-junction scenes inside this notebook, then walk through steps 1-5 on one scene, checking every
# intermediate array against a hand computation.

# %%
# %matplotlib inline
import warnings

warnings.filterwarnings("ignore", message="IProgress not found")      # tqdm.auto without ipywidgets

import os
import time
from collections import Counter
from dataclasses import replace
from math import comb

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection
from threadpoolctl import threadpool_limits

from goirl_ref import decoder, model, nn, viz
from goirl_ref.decoder.bezier import bernstein_basis, bezier_times
from goirl_ref.decoder.loss import stage2_loss_from_outputs
from goirl_ref.decoder.stage2 import stage2_forward
from goirl_ref.encoder.stage1 import collate
from goirl_ref.experiments import Stage1Memo, prepare
from goirl_ref.metrics import forecasting_metrics, summarize
from goirl_ref.model import stage1_loss
from goirl_ref.scene import synthetic
from goirl_ref.train import epoch_order

FAST = os.environ.get("GOIRL_FAST") == "1"
N_GENERATED = 20 if FAST else 64       # synthetic T-junction scenes; those at a junction decision are kept
STAGE1_STEPS = 8 if FAST else 40       # MaxEnt steps, batch 2 / 4
STAGE2_STEPS = 60 if FAST else 300     # decoder steps, batch 4, L = 32 plans per scene
BATCH1 = 2 if FAST else 4
plt.rcParams["figure.dpi"] = 72          # keeps the committed notebook small
t_start = time.perf_counter()

# %% [markdown]
# ## 1. A briefly trained model
#
# `synthetic.make_scenarios(rng, n, layout="t_junction")` simulates traffic on random T-junctions. We
# keep the scenes whose focal vehicle is at a junction decision (`FocalInfo.junction`: it enters one
# of several successor lanes early in its future), so it can go straight or turn and its future is
# multimodal. `experiments.prepare` preprocesses the scenes (agent frame, lane graph, DA lattice, grids) and keeps
# those with a fully observed 3 s future. `model.GoIRLConfig()` is the small configuration
# (stage 1 ~0.12 M parameters, the decoder with GRU width 32).
#
# **Stage 1** (Sec. 3.6, first phase): AdamW on the MaxEnt NLL of the demonstrations
# (`model.stage1_loss`). **Stage 2**: the stage-1 outputs are computed once and frozen
# (`experiments.Stage1Memo`); every step samples $L = 32$ plans per scene from the policy and runs
# `model.stage2_loss_and_grads` (forward, the loss of Eq. 12 and the hand-written backward).

# %%
config = model.GoIRLConfig()
s2cfg = config.stage2
print(f"Bezier degree n = {s2cfg.n_bezier}, K = {s2cfg.n_modes} modes, t_f = {s2cfg.t_f} steps, "
      f"L = {s2cfg.n_plans_train} plans (training) / {s2cfg.n_plans_eval} (inference)")

with threadpool_limits(1):
    scenarios = synthetic.make_scenarios(np.random.default_rng(4), N_GENERATED, layout="t_junction",
                                         with_info=True)
    infos = {s.scenario_id: info for s, info in scenarios if info.junction}
    scenes, kept, skipped = prepare([s for s, info in scenarios if info.junction], config)
maneuvers = [infos[s.scenario_id].maneuver for s in scenes]
print(f"{len(infos)} of {N_GENERATED} generated scenes are at a junction decision, {len(scenes)} kept after "
      f"preprocessing (skipped: {skipped}); manoeuvres {dict(Counter(maneuvers))}")
print(f"mean DA nodes {np.mean([len(s.da_nodes) for s in scenes]):.0f}, "
      f"lane nodes {np.mean([len(s.lane_nodes) for s in scenes]):.0f}")
assert len(scenes) >= 8

params1, params2 = model.init_goirl(np.random.default_rng(0), config)
params2_init = {k: v.copy() for k, v in params2.items()}

# %%
t0 = time.perf_counter()
optimizer1 = nn.AdamW(params1, lr=1e-2, weight_decay=1e-4)
stage1_losses = []
with threadpool_limits(1):
    for step in range(STAGE1_STEPS):
        idx = epoch_order(len(scenes), step, BATCH1, seed=1)
        loss, grads, _ = stage1_loss(params1, collate([scenes[i] for i in idx]), config.stage1)
        optimizer1.step(grads)
        stage1_losses.append(loss)
    memo = Stage1Memo(params1, scenes, config, batch_size=4)
    cache = memo.all()                                          # frozen stage-1 outputs, all scenes
time_stage1 = time.perf_counter() - t0
print(f"stage 1: {STAGE1_STEPS} steps in {time_stage1:.1f} s; NLL first {stage1_losses[0]:.2f}, "
      f"last {stage1_losses[-1]:.2f}")
print({k: v.shape if hasattr(v, "shape") else f"{len(v)} per-scene agent contexts" for k, v in cache.items()})

# %%
gt, _ = model.focal_future(scenes, s2cfg.t_f)                    # (N, t_f, 2) ground truth, agent frame
grids = (scenes[0].coarse_grid, scenes[0].fine_grid)
optimizer2 = nn.AdamW(params2, lr=3e-3, weight_decay=1e-4)
stage2_parts = []
t0 = time.perf_counter()
with threadpool_limits(1):
    for step in range(STAGE2_STEPS):
        idx = epoch_order(len(scenes), step, 4, seed=2)
        loss, parts, grads = model.stage2_loss_and_grads(params2, memo.rows(idx), gt[idx], grids, config,
                                                         np.random.default_rng([3, step]))
        optimizer2.step(grads)
        stage2_parts.append(parts)
time_stage2 = time.perf_counter() - t0
curves = {k: np.array([p[k] for p in stage2_parts]) for k in ("total", "proposal", "trajectory", "goal", "cls")}
first, last = curves["total"][:10].mean(), curves["total"][-10:].mean()
print(f"stage 2: {STAGE2_STEPS} steps in {time_stage2:.1f} s ({1e3 * time_stage2 / STAGE2_STEPS:.0f} ms/step); "
      f"loss, mean of the first 10 steps {first:.2f}, of the last 10 {last:.2f}")

fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
axes[0].plot(stage1_losses, "o-")
axes[0].set(title="stage 1: MaxEnt NLL per batch", xlabel="step", ylabel="NLL (nats)")
for name, curve in curves.items():
    axes[1].plot(curve, label=name, lw=2 if name == "total" else 1)
axes[1].set(title="stage 2: loss parts per batch (Eq. 12)", xlabel="step", yscale="log")
axes[1].legend(fontsize=8)
plt.tight_layout()
assert np.mean(stage1_losses[-2:]) < stage1_losses[0]
assert last < 0.9 * first            # measured: 0.50 (FAST), 0.80 (full; the teacher-forcing terms included)

# %% [markdown]
# The stage-2 loss is noisy (every step draws new plans and a new batch) but falls: the decoder first
# learns where trajectories go in metres, then the refinement (the two teacher-forcing terms, `demo`
# and `demo_refined`, are in the total but not drawn: they start small, the anchored decoder already
# follows the demonstration plan). `cls` (the hinge) starts
# at its margin $\varepsilon = 0.2$: with equal $P_{cls}$ every rival violates the margin by exactly
# 0.2, and it moves last.
#
# How good is this briefly trained decoder? minADE / minFDE over the K = 6 modes (the Argoverse
# definitions, `goirl_ref.metrics`) on the training scenes, against the same decoder at its initial
# weights (L = 200 plans per scene). It has only seen these few scenes and trained for minutes: the
# point is that the pictures below come from a decoder that has learnt something, not a benchmark.
# After this little training its modes differ mostly in *speed* along the road and bend only a little
# towards the turns; separate turning modes need far more data and steps (tutorial 06, `python -m goirl_ref run`).
# At this size the default `demo_refine_weight = 3` ([docs/choices.md](../docs/choices.md#the-decoder-levers)) costs accuracy: the same cell
# with weight 1 or 0 reached minFDE6 3.22 / 3.27 m against 4.13 m (a script of this cell's steps, full
# setting); in the dataset run's validation the cost of 3 against 1 is 0.05 m.

# %%
with threadpool_limits(1):
    metrics, predictions = {}, {}
    for name, weights in (("untrained decoder", params2_init), ("trained decoder", params2)):
        pred, prob, _ = model.predict_from_stage1(weights, cache, grids, config, np.random.default_rng(5),
                                                  n_plans=200)
        metrics[name], predictions[name] = summarize(forecasting_metrics(pred, prob, gt, k=6)), pred
for name, m in metrics.items():
    print(f"{name:18s} minADE6 {m['min_ade']:6.2f} m   minFDE6 {m['min_fde']:6.2f} m   "
          f"brier-minFDE6 {m['brier_min_fde']:6.2f}   miss rate {m['miss']:.2f}")
assert metrics["trained decoder"]["min_fde"] < 0.8 * metrics["untrained decoder"]["min_fde"]   # measured: 0.24 (FAST), 0.74 (full)

# %% [markdown]
# For the rest of the notebook we look at one training scene: the one whose K predicted endpoints lie
# farthest apart (mean distance to their centroid), so the modes can be told apart.
# `model.predict_from_stage1` samples the inference number of plans, $L = 600$, and runs the decoder
# once; its `extras` hold every intermediate array.

# %%
ends = predictions["trained decoder"][:, :, -1]                                   # (N, K, 2)
spread = np.linalg.norm(ends - ends.mean(axis=1, keepdims=True), axis=-1).mean(axis=1)
example = int(np.argmax(spread))
scene = scenes[example]
print(f"example scene {example}: {scene.scenario_id}, manoeuvre {maneuvers[example]!r}, "
      f"endpoint spread {spread[example]:.1f} m (median over scenes {np.median(spread):.1f} m)")
with threadpool_limits(1):
    trajectories, p_fused, extras = model.predict_from_stage1(params2, memo.rows(slice(example, example + 1)),
                                                               grids, config, np.random.default_rng(11))
out = extras["stage2"]                              # Stage2Outputs, batch of one scene
L = out.proposals.shape[1]
K = s2cfg.n_modes
history, future = scene.agent_history[0], gt[example]
plan_cells, plan_lengths = extras["plan_cells"][0], extras["plan_lengths"][0]        # (L, H, 2), (L,)
plan_cells_xy = scene.coarse_grid.center_of(plan_cells)                             # (L, H, 2) metres
for name in out._fields:
    value = getattr(out, name)
    print(f"{name:12s} {None if value is None else value.shape}")

# a square window around the history, the ground truth and every proposal (inside the fine grid)
shown_xy = np.concatenate([history, future, out.proposals[0].reshape(-1, 2), out.points[0].reshape(-1, 2),
                           out.trajectories[0].reshape(-1, 2)])
centre = (shown_xy.min(axis=0) + shown_xy.max(axis=0)) / 2
half = (shown_xy.max(axis=0) - shown_xy.min(axis=0)).max() / 2 + 3.0
x0, x1, y0, y1 = scene.fine_grid.extent
XLIM = (max(centre[0] - half, x0), min(centre[0] + half, x1))
YLIM = (max(centre[1] - half, y0), min(centre[1] + half, y1))


def scene_axes(ax, title=None):
    """The example scene as background: drivable area, agents, history (orange-red), GT (magenta)."""
    viz.plot_scene_inputs(scene, ax=ax, show_lanes=False, title=title)
    return zoom(ax)


def zoom(ax):
    ax.set_xlim(*XLIM)
    ax.set_ylim(*YLIM)
    return ax

# %% [markdown]
# ## 2. The Bernstein basis (Eq. 8)
#
# A degree-$n$ Bézier curve is a weighted average of its $n + 1$ control points,
# $\mathcal{B}(t) = \sum_{i=0}^n b_{i,n}(t)\, p_i$, with the Bernstein polynomials
# $b_{i,n}(t) = \binom{n}{i} t^i (1-t)^{n-i}$ as weights. The weights are non-negative and sum to 1 for
# every $t$ (binomial theorem: $\sum_i \binom{n}{i} t^i (1-t)^{n-i} = (t + 1 - t)^n = 1$, the *partition
# of unity*), so the curve stays inside the convex hull of its control points, starts at $p_0$
# ($t = 0$) and ends at $p_n$ ($t = 1$). Eq. (9) samples it at $t = t_s / t_f$, $t_s = 1 \dots t_f$
# (dots below): $t = 0$, the present, is not a prediction step.
#
# The basis written as the formula reads, one entry at a time, checked against
# `decoder.bezier.bernstein_basis`:

# %%
n = s2cfg.n_bezier
t_dense = np.linspace(0.0, 1.0, 201)
basis_loop = np.zeros((len(t_dense), n + 1))
for s, t in enumerate(t_dense):
    for i in range(n + 1):
        basis_loop[s, i] = comb(n, i) * t ** i * (1.0 - t) ** (n - i)
assert np.allclose(basis_loop, bernstein_basis(n, t_dense))
unity_error = np.abs(basis_loop.sum(axis=1) - 1.0).max()
print(f"partition of unity: max |sum_i b_i,n(t) - 1| = {unity_error:.1e} over {len(t_dense)} values of t")
assert unity_error < 1e-12
assert np.allclose(basis_loop[0], np.eye(n + 1)[0]) and np.allclose(basis_loop[-1], np.eye(n + 1)[n])

t_samples = bezier_times(s2cfg.t_f)                         # (t_f,) = 1/30 ... 30/30
basis = bernstein_basis(n, t_samples)                       # (t_f, n+1), the matrix M of Eq. (9)
fig, ax = plt.subplots(figsize=(8, 3.5))
for i in range(n + 1):
    line, = ax.plot(t_dense, basis_loop[:, i], label=f"$b_{{{i},{n}}}$")
    ax.plot(t_samples, basis[:, i], ".", color=line.get_color(), ms=4)
ax.plot(t_dense, basis_loop.sum(axis=1), "k--", lw=1, label="sum")
ax.set(xlabel="t", title=f"Bernstein basis, n = {n} (dots: the t_f = {s2cfg.t_f} sample times of Eq. 9)")
ax.legend(ncol=7, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.18))
plt.tight_layout()

# %% [markdown]
# ## 3. Control points and their curves
#
# The proposal decoder emits the control points `points` (B, L, n+1, 2) in metres; the proposal is
# `M @ points`, one matrix product with the fixed $t_f \times (n+1)$ matrix $M_{s,i} = b_{i,n}(t_s/t_f)$
# (the backward is $M^T$). Below: for the three largest clusters of section 6, the member proposal
# nearest to its cluster mean, with the plan it was decoded from (blue, cell centres), its control
# polygon (dashed, squares $p_0 \dots p_5$) and the curve sampled at the 30 time stamps (dots, 0.1 s
# apart: their spacing is the speed). The curve is pulled towards the inner control points but passes
# only through $p_5$; it starts near $p_0$ (at $t = 1/30$, not exactly on it). The plan is only a
# coarse hint: the decoder reads its cells, their features and rewards, and places the curve in metres.

# %%
points = out.points[0]                                       # (L, n+1, 2)
proposals = out.proposals[0]                                 # (L, t_f, 2)
assert np.allclose(proposals, np.einsum("si,lic->lsc", basis, points))     # Eq. (9) for all L plans
assert np.allclose(proposals[:, -1], points[:, -1])                        # B(1) = p_n

fig, axes = plt.subplots(1, 3, figsize=(12, 4.2))
for k, ax in enumerate(axes):                                 # clusters 0, 1, 2 (the largest)
    members = np.flatnonzero(out.assignments[0] == k)
    l = members[np.argmin(np.linalg.norm(proposals[members] - out.modes[0, k], axis=-1).mean(axis=1))]
    viz.plot_scene_inputs(scene, ax=ax, show_lanes=False, show_agents=False)
    viz.plot_plans(plan_cells[l:l + 1], plan_lengths[l:l + 1], scene.coarse_grid, ax=ax, alpha=0.8, linewidth=1.5)
    ax.plot(*points[l].T, "s--", color="k", ms=5, lw=1, zorder=8)
    ax.plot(*proposals[l].T, ".-", color=viz.PREDICTION_COLOR, lw=2, ms=4, zorder=9)
    for i, p in enumerate(points[l]):
        ax.annotate(f"$p_{i}$", p, xytext=(-4, 6), textcoords="offset points", fontsize=9, zorder=10)
    box = np.concatenate([points[l], proposals[l], plan_cells_xy[l, :plan_lengths[l]]])
    middle, size = (box.min(axis=0) + box.max(axis=0)) / 2, (box.max(axis=0) - box.min(axis=0)).max() / 2 + 3
    ax.set_xlim(middle[0] - size, middle[0] + size)
    ax.set_ylim(middle[1] - size, middle[1] + size)
    ax.set_title(f"plan {l} ({plan_lengths[l]} states, cluster {k}) -> proposal", fontsize=10)
plt.tight_layout()

# %% [markdown]
# ## 4. The L plans sampled from the stage-1 policy
#
# `irl.sample_plans` rolls the policy out $L = 600$ times from the agent's coarse cell (black dot): at
# every state it draws a move or END. The plans live on the 4 m coarse grid (thin lines); the
# `jitter` spreads plans that share cells so their number shows; the dots are where plans end. Next
# to it: the stage-1 reward map $\mathcal{R}$ that produced the policy (brighter = higher reward). After
# a few minutes of stage 1 the reward already follows the road layout, but the policy is still
# diffuse: plans spread widely, some leave the road and many end after a few states. The sampled
# plans are what the decoder gets to see.

# %%
n_distinct = len(np.unique(plan_cells.reshape(L, -1), axis=0))
print(f"{L} plans, {n_distinct} distinct; length (states) mean {plan_lengths.mean():.1f}, "
      f"min {plan_lengths.min()}, max {plan_lengths.max()}")
fig, axes = plt.subplots(1, 2, figsize=(12, 5))
scene_axes(axes[0], title=f"L = {L} plans on the coarse grid")
viz.plot_grid_lines(scene.coarse_grid, ax=axes[0], color="w", linewidth=0.3)
viz.plot_plans(plan_cells, plan_lengths, scene.coarse_grid, ax=axes[0], alpha=0.05, jitter=0.3,
               rng=np.random.default_rng(0))
zoom(axes[0])
viz.plot_reward(cache["reward"][example], scene.coarse_grid, ax=axes[1], title="stage-1 reward R")
axes[1].plot(*history.T, color=viz.HISTORY_COLOR, lw=2)
axes[1].plot(*future.T, color=viz.GROUND_TRUTH_COLOR, lw=2)
zoom(axes[1])
plt.tight_layout()
assert np.all(plan_cells[:, 0] == cache["start"][example])          # every plan starts at the agent's cell

# %% [markdown]
# ## 5. The L proposals
#
# Every plan becomes one continuous proposal (Fig. 3 of the paper): the decoder reads the plan's
# cells, their coarse features and rewards, and the agent feature, and outputs control points in
# metres. The proposals are smooth and start at the agent, however ragged the plans are. After this
# short training they form a fan along the road: they differ mostly in how far they get in 3 s (speed)
# and bend only a little.

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 5))
scene_axes(axes[0], title="plans (cell centres)")
viz.plot_plans(plan_cells, plan_lengths, scene.coarse_grid, ax=axes[0], alpha=0.05, jitter=0.3,
               rng=np.random.default_rng(0))
zoom(axes[0])
scene_axes(axes[1], title=f"their L = {L} Bezier proposals")
axes[1].add_collection(LineCollection(proposals, colors=viz.PREDICTION_COLOR, alpha=0.05, linewidths=1.0,
                                      zorder=5))
plt.tight_layout()
assert np.all(np.isfinite(proposals))

# %% [markdown]
# ### 5a. Anchored to the plan: what the decoder does before any training
#
# The paper's decoder (Eq. 6-7) regresses the control points from the GRU state alone; the plan only
# reaches them through the attention. With little training such a decoder ignores its plan. The
# miniature's default (`Stage2Config.plan_anchor`, `decoder.anchor`) instead emits
# $p_i = a_i + \phi(h_{i+1})$: the **anchor** $a_i$ is the plan's polyline (the agent's position, then
# the cell centres of the later states) at the arc-length fraction $i/n$, and $\phi$ a learned residual
# whose output layer starts at zero. So an *untrained* anchored decoder already drives the plan from
# the agent to its last cell centre at constant speed; training only learns the correction.
#
# Below: the example scene's demonstration plan (its ground truth quantized into coarse cells), its
# $n + 1$ anchors, and the proposal of that plan from two freshly initialised decoders of the same
# widths: the default (anchored, zero-initialised refinement) and the paper's
# (`plan_anchor=False, zero_init_refine=False`).

# %%
rows1 = memo.rows(slice(example, example + 1))
one_cells, one_length = rows1["demo_cells"][:, None], rows1["demo_lengths"][:, None]   # (1, 1, H, 2), (1, 1)
assert one_length[0, 0] >= 2
anchors = decoder.anchor.plan_anchors(one_cells, one_length, scene.coarse_grid, n + 1, bezier=True)[0, 0]
one_xy = scene.coarse_grid.center_of(one_cells[0, 0, :one_length[0, 0]])          # (length, 2) cell centres
fresh = {"anchored (default), untrained": config,
         "paper decoder, untrained": replace(config, stage2=replace(s2cfg, plan_anchor=False, zero_init_refine=False))}
fresh_out = {}
with threadpool_limits(1):
    for name, cfg in fresh.items():
        weights = model.init_stage2_for(np.random.default_rng(7), cfg, params1)
        feature, _ = model.agent_feature(weights, rows1, cfg)
        inputs = model.stage2_inputs(rows1, np.repeat(one_cells, K, axis=1), np.repeat(one_length, K, axis=1),
                                     grids, feature)                          # the plan as all L = K plans
        fresh_out[name], _ = stage2_forward(model.decoder_params(weights), inputs, cfg.stage2)
end_gap = {name: float(np.linalg.norm(o.proposals[0, 0, -1] - one_xy[-1])) for name, o in fresh_out.items()}
for name, o in fresh_out.items():
    print(f"{name:32s} proposal end {np.round(o.proposals[0, 0, -1], 2)}, {end_gap[name]:.2e} m from the "
          f"plan's last cell centre {one_xy[-1]}; max |refinement offset| {np.abs(o.offsets).max():.2f} m")

fig, axes = plt.subplots(1, 2, figsize=(12, 5))
for ax, (name, o) in zip(axes, fresh_out.items()):
    scene_axes(ax, title=name)
    viz.plot_grid_lines(scene.coarse_grid, ax=ax, color="w", linewidth=0.3)
    ax.plot(*np.vstack([[0.0, 0.0], one_xy[1:]]).T, "o-", color=viz.PLAN_COLOR, lw=2, ms=7, zorder=6,
            label="plan: agent, then cell centres")
    ax.plot(*anchors.T, "x", color="k", ms=9, mew=2, zorder=8, label="anchors $a_0 \\dots a_n$")
    ax.plot(*o.points[0, 0].T, "s--", color="k", ms=4, lw=1, mfc="none", zorder=8, label="control points")
    ax.plot(*o.proposals[0, 0].T, ".-", color=viz.PREDICTION_COLOR, lw=2, ms=4, zorder=9, label="proposal")
    ax.legend(fontsize=8, loc="lower left")
plt.tight_layout()
assert np.allclose(anchors[0], 0.0) and np.allclose(anchors[-1], one_xy[-1])
anchored, paper_like = fresh_out.values()
assert np.allclose(anchored.points[0, 0], anchors, atol=1e-9)                 # zero residual at initialisation
assert np.allclose(anchored.proposals[0, 0, -1], one_xy[-1], atol=1e-9)       # ends at the plan's last cell centre
assert not np.allclose(paper_like.proposals[0, 0, -1], one_xy[-1], atol=1e-9)
assert end_gap["paper decoder, untrained"] > 1.0
assert np.all(anchored.offsets == 0)                                          # zero-initialised refinement

# %% [markdown]
# ## 6. K-means into K modes, and $P_{mcmc}$
#
# Sampling only $K$ plans would be redundant (several give the same trajectory), so GoIRL oversamples
# $L \gg K$ and clusters: K-means (`decoder.cluster.kmeans_assign`: scikit-learn, `n_init=1`, a fixed
# `random_state` at inference) on the flattened proposals $(L, 2 t_f)$. The **mode** $\bar Y_k$ is the
# mean of cluster $k$'s members and $P_{mcmc}(k) = |S_k| / L$, the share of the MCMC samples that fell
# into it: a Monte Carlo estimate of the probability of that manoeuvre under the MaxEnt policy.
# Clusters are sorted by size, so mode 0 is the most populated.
#
# Left: proposals coloured by cluster, modes as thick lines. Right: the same clusters seen through the
# proposals' endpoints (small dots), the modes' endpoints (large dots) labelled with $P_{mcmc}$; K-means
# cuts the 60-dimensional proposals, and the endpoint is where they differ most. The checks below
# recompute the assignment, the modes and the shares by hand.

# %%
assignments = out.assignments[0]                                  # (L,) cluster of each proposal
with threadpool_limits(1):
    again = decoder.kmeans_assign(out.proposals, K, s2cfg.kmeans_seed)[0]
assert np.array_equal(again, assignments)                         # predict: the deterministic K-means seed
modes_loop = np.zeros((K, s2cfg.t_f, 2))
p_mcmc_loop = np.zeros(K)
for k in range(K):                                                # loop over the K clusters
    members = proposals[assignments == k]
    modes_loop[k] = members.mean(axis=0)
    p_mcmc_loop[k] = len(members) / L
assert np.allclose(modes_loop, out.modes[0]) and np.allclose(p_mcmc_loop, out.p_mcmc[0])
assert np.isclose(out.p_mcmc[0].sum(), 1.0) and np.all(out.p_mcmc[0] > 0)
assert np.all(np.diff(out.p_mcmc[0]) <= 0)                        # sorted by size
print("P_mcmc (member shares):", np.round(out.p_mcmc[0], 3))

cluster_colors = plt.cm.tab10(np.arange(K))
fig, axes = plt.subplots(1, 2, figsize=(12, 5))
scene_axes(axes[0], title=f"K-means: {L} proposals in K = {K} clusters, modes thick")
axes[0].add_collection(LineCollection(proposals, colors=cluster_colors[assignments], alpha=0.08, linewidths=1.0,
                                      zorder=5))
axes[0].add_collection(LineCollection(out.modes[0], colors=cluster_colors, linewidths=3.5, zorder=6))
axes[1].scatter(*proposals[:, -1].T, s=6, c=cluster_colors[assignments], alpha=0.4, lw=0)
axes[1].scatter(*out.modes[0, :, -1].T, s=90, c=cluster_colors, edgecolors="k", zorder=3)
for k in range(K):
    axes[1].annotate(f"mode {k}: P_mcmc = {out.p_mcmc[0, k]:.2f}", out.modes[0, k, -1], xytext=(8, -3),
                     textcoords="offset points", fontsize=9, color=cluster_colors[k], fontweight="bold")
axes[1].set_aspect("equal", adjustable="datalim")
axes[1].set(title="endpoints of the proposals and of the modes", xlabel="x (m)", ylabel="y (m)")
plt.tight_layout()

# %% [markdown]
# ## 7. Refinement offsets (Eq. 10)
#
# On the fine scale every mode is refined: the complete trajectory $[\mathcal{X}, \bar Y_k]$ (history
# then mode) gathers $C_{fine}$ along its points (bilinear sampling, then average pooling), is
# concatenated with the agent feature and a location embedding, and residual MLP blocks output an
# offset $\Delta \hat Y_k$ (t_f, 2) and a score. $\hat Y_k = \bar Y_k + \Delta \hat Y_k$.
# Left: the modes (dashed, proposal scale), the refined trajectories (solid) and the offsets as arrows
# every 5 steps. Right: the offset length along the horizon. The offsets are free per step (no Bézier
# smoothing), so a refined trajectory can be a little wiggly; they grow towards the end, where the
# proposals are least accurate.

# %%
modes, offsets, refined = out.modes[0], out.offsets[0], out.trajectories[0]
assert np.allclose(refined, modes + offsets)                       # Eq. (10)
offset_size = np.linalg.norm(offsets, axis=-1)                     # (K, t_f) metres
print("mean |offset| per mode (m):", np.round(offset_size.mean(axis=1), 2),
      " final-step |offset| (m):", np.round(offset_size[:, -1], 2))
fig, axes = plt.subplots(1, 2, figsize=(12, 5))
scene_axes(axes[0], title="mode (dashed) + offset (arrows) = refined trajectory (solid)")
steps = np.arange(4, s2cfg.t_f, 5)                                 # t_s = 5, 10, ..., 30
for k in range(K):
    axes[0].plot(*modes[k].T, "--", color=cluster_colors[k], lw=1.5, zorder=6)
    axes[0].plot(*refined[k].T, "-", color=cluster_colors[k], lw=2, zorder=6)
    axes[0].quiver(modes[k, steps, 0], modes[k, steps, 1], offsets[k, steps, 0], offsets[k, steps, 1],
                   color=cluster_colors[k], angles="xy", scale_units="xy", scale=1.0, width=0.004, zorder=8)
for k in range(K):
    axes[1].plot(np.arange(1, s2cfg.t_f + 1) / 10, offset_size[k], color=cluster_colors[k], label=f"mode {k}")
axes[1].set(xlabel="time into the future (s)", ylabel="|offset| (m)", title="offset length per mode")
axes[1].legend(fontsize=8)
plt.tight_layout()

# %% [markdown]
# ## 8. $P_{cls}$, $P_{mcmc}$ and the fused probability (Eq. 11)
#
# The classification head gives $P_{cls}$ (a softmax over the $K$ refined modes); K-means gave
# $P_{mcmc}$. GoIRL fuses them (Eq. 11):
# $$\mathcal{P}(\hat Y^i) = \frac{P_{cls}(\hat Y^i)\, P_{mcmc}(\hat Y^i)}
#   {\sum_{j=1}^K P_{cls}(\hat Y^j)\, P_{mcmc}(\hat Y^j)}.$$
# A mode needs support from both: many samples of the MaxEnt policy *and* a good score from the
# fine-scale classifier. The table lists each mode's final displacement from the ground truth (FDE)
# next to its probabilities: $P_{mcmc}$ only knows how many plans fell into a cluster, $P_{cls}$ has
# been trained (hinge loss, section 9) to score the mode nearest to the ground truth highest. After
# this short training it does so only roughly (compare its ranking with the FDE column), while
# $P_{mcmc}$ prefers the most populated cluster; the fused $P$ keeps what both agree on.

# %%
p_cls, p_mcmc = out.p_cls[0], out.p_mcmc[0]
p_by_hand = p_cls * p_mcmc / np.sum(p_cls * p_mcmc)
assert np.allclose(p_by_hand, out.p[0]) and np.allclose(out.p[0], p_fused[0])
assert np.isclose(out.p[0].sum(), 1.0, atol=1e-12) and np.isclose(p_cls.sum(), 1.0, atol=1e-12)
fde = np.linalg.norm(refined[:, -1] - future[-1], axis=-1)                  # (K,) metres
print(f"{'mode':>4s} {'FDE (m)':>8s} {'P_mcmc':>7s} {'P_cls':>7s} {'P':>7s}")
for k in range(K):
    print(f"{k:4d} {fde[k]:8.2f} {p_mcmc[k]:7.3f} {p_cls[k]:7.3f} {out.p[0, k]:7.3f}")
print(f"sum  {'':8s} {p_mcmc.sum():7.3f} {p_cls.sum():7.3f} {out.p[0].sum():7.3f}   "
      f"(|sum P - 1| = {abs(out.p[0].sum() - 1):.1e})")

fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
width = 0.27
x = np.arange(K)
axes[0].bar(x - width, p_cls, width, label="$P_{cls}$", color="#8C8C8C")
axes[0].bar(x, p_mcmc, width, label="$P_{mcmc}$", color=viz.PLAN_COLOR)
axes[0].bar(x + width, out.p[0], width, label="fused $P$ (Eq. 11)", color=viz.PREDICTION_COLOR)
axes[0].set(xticks=x, xlabel="mode k", ylabel="probability", title="probabilities of the K modes")
axes[0].legend()
viz.plot_prediction_scene(scene, refined, out.p[0], ax=axes[1], ground_truth=future,
                          method="prediction: K trajectories, fused P")
zoom(axes[1])
plt.tight_layout()

# %% [markdown]
# ## 9. The stage-2 loss of one batch, by hand (Sec. 3.6, App. A.2)
#
# For a batch of 4 scenes with $L = 32$ plans each (the training setting) we run `stage2_forward` and
# recompute the loss from its outputs:
#
# * the **winner** $k^*$ = the refined mode with the smallest final displacement to the ground truth;
# * $\mathcal{L}^P_{reg} = \frac{1}{t_f}\sum_t \mathrm{Huber}(\|\bar Y_{k^*,t} - y^{GT}_t\|)$ on the
#   winning *mode* (proposal scale), $\mathcal{L}^T_{reg}$ the same on the refined trajectory,
#   $\mathcal{L}^G_{reg}$ only its final point; $\mathrm{Huber}(d) = 0.5 d^2$ if $d < 1$, else
#   $d - 0.5$, applied to the Euclidean distance as the appendix writes it;
# * the hinge $\mathcal{L}_{cls} = \frac{1}{K-1}\sum_{k \ne k^*}\max(P_{cls}(k) - P_{cls}(k^*) + 0.2, 0)$;
# * averaged over the batch, $\mathcal{L} = \mathcal{L}^P + \mathcal{L}^T + \mathcal{L}^G + 3\,\mathcal{L}_{cls}$.
#
# Winner-takes-all: only the winning mode is regressed, so the other modes are free to cover other
# manoeuvres. The hand computation is a loop over scenes and must equal
# `decoder.loss.stage2_loss_from_outputs` (which also returns the gradient for the backward). This is
# the paper's loss, so the check passes the paper's loss switches explicitly
# (`proposal_wta=False, demo_plan_weight=0, demo_refine_weight=0`). The miniature trains with three
# changes (the defaults, checked by hand at the end of the cell): $\mathcal{L}^P_{reg}$ on the best of
# the $L$ *proposals* (smallest final displacement) instead of the winning mode, and two
# teacher-forcing terms: the same Huber loss on the proposal of the demonstration plan, decoded beside
# the sampled plans, and on that proposal after refinement.

# %%
batch = np.arange(4)
s1_batch = memo.rows(batch)
rng = np.random.default_rng(21)
with threadpool_limits(1):
    _, cells, lengths = model.sample_from_policy(s1_batch, config, rng, s2cfg.n_plans_train)
    feature, _ = model.agent_feature(params2, s1_batch, config)
    outputs, _ = stage2_forward(model.decoder_params(params2),
                                model.stage2_inputs(s1_batch, cells, lengths, grids, feature, demo=True), s2cfg, rng)


def huber(d):
    return np.where(d < 1.0, 0.5 * d ** 2, d - 0.5)


by_hand = {"proposal": [], "trajectory": [], "goal": [], "cls": []}
winners = []
for b in range(len(batch)):                                     # one scene at a time
    y = gt[batch[b]]                                             # (t_f, 2)
    fde = np.linalg.norm(outputs.trajectories[b, :, -1] - y[-1], axis=-1)           # (K,)
    k_star = int(np.argmin(fde))
    winners.append(k_star)
    by_hand["proposal"].append(huber(np.linalg.norm(outputs.modes[b, k_star] - y, axis=-1)).mean())
    by_hand["trajectory"].append(huber(np.linalg.norm(outputs.trajectories[b, k_star] - y, axis=-1)).mean())
    by_hand["goal"].append(huber(np.linalg.norm(outputs.trajectories[b, k_star, -1] - y[-1])))
    rivals = [k for k in range(K) if k != k_star]
    by_hand["cls"].append(sum(max(outputs.p_cls[b, k] - outputs.p_cls[b, k_star] + s2cfg.margin, 0.0)
                              for k in rivals) / (K - 1))
by_hand = {k: float(np.mean(v)) for k, v in by_hand.items()}
by_hand["total"] = (by_hand["proposal"] + s2cfg.alpha * by_hand["trajectory"] + s2cfg.beta * by_hand["goal"]
                    + s2cfg.gamma * by_hand["cls"])

paper_loss = replace(s2cfg, proposal_wta=False, demo_plan_weight=0.0, demo_refine_weight=0.0)  # Eq. (12) as written
loss, parts, d_outputs = stage2_loss_from_outputs(outputs, gt[batch], paper_loss)
print(f"{'part':11s} {'by hand':>10s} {'library':>10s}")
for name in ("proposal", "trajectory", "goal", "cls", "total"):
    print(f"{name:11s} {by_hand[name]:10.6f} {parts[name]:10.6f}")
    assert np.isclose(by_hand[name], parts[name], rtol=1e-12, atol=1e-14), name
assert np.array_equal(winners, parts["winner"]) and np.isclose(loss, by_hand["total"])
rows = np.arange(len(batch))
losing = np.ones((len(batch), K), dtype=bool)
losing[rows, winners] = False
assert not np.any(d_outputs["trajectories"][losing]) and not np.any(d_outputs["modes"][losing])
print("winners k*:", winners, "  gradients for the backward:", {k: v.shape for k, v in d_outputs.items()})

# the miniature's default loss (Stage2Config.proposal_wta, demo_plan_weight, demo_refine_weight): L^P
# from the best of the L proposals instead of the winning mode, plus the teacher-forcing terms of the
# demonstration plan (its proposal, and that proposal refined)
best = np.argmin(np.linalg.norm(outputs.proposals[:, :, -1] - gt[batch][:, None, -1], axis=-1), axis=1)
wta_by_hand = np.mean([huber(np.linalg.norm(outputs.proposals[b, best[b]] - gt[batch[b]], axis=-1)).mean()
                       for b in range(len(batch))])
demo_by_hand = np.mean([huber(np.linalg.norm(outputs.demo_proposal[b] - gt[batch[b]], axis=-1)).mean()
                        for b in range(len(batch))])
refined_by_hand = np.mean([huber(np.linalg.norm(outputs.demo_trajectory[b] - gt[batch[b]], axis=-1)).mean()
                           for b in range(len(batch))])
loss_default, parts_default, _ = stage2_loss_from_outputs(outputs, gt[batch], s2cfg)
print(f"default loss: best-proposal L^P {wta_by_hand:.6f} (library {parts_default['proposal']:.6f}), "
      f"demonstration term {demo_by_hand:.6f} (library {parts_default['demo']:.6f}), refined "
      f"{refined_by_hand:.6f} (library {parts_default['demo_refined']:.6f}), total {loss_default:.6f}")
assert np.isclose(wta_by_hand, parts_default["proposal"], rtol=1e-12)
assert np.isclose(demo_by_hand, parts_default["demo"], rtol=1e-12)
assert np.isclose(refined_by_hand, parts_default["demo_refined"], rtol=1e-12)
assert np.isclose(loss_default, wta_by_hand + by_hand["trajectory"] + by_hand["goal"] + s2cfg.gamma * by_hand["cls"]
                  + s2cfg.demo_plan_weight * demo_by_hand + s2cfg.demo_refine_weight * refined_by_hand, rtol=1e-12)
print(f"notebook runtime {time.perf_counter() - t_start:.1f} s")

# %% [markdown]
# The gradient dict `d_outputs` feeds `stage2_backward`: it is non-zero only on the winning mode of
# each scene (trajectory, mode and, through the hinge, every $P_{cls}$). From there the backward runs
# through the refinement, the cluster means (each member proposal gets $1/|S_k|$ of its mode's
# gradient), the Bézier matrix $M^T$, the GRU decoder and the BiGRU plan encoder: the K-means
# assignment and the winner are discrete choices of the forward pass and get no gradient.
