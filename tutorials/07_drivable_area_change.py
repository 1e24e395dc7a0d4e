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
# forecast the left turn. Sec. 4.3 ("IRL-based v.s. BC-based predictor") turns a free region of
# Argoverse scenes into an undrivable one and shows (Fig. 5, App. C.1, Fig. 8) that GoIRL's predictions
# move out of the blocked region while those of the supervised DSP do not.
#
# **The argument (App. D, "Handling Distribution Shift").** A behaviour-cloning (BC) predictor fits the
# map *scene -> trajectories* on the training distribution; a barricaded scene lies outside it
# (covariate shift), and nothing made the output change the right way. IRL learns a *reward*, a local
# function of the scene features, and gets the behaviour by planning (soft value iteration, Alg. 1; the
# policy of Eq. 4). The mechanism: the barricade removes drivable-area (DA) nodes, the feature adaptor
# writes zeros into the cells without a DA node (Sec. 3.3), so blocked cells look like off-road cells,
# and if the reward head ranks off-road low, value iteration routes around them.
#
# The model is the **pre-trained checkpoint** (`checkpoint.load_pretrained`: config `small_da2`, trained
# by `python -m goirl_ref run`); CV-6 (constant velocity with six speed / yaw-rate modes) is the control
# that cannot react, lane routes (one mode per lane route, dropping routes that enter the block) the
# map-only reference. The checkpoint does not ship the run's BC; the documented dataset run trains and
# compares it (section 6). `GOIRL_FAST=1` (CI) uses 4 test scenes instead of 16.

# %%
# %matplotlib inline
import os

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.path import Path as PolygonPath
from threadpoolctl import threadpool_limits

from goirl_ref import experiments as ex
from goirl_ref import model, viz
from goirl_ref.barricade_experiment import barricade_experiment
from goirl_ref.checkpoint import CHECKPOINT_DIR, load_pretrained
from goirl_ref.irl import expected_svf, soft_value_iteration
from goirl_ref.reward_probe import cell_classes, ordering_table, reward_ordering
from goirl_ref.scene.barricade import barricade_measures, block, follows, mass_entering
from goirl_ref.scene.barricade_data import junction_barricade_set
from goirl_ref.scene.preprocess import preprocess

FAST = os.environ.get("GOIRL_FAST") == "1"
plt.rcParams["figure.dpi"] = 72          # keeps the committed notebook small
N_TEST = 4 if FAST else 16
config, params1, params2 = load_pretrained()
settings = ex.RunSettings(seed=0, ablations=("full",))      # the plan-sampling seed of the predictions

# %% [markdown]
# ## 1. Junction scenes, lane routes and the exit-arm barricade
#
# The test scenes are built for the experiment (`junction_barricade_set`): T-junctions, crossings and Y-splits
# whose focal agent's scene *qualifies* (`barricade_case`) and who reaches the split within 2 s:
#
# * `lane_routes`: every chain of successor lanes from the agent's lane, longer than its future can reach;
# * the divergence point: the end of the last lane all routes share (`divergence`);
# * the block: from where the ground truth's route has left every other route (centerlines 4 m
#   apart), one lane wide inside the junction, then across the **whole exit arm** (every lane of either
#   direction and the drivable area over them), 12 m deep;
# * a scene qualifies when the ground truth enters the block, at least one route does not, and the
#   block stays clear of the agent's present position.
#
# `block(scenario, polygon)` marks the polygon undrivable; preprocessing the blocked scenario drops the
# DA nodes inside it. The lane graph is left as it is (a barricade does not erase the lane markings):
# GoIRL learns about the barricade only through the DA graph, as in the paper.

# %%
with threadpool_limits(1):
    candidates, cases, counts = junction_barricade_set(N_TEST, seed=2)
    test_scenes, test_scenarios, _ = ex.prepare(candidates, config)
    case_of = {id(s): c for s, c in zip(candidates, cases)}
    cases = [case_of[id(s)] for s in test_scenarios]
    blocked_scenarios = [block(s, c.polygon) for s, c in zip(test_scenarios, cases)]
    blocked_scenes = [preprocess(s, config.preprocess) for s in blocked_scenarios]
    regions = [scene.to_agent_frame(c.polygon) for scene, c in zip(test_scenes, cases)]   # agent frame

removed = np.array([len(a.da_nodes) - len(b.da_nodes) for a, b in zip(test_scenes, blocked_scenes)])
print("junction scenes generated and why they (did not) qualify:", counts)
print("lane routes per test scene:", [len(c.routes) for c in cases],
      "| free routes:", [int((~c.blocked).sum()) for c in cases])
print("seconds until the ground truth passes the split:", [round(c.decision_time, 1) for c in cases])
print("DA nodes removed by the barricade per test scene:", removed.tolist())
assert len(test_scenes) == N_TEST
assert np.all(removed > 0)                                            # the barricade removes DA nodes
assert all(len(a.lane_nodes) == len(b.lane_nodes) for a, b in zip(test_scenes, blocked_scenes))
assert all(len(b.da_nodes) == np.sum(~PolygonPath(r).contains_points(a.da_nodes))
           for a, b, r in zip(test_scenes, blocked_scenes, regions))  # exactly the nodes inside are gone
assert all(not c.blocked.all() and c.blocked[c.truth_route] for c in cases)   # another route stays free
assert all(not PolygonPath(r).contains_point((0.0, 0.0)) for r in regions)   # the agent is not covered

# %% [markdown]
# One test scene in its world frame (left: as recorded, with its lane routes: red enters the block,
# green stays free, the dot marks the divergence point; right: with the barricade, hatched red with a
# STOP sign; orange-red: the focal agent's 2 s history, magenta: its 3 s ground truth), and its DA
# lattice in the agent frame before and after.

# %%
fig, axes = plt.subplots(1, 4, figsize=(12, 3.4))
case = cases[0]
viz.plot_scenario(test_scenarios[0], ax=axes[0], title="recorded, lane routes")
for route, entered in zip(case.routes, case.blocked):
    axes[0].plot(*route.points.T, color="tab:red" if entered else "tab:green", lw=1.5, zorder=5)
split = case.routes[0].points[np.searchsorted(case.routes[0].arclength, case.divergence_s)]
axes[0].plot(*split, "ko", ms=5, zorder=6)
viz.plot_scenario(blocked_scenarios[0], ax=axes[1], title="barricade at test time")
for ax in axes[:2]:
    viz.zoom_to(ax, test_scenarios[0].positions[test_scenarios[0].focal_index, test_scenarios[0].n_observed - 1], 40.0)
for ax, scene, title in ((axes[2], test_scenes[0], f"DA nodes: {len(test_scenes[0].da_nodes)}"),
                         (axes[3], blocked_scenes[0], f"blocked: {len(blocked_scenes[0].da_nodes)}")):
    viz.plot_scene_inputs(scene, ax=ax, show_lanes=False, title=title)
    viz.plot_region(regions[0], ax=ax)
    ax.set_xlim(-20, 45), ax.set_ylim(-32, 32)
plt.tight_layout()

# %% [markdown]
# ## 2. Does the stage-1 reward encode drivability?
#
# The mechanism needs the reward head to give cells without a DA node a low reward. `reward_ordering`
# averages the stage-1 reward $R$ on the 25 x 25 coarse grid (4 m cells) of each test scene over four
# classes of cells: *demonstrated* (the quantized ground truth), *road ahead* (at least half of the
# cell's fine cells fed by a DA node, ahead of the agent), *off-road* (no DA node), *blocked* (cell
# centre inside the barricade), before blocking and after. Hoped for: demonstrated > road ahead >
# off-road, and blocked cells falling towards the off-road level. MaxEnt (Eq. 3) lowers the reward only
# where the policy goes more often than the demonstrations, so nothing forces a head to rank off-road
# lowest: the untrained head does not; the trained one is asserted to below.

# %%
with threadpool_limits(1):
    init1 = model.init_goirl(np.random.default_rng([settings.seed, 1]), config)[0]
    ordering = {"initialisation": reward_ordering(init1, test_scenes, config, blocked_scenes, regions),
                "trained": reward_ordering(params1, test_scenes, config, blocked_scenes, regions)}
for name, r in ordering.items():
    print(f"stage 1, {name}: a blocked cell changes by {r['blocked_change']:+.3f}")
    print(ordering_table(r))
trained = ordering["trained"]
assert trained["blocked_change"] < -0.5

# %% [markdown]
# Up close, the first test scene: the cell classes and the reward map before and after (the blocked
# region outlined red).

# %%
with threadpool_limits(1):
    s1_before = ex.Stage1Memo(params1, test_scenes, config).all()
    s1_after = ex.Stage1Memo(params1, blocked_scenes, config).all()
coarse = test_scenes[0].coarse_grid
classes = cell_classes(test_scenes[0], regions[0])
label = np.zeros(coarse.shape)
for value, name in enumerate(("off_road", "road_ahead", "demonstrated", "blocked"), start=1):
    label[classes[name]] = value
fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
viz.plot_grid_feature(label, coarse, ax=axes[0], cmap="tab10", vmin=0, vmax=9,
                      title="1 off-road, 2 road ahead, 3 demo, 4 blocked")
R0, R1 = s1_before["reward"][0], s1_after["reward"][0]
for ax, R, title in ((axes[1], R0, "reward R, recorded scene"), (axes[2], R1, "reward R, blocked")):
    viz.plot_reward(R, coarse, ax=ax, title=title)
    ax.images[0].set_clim(min(R0.min(), R1.min()), max(R0.max(), R1.max()))
for ax in axes:
    viz.plot_region(regions[0], ax=ax, hatch=False)
    ax.set_xlim(-20, 45), ax.set_ylim(-32, 32)
plt.tight_layout()

# %% [markdown]
# ## 3. GoIRL, lane routes and CV-6 before and after
#
# `barricade_experiment.barricade_experiment` reads a run folder (the checkpoint folder is one: stage 1
# and `stage2_full`, no BC), blocks each test scene, predicts with GoIRL (L = 600 plans, K = 6 modes),
# lane routes and CV-6 on the recorded and on the blocked scene, and averages three measures over the
# scenes (`barricade_measures`, in the agent frame):
#
# * *mass entering*: $\sum_k p_k [\exists t: Y^k_t \in \text{block}]$ (probabilities renormalised);
# * *mass on the remaining routes*: $\sum_k p_k$ over trajectories whose endpoint *follows* a free route:
#   the route nearest to the endpoint is a free one, the endpoint lies within 2 m of its centerline,
#   and its nearest point on the route is past the divergence point (stopping short counts for no route);
# * *plans entering* (GoIRL only): the share of sampled plans with a coarse cell whose **centre** lies
#   inside the block.
#
# Adapting means: mass entering falls, mass on the remaining routes rises (the mass moves to another
# exit rather than stopping short), and CV-6 does not change at all. Here the test scenes are passed
# in directly (`top_up=False`); the dataset run tops its own qualifying test scenes up from
# `junction_barricade_set` to 60.

# %%
with threadpool_limits(1):
    summary, examples = barricade_experiment(CHECKPOINT_DIR, config, test_scenarios, test_scenes, settings,
                                             limit=N_TEST, top_up=False)
print(ex.barricade_table(summary))
for name in ("GoIRL", ex.LANE_ROUTES, "CV-6"):
    assert all(0.0 <= v <= 1.0 for k, v in summary[name].items() if k != "relative_drop")   # shares and masses
cv, goirl = summary["CV-6"], summary["GoIRL"]
assert cv["mass_before"] == cv["mass_after"] and cv["mass_remaining_before"] == cv["mass_remaining_after"]
assert goirl["mass_after"] < 0.5 * goirl["mass_before"]
assert goirl["mass_remaining_after"] > goirl["mass_remaining_before"]

# %% [markdown]
# GoIRL on the first three test scenes, recorded (top) and blocked (bottom): predictions in green
# (darker and thicker the more probable; the legend lists each mode's probability), history
# orange-red, ground truth magenta (recorded only: after blocking it would run through the block), the
# block a dashed red outline where it will be put and hatched red once it is there.

# %%
fig, axes = plt.subplots(2, 3, figsize=(13.5, 9))
pred_b, prob_b, pred_a, prob_a = examples["GoIRL"]
for j in range(min(3, N_TEST)):
    for r, (scene, pred, prob, tag) in enumerate(((examples["before"][j], pred_b[j], prob_b[j], "recorded"),
                                                  (examples["after"][j], pred_a[j], prob_a[j], "blocked"))):
        mass = mass_entering(pred, prob, examples["regions"][j])
        truth = scene.focal_future[:config.stage2.t_f] if tag == "recorded" else None
        ax = viz.plot_prediction_scene(scene, pred, prob, ax=axes[r, j], ground_truth=truth,
                                       region=examples["regions"][j], region_active=tag == "blocked",
                                       method=f"GoIRL, {tag}: mass entering {mass:.2f}",
                                       view=(-20.0, 45.0, -32.0, 32.0))
plt.tight_layout()

# %% [markdown]
# ## 4. The measures by hand
#
# For the first test scene after blocking, GoIRL's mass entering as a loop over the modes, and which
# route each endpoint follows, checked against `barricade_measures`:

# %%
pred_a, prob_a = examples["GoIRL"][2][0], examples["GoIRL"][3][0]
scene = test_scenes[0]
region_path = PolygonPath(regions[0])
free = [scene.to_agent_frame(r.points) for r, b in zip(cases[0].routes, cases[0].blocked) if not b]
taken = [scene.to_agent_frame(r.points) for r, b in zip(cases[0].routes, cases[0].blocked) if b]
loop_mass, loop_remaining = 0.0, 0.0
for k in range(len(pred_a)):
    if any(region_path.contains_point(point) for point in pred_a[k]):
        loop_mass += prob_a[k]
    on = follows(pred_a[k, -1:], free + taken, cases[0].divergence_s)[0]
    print(f"mode {k}: p = {prob_a[k]:.2f}, endpoint follows route {on} "
          f"({'free' if 0 <= on < len(free) else 'blocked' if on >= len(free) else 'none'})")
    if 0 <= on < len(free):
        loop_remaining += prob_a[k]
by_function = barricade_measures(pred_a, prob_a, regions[0], free, taken, cases[0].divergence_s)
assert np.isclose(loop_mass / prob_a.sum(), by_function["mass_entering"])
assert np.isclose(loop_remaining / prob_a.sum(), by_function["mass_remaining"])
print(by_function)

# %% [markdown]
# ## 5. Where the effect gets lost: a counterfactual reward
#
# Two links of the chain can be tested separately. (a) *Planning*: MaxEnt planning is monotone in the
# reward. With $P(\tau) \propto \exp(\sum_t R(s_t) + R_{goal}(s_M))$ (Eq. 2), adding $\delta$ to $R$ and
# $R_{goal}$ on a set of cells $S$ gives $\frac{d}{d\delta} E[N_S] = \mathrm{Var}(N_S) \ge 0$, $N_S$ the
# number of states of a plan in $S$: lowering the reward of the blocked cells can only lower their
# expected visits (`irl.expected_svf`: moves from a cell + ends in it). (b) *Decoding*: do the
# trajectories follow the plans? We give the blocked cells of each recorded scene the lowest reward
# (and goal reward) found anywhere in that scene's map, what a reward head that had fully learned
# "no drivable area = off-road" would produce, and run value iteration, the plans and the decoder on it.
# Blocked cells here are those of section 2 (centre inside the block).

# %%
masks = np.stack([cell_classes(s, r)["blocked"] for s, r in zip(test_scenes, regions)])          # N,25,25
L = config.stage2.n_plans_eval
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
rows = np.arange(len(masks))[:, None, None]
plan_share_cf = masks[rows, plans_cf[..., 0], plans_cf[..., 1]].any(axis=2).mean(axis=1)
mass_cf = np.array([mass_entering(p, q, r) for p, q, r in zip(pred_cf, prob_cf, regions)])
for name, v in visits.items():
    print(f"expected visits of the blocked cells, {name:14s}: {np.round(v, 3).tolist()}")
goirl = summary["GoIRL"]
print(f"share of plans visiting a blocked cell: recorded {goirl['plan_share_before']:.3f}, "
      f"blocked {goirl['plan_share_after']:.3f}, counterfactual {plan_share_cf.mean():.3f}")
print(f"GoIRL trajectory mass entering: recorded {goirl['mass_before']:.3f}, "
      f"blocked {goirl['mass_after']:.3f}, counterfactual {mass_cf.mean():.3f}")
assert np.all(visits["counterfactual"] <= visits["recorded"] + 1e-12)   # lower reward on S -> fewer visits
assert np.all((mass_cf >= 0) & (mass_cf <= 1))

# %% [markdown]
# ## 6. What this miniature shows, and what it does not
#
# **Asserted** (in both settings): every test scene qualifies (the ground truth's route enters the block,
# another route stays free, the agent is not covered); the barricade removes exactly the DA nodes inside
# it and leaves the lane graph alone; the trained reward of a blocked cell falls by more than 0.5; GoIRL's
# mass entering the block falls to less than half and its mass on the free routes rises; CV-6 does not
# change; every mass and share lies in [0, 1]; lowering the reward of the blocked cells lowers their
# expected visits (section 5).
#
# **Measured** (the outputs above, on 16 scenes): the checkpoint's reward ranks demonstrated > road ahead
# > off-road, and blocking drops the blocked cells from between the road levels towards off-road
# (section 2); GoIRL's mass and its plans leave the block and move to the free routes (section 3), as
# lane routes, which read the block off the map, do by rule, while CV-6 cannot react. Under the
# counterfactual reward of section 5 no plan enters the block, yet some trajectory mass still does
# (printed above): what remains is lost in decoding, not in planning. Two switches that would make the
# reward encode drivability more strongly, an occupancy channel in `C_fine` and random barricades in
# stage-1 training scenes, were measured and did not earn their place over three seeds on validation
# ([docs/studies.md](../docs/studies.md#stage-1-drivability-levers-and-grids)).
#
# **BC.** The documented dataset run ([docs/results.md](../docs/results.md#the-scaled-down-dataset-run),
# written by `benchmarks/readme_results.py --docs`) runs this experiment for three training seeds on 60
# scenes, with both BCs trained beside GoIRL on the same encoder architecture; its barricade table is
# the place for the comparison the paper draws. The agent-feature BC sees the drivable area only within
# about 8 m of the agent (D2L within 2 m of a lane node, then L2A within 6 m; no L2L after D2L), so a
# barricade at the exit arm reaches its prediction only through that near field: part of the paper's
# point about BC.
