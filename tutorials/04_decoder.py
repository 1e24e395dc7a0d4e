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
# Stage 2, the **hierarchical multimodal trajectory decoder** of paper Sec. 3.5, turns it into $K$
# trajectories with probabilities, coarse to fine:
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
# We walk through steps 1-5 with the **pre-trained checkpoint** (`checkpoint.load_pretrained`: config
# `small_da2`, both stages trained by `python -m goirl_ref run`), checking every array by hand.

# %%
# %matplotlib inline
import os
from collections import Counter
from dataclasses import replace
from math import comb

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection
from threadpoolctl import threadpool_limits

from goirl_ref import decoder, model, viz
from goirl_ref.checkpoint import load_pretrained
from goirl_ref.decoder.bezier import bernstein_basis, bezier_times
from goirl_ref.decoder.loss import stage2_loss_from_outputs
from goirl_ref.decoder.stage2 import stage2_forward
from goirl_ref.experiments import Stage1Memo, prepare
from goirl_ref.metrics import forecasting_metrics, summarize
from goirl_ref.scene import synthetic

FAST = os.environ.get("GOIRL_FAST") == "1"
N_GENERATED = 16 if FAST else 40       # synthetic T-junction scenes; those at a junction decision are kept
plt.rcParams["figure.dpi"] = 72          # keeps the committed notebook small
config, params1, params2 = load_pretrained()
s2cfg, K = config.stage2, config.stage2.n_modes        # n = 5, K = 6, t_f = 30, L = 32 / 600 (train / infer)

# %% [markdown]
# ## 1. The trained decoder on junction scenes
#
# Synthetic T-junctions whose focal vehicle is at a junction decision (`FocalInfo.junction`: it enters
# one of several successor lanes early in its future), so its future is multimodal; `Stage1Memo`
# computes the frozen stage-1 outputs once. minADE / minFDE over the K = 6 modes (`goirl_ref.metrics`),
# against a fresh decoder on the same stage 1 (`model.init_stage2_for`), L = 200 plans per scene.
# Then we pick the scene whose probable modes ($P \ge 0.05$) head in the most different directions at
# 3 s (direction of motion over the last 0.5 s), and `model.predict_from_stage1` runs the decoder on it
# with the inference number of plans, $L = 600$; its `extras` hold every intermediate array.

# %%
with threadpool_limits(1):
    scenarios = synthetic.make_scenarios(np.random.default_rng(4), N_GENERATED, layout="t_junction",
                                         with_info=True)
    infos = {s.scenario_id: info for s, info in scenarios if info.junction}
    scenes, kept, skipped = prepare([s for s, info in scenarios if info.junction], config)
    memo = Stage1Memo(params1, scenes, config, batch_size=4)
    cache = memo.all()                                          # frozen stage-1 outputs, all scenes
gt, _ = model.focal_future(scenes, s2cfg.t_f)                    # (N, t_f, 2) ground truth, agent frame
grids = (scenes[0].coarse_grid, scenes[0].fine_grid)
maneuvers = [infos[s.scenario_id].maneuver for s in scenes]
print(f"{len(scenes)} scenes at a junction decision (skipped: {skipped}); manoeuvres {dict(Counter(maneuvers))}")
metrics, predictions = {}, {}
with threadpool_limits(1):
    for name, weights in (("untrained decoder", model.init_stage2_for(np.random.default_rng(0), config)),
                          ("trained decoder", params2)):
        pred, prob, _ = model.predict_from_stage1(weights, cache, grids, config, np.random.default_rng(5),
                                                  n_plans=200)
        metrics[name] = summarize(forecasting_metrics(pred, prob, gt, k=6))
        print(f"{name:18s} minADE6 {metrics[name]['min_ade']:5.2f} m, minFDE6 {metrics[name]['min_fde']:5.2f} m, "
              f"brier-minFDE6 {metrics[name]['brier_min_fde']:5.2f}, miss rate {metrics[name]['miss']:.2f}")
trained_m, fresh_m = metrics["trained decoder"], metrics["untrained decoder"]
assert len(scenes) >= 4 and trained_m["min_ade"] < 0.9 * fresh_m["min_ade"]        # measured: 0.78, 0.55 (FAST)
assert trained_m["min_fde"] < fresh_m["min_fde"]                                   # measured: 0.90, 0.98 (FAST)
assert trained_m["brier_min_fde"] < 0.95 * fresh_m["brier_min_fde"]                # measured: 0.91, 0.93 (FAST)

move = pred[:, :, -1] - pred[:, :, -6]                                           # the trained decoder's
direction = np.degrees(np.arctan2(move[..., 1], move[..., 0]))                  # (N, K), 0 = straight on
span = np.where(prob >= 0.05, direction, -np.inf).max(axis=1) - np.where(prob >= 0.05, direction, np.inf).min(axis=1)
example = int(np.argmax(span))
scene = scenes[example]
print(f"example scene {example}: {scene.scenario_id}, manoeuvre {maneuvers[example]!r}, probable modes span "
      f"{span[example]:.0f} degrees (median over scenes {np.median(span):.0f})")
with threadpool_limits(1):
    trajectories, p_fused, extras = model.predict_from_stage1(params2, memo.rows(slice(example, example + 1)),
                                                               grids, config, np.random.default_rng(11))
out = extras["stage2"]                              # Stage2Outputs, batch of one scene
L = out.proposals.shape[1]
history, future = scene.agent_history[0], gt[example]
plan_cells, plan_lengths = extras["plan_cells"][0], extras["plan_lengths"][0]        # (L, H, 2), (L,)
print({name: None if getattr(out, name) is None else getattr(out, name).shape for name in out._fields})
shown_xy = np.concatenate([history, future, out.proposals[0].reshape(-1, 2), out.trajectories[0].reshape(-1, 2)])

def scene_axes(ax, title=None):
    """The example scene as background: drivable area, agents, history (orange-red), GT (magenta)."""
    viz.plot_scene_inputs(scene, ax=ax, show_lanes=False, title=title)
    return viz.zoom_to(ax, shown_xy)

# %% [markdown]
# ## 2. The L plans and their L proposals
#
# `irl.sample_plans` rolls the policy out $L = 600$ times from the agent's coarse cell (black dot): at
# every state it draws a move or END. Left: the stage-1 reward map $\mathcal{R}$ that produced the
# policy (brighter = higher); middle: the plans on the 4 m coarse grid (thin lines; `jitter` spreads
# plans that share cells so their number shows; dots: where plans end); right: the proposal decoded
# from every plan (Fig. 3 of the paper). The decoder reads the plan's cells, their coarse features and
# rewards, and the agent feature, and outputs control points in metres: the proposals are smooth and
# start at the agent, however ragged the plans are, and they follow the plans into the exits.

# %%
points, proposals = out.points[0], out.proposals[0]                   # (L, n+1, 2), (L, t_f, 2)
print(f"{L} plans, {len(np.unique(plan_cells.reshape(L, -1), axis=0))} distinct, "
      f"{plan_lengths.mean():.1f} states on average")
fig, axes = plt.subplots(1, 3, figsize=(15, 5))
viz.plot_reward(cache["reward"][example], scene.coarse_grid, ax=axes[0], title="stage-1 reward R")
axes[0].plot(*history.T, color=viz.HISTORY_COLOR, lw=2)
axes[0].plot(*future.T, color=viz.GROUND_TRUTH_COLOR, lw=2)
scene_axes(axes[1], title=f"L = {L} plans on the coarse grid")
viz.plot_grid_lines(scene.coarse_grid, ax=axes[1], color="w", linewidth=0.3)
viz.plot_plans(plan_cells, plan_lengths, scene.coarse_grid, ax=axes[1], alpha=0.05, jitter=0.3,
               rng=np.random.default_rng(0))
scene_axes(axes[2], title=f"their L = {L} Bezier proposals")
axes[2].add_collection(LineCollection(proposals, colors=viz.PREDICTION_COLOR, alpha=0.05, zorder=5))
for ax in axes:
    viz.zoom_to(ax, shown_xy)
plt.tight_layout()
assert np.all(plan_cells[:, 0] == cache["start"][example])          # every plan starts at the agent's cell
assert np.all(np.isfinite(proposals))

# %% [markdown]
# ## 3. Bézier curves: the Bernstein basis (Eq. 8) and the control points (Eq. 9)
#
# A degree-$n$ Bézier curve is a weighted average of its $n + 1$ control points,
# $\mathcal{B}(t) = \sum_{i=0}^n b_{i,n}(t)\, p_i$, with the Bernstein polynomials
# $b_{i,n}(t) = \binom{n}{i} t^i (1-t)^{n-i}$ as weights. They are non-negative and sum to 1 for every
# $t$ (binomial theorem: $\sum_i \binom{n}{i} t^i (1-t)^{n-i} = (t + 1 - t)^n = 1$, the *partition of
# unity*), so the curve stays inside the convex hull of its control points, starts at $p_0$ ($t = 0$)
# and ends at $p_n$ ($t = 1$). Eq. (9) samples it at $t = t_s / t_f$, $t_s = 1 \dots t_f$ ($t = 0$, the
# present, is not a prediction step): the proposal is `M @ points`, one matrix product with the fixed
# $t_f \times (n+1)$ matrix $M_{s,i} = b_{i,n}(t_s/t_f)$ (the backward is $M^T$).
#
# Left: the basis as the formula reads, entry by entry, checked against `bezier.bernstein_basis` (dots:
# the 30 sample times). Middle, right: for the two largest clusters of section 5, the member nearest to
# its cluster mean, its plan (blue), control polygon (dashed, $p_0 \dots p_5$) and curve (dots 0.1 s
# apart: their spacing is the speed), pulled towards the inner points but passing only through $p_5$.

# %%
n = s2cfg.n_bezier
t_dense = np.linspace(0.0, 1.0, 201)
basis_loop = np.zeros((len(t_dense), n + 1))
for s, t in enumerate(t_dense):
    for i in range(n + 1):
        basis_loop[s, i] = comb(n, i) * t ** i * (1.0 - t) ** (n - i)
unity_error = np.abs(basis_loop.sum(axis=1) - 1.0).max()
print(f"partition of unity: max |sum_i b_i,n(t) - 1| = {unity_error:.1e} over {len(t_dense)} values of t")
assert np.allclose(basis_loop, bernstein_basis(n, t_dense)) and unity_error < 1e-12
assert np.allclose(basis_loop[0], np.eye(n + 1)[0]) and np.allclose(basis_loop[-1], np.eye(n + 1)[n])
basis = bernstein_basis(n, bezier_times(s2cfg.t_f))         # (t_f, n+1), the matrix M of Eq. (9)
assert np.allclose(proposals, np.einsum("si,lic->lsc", basis, points))     # Eq. (9) for all L plans
assert np.allclose(proposals[:, -1], points[:, -1])                        # B(1) = p_n

fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
for i in range(n + 1):
    line, = axes[0].plot(t_dense, basis_loop[:, i], label=f"$b_{{{i},{n}}}$")
    axes[0].plot(bezier_times(s2cfg.t_f), basis[:, i], ".", color=line.get_color(), ms=4)
axes[0].plot(t_dense, basis_loop.sum(axis=1), "k--", lw=1, label="sum")
axes[0].set(xlabel="t", title=f"Bernstein basis, n = {n}")
axes[0].legend(ncol=4, fontsize=7)
for k, ax in enumerate(axes[1:]):                              # clusters 0 and 1 (the largest)
    members = np.flatnonzero(out.assignments[0] == k)
    l = members[np.argmin(np.linalg.norm(proposals[members] - out.modes[0, k], axis=-1).mean(axis=1))]
    viz.plot_scene_inputs(scene, ax=ax, show_lanes=False, show_agents=False)
    viz.plot_plans(plan_cells[l:l + 1], plan_lengths[l:l + 1], scene.coarse_grid, ax=ax, alpha=0.8, linewidth=1.5)
    ax.plot(*points[l].T, "s--", color="k", ms=5, lw=1, zorder=8)
    ax.plot(*proposals[l].T, ".-", color=viz.PREDICTION_COLOR, lw=2, ms=4, zorder=9)
    for i, point in enumerate(points[l]):
        ax.annotate(f"$p_{i}$", point, xytext=(-4, 6), textcoords="offset points", fontsize=9, zorder=10)
    viz.zoom_to(ax, np.concatenate([points[l], proposals[l]]), margin=5.0)
    ax.set_title(f"plan {l} ({plan_lengths[l]} states, cluster {k}) -> proposal", fontsize=10)
plt.tight_layout()

# %% [markdown]
# ## 4. Anchored to the plan: what the decoder does before any training
#
# The paper's decoder (Eq. 6-7) regresses the control points from the GRU state alone; the plan reaches
# them only through the attention, and with little training such a decoder ignores its plan. The
# miniature's default (`Stage2Config.plan_anchor`, `decoder.anchor`) emits $p_i = a_i + \phi(h_{i+1})$:
# the **anchor** $a_i$ is the plan's polyline (the agent, then the cell centres of the later states) at
# the arc-length fraction $i/n$, and $\phi$ a learned residual whose output layer starts at zero. An
# *untrained* anchored decoder already drives the plan from the agent to its last cell centre at
# constant speed: hence its fair minFDE in section 1, where a trained stage 1 samples plans that end in
# the right places. Below: the demonstration plan (the ground truth in coarse cells), its anchors, and
# its proposal from two fresh decoders, the default and the paper's (`plan_anchor=False`).

# %%
rows1 = memo.rows(slice(example, example + 1))
one_cells, one_length = rows1["demo_cells"][:, None], rows1["demo_lengths"][:, None]   # (1, 1, H, 2), (1, 1)
anchors = decoder.anchor.plan_anchors(one_cells, one_length, scene.coarse_grid, n + 1, bezier=True)[0, 0]
one_xy = scene.coarse_grid.center_of(one_cells[0, 0, :one_length[0, 0]])          # (length, 2) cell centres
paper_cfg = replace(config, stage2=replace(s2cfg, plan_anchor=False))
fresh_out, end_gap = {}, {}
fig, axes = plt.subplots(1, 2, figsize=(12, 5))
for ax, (name, cfg) in zip(axes, (("anchored (default)", config), ("paper decoder", paper_cfg))):
    with threadpool_limits(1):
        weights = model.init_stage2_for(np.random.default_rng(7), cfg)
        inputs = model.stage2_inputs(rows1, np.repeat(one_cells, K, axis=1), np.repeat(one_length, K, axis=1),
                                     grids)                                             # the plan as all K plans
        o = fresh_out[name] = stage2_forward(weights, inputs, cfg.stage2)[0]
    end_gap[name] = float(np.linalg.norm(o.proposals[0, 0, -1] - one_xy[-1]))
    scene_axes(ax, title=f"{name}, untrained: ends {end_gap[name]:.1e} m from the plan's end")
    viz.plot_grid_lines(scene.coarse_grid, ax=ax, color="w", linewidth=0.3)
    ax.plot(*np.vstack([[0.0, 0.0], one_xy[1:]]).T, "o-", color=viz.PLAN_COLOR, lw=2, ms=7, zorder=6,
            label="plan: agent, then cell centres")
    ax.plot(*anchors.T, "x", color="k", ms=9, mew=2, zorder=8, label="anchors $a_0 \\dots a_n$")
    ax.plot(*o.points[0, 0].T, "s--", color="k", ms=4, lw=1, mfc="none", zorder=8, label="control points")
    ax.plot(*o.proposals[0, 0].T, ".-", color=viz.PREDICTION_COLOR, lw=2, ms=4, zorder=9, label="proposal")
    ax.legend(fontsize=8, loc="lower left")
plt.tight_layout()
anchored = fresh_out["anchored (default)"]
assert np.allclose(anchors[0], 0.0) and np.allclose(anchors[-1], one_xy[-1])
assert np.allclose(anchored.points[0, 0], anchors, atol=1e-9)       # the residual phi starts at zero
assert end_gap["anchored (default)"] < 1e-9 and end_gap["paper decoder"] > 1.0

# %% [markdown]
# ## 5. K-means into K modes, and $P_{mcmc}$
#
# Sampling only $K$ plans would be redundant (several give the same trajectory), so GoIRL oversamples
# $L \gg K$ and clusters: K-means (`decoder.cluster.kmeans_assign`: scikit-learn, `n_init=1`, a fixed
# `random_state` at inference) on the flattened proposals $(L, 2 t_f)$. The **mode** $\bar Y_k$ is the
# mean of cluster $k$'s members and $P_{mcmc}(k) = |S_k| / L$, the share of the MCMC samples that fell
# into it: a Monte Carlo estimate of the probability of that manoeuvre under the MaxEnt policy.
# Clusters are sorted by size, so mode 0 is the most populated; the checks recompute them by hand.
#
# **Refinement (Eq. 10).** On the fine scale every mode is refined: the complete trajectory
# $[\mathcal{X}, \bar Y_k]$ (history then mode) gathers $C_{fine}$ along its points (bilinear sampling,
# then average pooling), is concatenated with the agent feature and a location embedding, and residual
# MLP blocks output an offset $\Delta \hat Y_k$ (t_f, 2) and a score: $\hat Y_k = \bar Y_k + \Delta \hat Y_k$.
# The offsets are free per step (no Bézier smoothing). Left: proposals coloured by cluster, modes thick,
# labelled with $P_{mcmc}$; right: modes (dashed) + offsets (arrows, every 5 steps) = refined (solid).

# %%
assignments = out.assignments[0]                                  # (L,) cluster of each proposal
with threadpool_limits(1):
    again = decoder.kmeans_assign(out.proposals, K, s2cfg.kmeans_seed)[0]
assert np.array_equal(again, assignments)                         # predict: the deterministic K-means seed
modes_loop, p_mcmc_loop = np.zeros((K, s2cfg.t_f, 2)), np.zeros(K)
for k in range(K):                                                # loop over the K clusters
    members = proposals[assignments == k]
    modes_loop[k] = members.mean(axis=0)
    p_mcmc_loop[k] = len(members) / L
assert np.allclose(modes_loop, out.modes[0]) and np.allclose(p_mcmc_loop, out.p_mcmc[0])
assert np.isclose(out.p_mcmc[0].sum(), 1.0) and np.all(out.p_mcmc[0] > 0) and np.all(np.diff(out.p_mcmc[0]) <= 0)
modes, offsets, refined = out.modes[0], out.offsets[0], out.trajectories[0]
assert np.allclose(refined, modes + offsets)                       # Eq. (10)
offset_size = np.linalg.norm(offsets, axis=-1)                     # (K, t_f) metres
print("P_mcmc (member shares):", np.round(out.p_mcmc[0], 3), "\nmean |offset| per mode (m):",
      np.round(offset_size.mean(axis=1), 2), "| at 1, 2, 3 s:", np.round(offset_size[:, [9, 19, 29]].mean(axis=0), 2))

cluster_colors = plt.cm.tab10(np.arange(K))
fig, axes = plt.subplots(1, 2, figsize=(12, 5))
scene_axes(axes[0], title=f"K-means: {L} proposals in K = {K} clusters, modes thick")
axes[0].add_collection(LineCollection(proposals, colors=cluster_colors[assignments], alpha=0.08, zorder=5))
axes[0].add_collection(LineCollection(modes, colors=cluster_colors, linewidths=3.5, zorder=6))
for k in range(K):
    axes[0].annotate(f"{out.p_mcmc[0, k]:.2f}", modes[k, -1], xytext=(6, -3), textcoords="offset points",
                     fontsize=9, color=cluster_colors[k], fontweight="bold", zorder=7)
scene_axes(axes[1], title="mode (dashed) + offset (arrows) = refined trajectory (solid)")
steps = np.arange(4, s2cfg.t_f, 5)                                 # t_s = 5, 10, ..., 30
for k in range(K):
    axes[1].plot(*modes[k].T, "--", color=cluster_colors[k], lw=1.5, zorder=6)
    axes[1].plot(*refined[k].T, "-", color=cluster_colors[k], lw=2, zorder=6)
    axes[1].quiver(modes[k, steps, 0], modes[k, steps, 1], offsets[k, steps, 0], offsets[k, steps, 1],
                   color=cluster_colors[k], angles="xy", scale_units="xy", scale=1.0, width=0.004, zorder=8)
plt.tight_layout()

# %% [markdown]
# ## 6. $P_{cls}$, $P_{mcmc}$ and the fused probability (Eq. 11)
#
# The classification head gives $P_{cls}$ (a softmax over the $K$ refined modes); K-means gave
# $P_{mcmc}$. GoIRL fuses them (Eq. 11):
# $$\mathcal{P}(\hat Y^i) = \frac{P_{cls}(\hat Y^i)\, P_{mcmc}(\hat Y^i)}
#   {\sum_{j=1}^K P_{cls}(\hat Y^j)\, P_{mcmc}(\hat Y^j)}.$$
# A mode needs support from both: many samples of the MaxEnt policy *and* a good score from the
# fine-scale classifier. The table lists each mode's final displacement from the ground truth (FDE)
# next to its probabilities: $P_{mcmc}$ only knows how many plans fell into a cluster, $P_{cls}$ has
# been trained (hinge loss, section 7) to score the mode nearest to the ground truth highest; compare
# both rankings with the FDE column.

# %%
p_cls, p_mcmc = out.p_cls[0], out.p_mcmc[0]
p_by_hand = p_cls * p_mcmc / np.sum(p_cls * p_mcmc)
assert np.allclose(p_by_hand, out.p[0]) and np.allclose(out.p[0], p_fused[0])
assert np.isclose(out.p[0].sum(), 1.0, atol=1e-12) and np.isclose(p_cls.sum(), 1.0, atol=1e-12)
fde = np.linalg.norm(refined[:, -1] - future[-1], axis=-1)                  # (K,) metres
print(f"{'mode':>4s} {'FDE (m)':>8s} {'P_mcmc':>7s} {'P_cls':>7s} {'P':>7s}")
for k in range(K):
    print(f"{k:4d} {fde[k]:8.2f} {p_mcmc[k]:7.3f} {p_cls[k]:7.3f} {out.p[0, k]:7.3f}")
fig, ax = plt.subplots(figsize=(7.5, 6))
viz.plot_prediction_scene(scene, refined, out.p[0], ax=ax, ground_truth=future, method="K refined modes, fused P",
                          view=viz.fit_view(history, future, refined))

# %% [markdown]
# ## 7. The stage-2 loss of one batch, by hand (Sec. 3.6, App. A.2)
#
# For a batch of 4 scenes with $L = 32$ plans each (the training setting) we run `stage2_forward` and
# recompute the loss from its outputs:
#
# * the **winner** $k^*$ = the refined mode with the smallest final displacement to the ground truth;
# * $\mathcal{L}^P_{reg} = \frac{1}{t_f}\sum_t \mathrm{Huber}(\|\bar Y_{k^*,t} - y^{GT}_t\|)$ on the
#   winning *mode*, $\mathcal{L}^T_{reg}$ the same on the refined trajectory, $\mathcal{L}^G_{reg}$ only
#   its final point; $\mathrm{Huber}(d) = 0.5 d^2$ if $d < 1$, else $d - 0.5$, of the Euclidean distance;
# * the hinge $\mathcal{L}_{cls} = \frac{1}{K-1}\sum_{k \ne k^*}\max(P_{cls}(k) - P_{cls}(k^*) + 0.2, 0)$;
# * averaged over the batch, $\mathcal{L} = \mathcal{L}^P + \mathcal{L}^T + \mathcal{L}^G + 3\,\mathcal{L}_{cls}$.
#
# Winner-takes-all: only the winning mode is regressed, so the others are free to cover other
# manoeuvres. The loop over scenes must equal `decoder.loss.stage2_loss_from_outputs` (which also
# returns the gradient): the miniature's loss is Eq. (12) as written.

# %%
batch, rng = np.arange(4), np.random.default_rng(21)
s1_batch, y_batch = memo.rows(batch), gt[batch]
with threadpool_limits(1):
    _, cells, lengths = model.sample_from_policy(s1_batch, config, rng, s2cfg.n_plans_train)
    outputs, _ = stage2_forward(params2, model.stage2_inputs(s1_batch, cells, lengths, grids), s2cfg, rng)


def huber_mean(a, b):
    """Mean over the steps of Huber(||a_t - b_t||), a and b (t_f, 2): one regression term of one scene."""
    d = np.linalg.norm(a - b, axis=-1)
    return np.where(d < 1.0, 0.5 * d ** 2, d - 0.5).mean()


by_hand, winners = {"proposal": [], "trajectory": [], "goal": [], "cls": []}, []
for b, y in enumerate(y_batch):                                 # one scene at a time, y (t_f, 2)
    k_star = int(np.argmin(np.linalg.norm(outputs.trajectories[b, :, -1] - y[-1], axis=-1)))
    winners.append(k_star)
    by_hand["proposal"].append(huber_mean(outputs.modes[b, k_star], y))
    by_hand["trajectory"].append(huber_mean(outputs.trajectories[b, k_star], y))
    by_hand["goal"].append(huber_mean(outputs.trajectories[b, k_star, -1:], y[-1:]))
    by_hand["cls"].append(sum(max(outputs.p_cls[b, k] - outputs.p_cls[b, k_star] + s2cfg.margin, 0.0)
                              for k in range(K) if k != k_star) / (K - 1))
by_hand = {k: float(np.mean(v)) for k, v in by_hand.items()}
by_hand["total"] = (by_hand["proposal"] + s2cfg.alpha * by_hand["trajectory"] + s2cfg.beta * by_hand["goal"]
                    + s2cfg.gamma * by_hand["cls"])

loss, parts, d_outputs = stage2_loss_from_outputs(outputs, y_batch, s2cfg)
print(f"{'part':11s} {'by hand':>10s} {'library':>10s}")
for name in ("proposal", "trajectory", "goal", "cls", "total"):
    print(f"{name:11s} {by_hand[name]:10.6f} {parts[name]:10.6f}")
    assert np.isclose(by_hand[name], parts[name], rtol=1e-12, atol=1e-14), name
assert np.array_equal(winners, parts["winner"]) and np.isclose(loss, by_hand["total"])
losing = np.ones((len(batch), K), dtype=bool)
losing[np.arange(len(batch)), winners] = False
assert not np.any(d_outputs["trajectories"][losing]) and not np.any(d_outputs["modes"][losing])
print("winners k*:", winners, "  gradients for the backward:", {k: v.shape for k, v in d_outputs.items()})

# %% [markdown]
# The gradient dict `d_outputs` feeds `stage2_backward`: it is non-zero only on the winning mode of each
# scene (trajectory, mode and, through the hinge, every $P_{cls}$). The backward runs through the
# refinement, the cluster means (each member gets $1/|S_k|$ of its mode's gradient), $M^T$, the GRU decoder
# and the BiGRU plan encoder; the K-means assignment and the winner are discrete and get no gradient.
