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
# # 06 · The scaled-down dataset run
#
# The paper's experiments (Sec. 4) train on Argoverse's 206k scenes, compare against published models
# (Tables 1-3), ablate the decoder (Table 4) and show that GoIRL reacts to a changed drivable area where
# a supervised model does not (Fig. 1 and 5, App. C.1). goirl-ref repeats that design in miniature on
# synthetic intersections with two commands (`generate`: 2000 / 300 / 300 scenes and a realism report;
# `run`: stage 1, stage 2 for the decoder variants `full` and `paper`, the behaviour-cloning (BC)
# baseline on the same encoder, every model picked by its validation score, all of them plus nearest
# neighbour and constant velocity scored on the test split, the barricade experiment, and
# `results/results.json`, `results.md`, `figures/*.png`). The model is `model.RUN_CONFIG` (`small_da2`:
# the small widths on a 2-m drivable-area lattice, [docs/choices.md](../docs/choices.md#drivable-area-lattice)).
# The pre-trained checkpoint of tutorials 03-05 and 07 (`toy_data/checkpoint`) is GoIRL from such a run.
#
# **This notebook runs the same steps small** (a few dozen scenes, tens of optimizer steps) in a
# temporary folder: the one training run of the tutorials, showing the mechanics and every file the
# command writes; its numbers say little about the method. With `GOIRL_FULL_RUN=1` it runs the two
# commands themselves (section 4) into `data/synthetic` and `runs/dataset` (both git-ignored).

# %%
# %matplotlib inline
import dataclasses
import inspect
import json
import os
import tempfile
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, Markdown, display
from threadpoolctl import threadpool_limits

import goirl_ref
from goirl_ref import __main__ as cli
from goirl_ref import commands, model, viz
from goirl_ref import experiments as ex
from goirl_ref.barricade_experiment import barricade_experiment
from goirl_ref.scene.synthetic.dataset import generate_dataset

FAST, FULL = os.environ.get("GOIRL_FAST") == "1", os.environ.get("GOIRL_FULL_RUN") == "1"
plt.rcParams["figure.dpi"] = 72
t_start = time.process_time()

# %% [markdown]
# ## 1. Generate the dataset
#
# `generate_dataset(out_dir, n_train, n_val, n_test, seed)` writes `<out>/<split>/scene_000123.npz`
# (one `Scenario` per file, no pickle), a `manifest.json` with the generator settings, and a
# **realism report** of the test split: the focal agents' speed and acceleration percentiles, the
# manoeuvre shares of the ground-truth futures, the layout mix, and how well extrapolating the
# recorded velocity does (minADE / minFDE at K = 1 and the miss rate at 2 m). Each scene is a
# function of (seed, split, index) alone, so a run can be resumed or extended.

# %%
ROOT = Path(goirl_ref.__file__).resolve().parents[1]        # the repository checkout
FULL_RESULTS = ROOT / "runs" / "dataset" / "results"
if FULL:
    DATA_DIR, RUN_DIR = ROOT / "data" / "synthetic", ROOT / "runs" / "dataset"
else:
    work = Path(tempfile.mkdtemp(prefix="goirl_06_"))
    DATA_DIR, RUN_DIR = work / "data", work / "run"
    SIZES = dict(n_train=16, n_val=8, n_test=8) if FAST else dict(n_train=64, n_val=16, n_test=20)
    SETTINGS = ex.RunSettings(stage1_steps=8 if FAST else 25, stage2_steps=20 if FAST else 80,
                              bc_steps=8 if FAST else 20, batch_size=2 if FAST else 4, lr=3e-3,
                              validate_every=10 if FAST else 20, n_val=SIZES["n_val"],
                              n_barricade=6 if FAST else 20, ablations=("full",) if FAST else ("full", "no_refine"))
print(f"FAST={FAST} FULL={FULL}\ndata: {DATA_DIR}\nrun:  {RUN_DIR}\nthe command's settings: {ex.RunSettings()}")
if not FULL:
    print("this notebook's settings:", SIZES, SETTINGS)
t0 = time.process_time()
with threadpool_limits(1):
    if FULL:
        cli.main(["generate", "--out", str(DATA_DIR), "--seed", "0"])
        manifest = json.loads((DATA_DIR / "manifest.json").read_text())
    else:
        manifest = generate_dataset(DATA_DIR, **SIZES, seed=0, progress=False)
print(f"generated in {time.process_time() - t0:.0f} s CPU: counts {manifest['counts']}, "
      f"written {manifest['written']}, already there {manifest['skipped']}")
display(Markdown((DATA_DIR / "realism_report.md").read_text()))
report = json.loads((DATA_DIR / "realism_report.json").read_text())
for split, n in manifest["counts"].items():
    assert len(list((DATA_DIR / split).glob("scene_*.npz"))) == n, split
assert manifest["complete"] and report["n_scenes"] == manifest["counts"]["test"]
assert abs(sum(report["maneuvers"].values()) - 1.0) < 1e-3

# %% [markdown]
# ## 2. The run
#
# `python -m goirl_ref run` calls `commands.run_main`, which hands the parsed options to
# `commands.dataset_run` (its source is printed below); that does the following with the `experiments`
# functions. The cell after it makes the same calls in the same order, with the small settings above;
# with `GOIRL_FULL_RUN=1` it calls the command itself.
#
# 1. `load_split_scenarios` + `prepare` for train / val / test: read the `.npz` scenes and preprocess them,
#    keeping the scenes with a fully observed 3-s future;
# 2. `train_stage1`: encoder + reward head with the MaxEnt objective (Sec. 3.4, 3.6), best
#    validation NLL kept;
# 3. `Stage1Memo` + `train_stage2` for every ablation: the decoder on the frozen stage 1, best
#    validation brier-minFDE$_6$ kept;
# 4. `train_bc`: the same encoder with a LaneGCN-style regression head, trained end to end with the
#    WTA + hinge loss: the supervised counterpart the paper argues against (App. D);
# 5. `evaluate_all`: every model, GoIRL's modes snapped to the lane routes, nearest neighbour, lane
#    routes and constant velocity (fixed and with its grid fit on train) on the test split;
#    `barricade_experiment`: block the junction arm each test ground truth enters and measure the
#    probability mass of predictions still entering it;
# 6. `write_results` (results.json, results.md) and `viz.write_figures` (figures/*.png).
#
# Every stage writes a checkpoint, a log and `best.npz` into its own folder of the run
# (`stage1/`, `stage2_<ablation>/`, `bc/`). In the small run stage 1 and BC learn with
# lr = 3e-3 and stage 2 with 1e-2: at these step counts they train faster than the command's default.

# %%
print(inspect.getsource(commands.dataset_run))

# %%
t0 = time.process_time()
if FULL:
    cli.main(["run", "--data", str(DATA_DIR), "--run", str(RUN_DIR)])
    settings = ex.RunSettings()
else:
    settings = SETTINGS
    config = model.GoIRLConfig.named(model.RUN_CONFIG)
    RUN_DIR.mkdir(parents=True, exist_ok=True)
    (RUN_DIR / "config.json").write_text(config.to_json())
    with threadpool_limits(1):
        data = {}
        for split in ("train", "val", "test"):
            scenes, kept, skipped = ex.prepare(ex.load_split_scenarios(DATA_DIR, split), config)
            print(f"{split}: kept {len(scenes)} scenes, skipped {skipped}")
            data[split] = (scenes, kept)
        (train, _), (val, _), (test, test_scenarios) = data["train"], data["val"], data["test"]
        params1 = ex.train_stage1(train, val, config, RUN_DIR, settings, progress=False)
        cache = ex.Stage1Memo(params1, train, config, settings.batch_size)     # shared by every ablation
        val_cache = ex.Stage1Memo(params1, val[:settings.n_val], config)
        for ablation in settings.ablations:
            ex.train_stage2(params1, train, val, config, RUN_DIR, dataclasses.replace(settings, lr=1e-2),
                            ablation, cache, val_cache, progress=False)
        ex.train_bc(train, val, config, RUN_DIR, settings, progress=False)
        t_eval = time.process_time()
        rows, preds = ex.evaluate_all(RUN_DIR, config, train, test, settings, progress=False,
                                      test_scenarios=test_scenarios)
        barricade, examples = barricade_experiment(RUN_DIR, config, test_scenarios, test, settings,
                                                   limit=settings.n_barricade, train_scenes=train)
        meta = {"command": "tutorials/06_dataset_run.py (small settings)", "n_train": len(train),
                "n_test": len(test), "seed": settings.seed, "seconds": round(time.process_time() - t_eval, 1),
                "n_plans_eval": config.stage2.n_plans_eval}
        ex.write_results(RUN_DIR / "results", rows, barricade, meta)
        figures = viz.write_figures(RUN_DIR / "results", test, preds, examples, methods=ex.FIGURE_METHODS)
print(f"run finished in {time.process_time() - t0:.0f} s CPU")
print("\n".join(sorted(str(p.relative_to(RUN_DIR)) for p in RUN_DIR.rglob("*") if p.is_file())))

# %% [markdown]
# ## 3. What the run wrote
#
# ### 3.1 Training curves
#
# Each `log.json` holds the loss of every step and the validation reports; `best.json` the step of
# the kept parameters.

# %%
stages = ["stage1"] + [f"stage2_{a}" for a in settings.ablations] + ["bc"]
fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
for name in stages:
    log = json.loads((RUN_DIR / name / "log.json").read_text())
    best = json.loads((RUN_DIR / name / "best.json").read_text())
    losses = np.array(log["losses"])
    ax = axes[0] if name == "stage1" else axes[2] if name == "bc" else axes[1]
    ax.plot(np.arange(1, len(losses) + 1), losses, label=f"{name} (best at step {best['step']})")
    ax.set_xlabel("step")
    first, last = losses[:3].mean(), losses[-3:].mean()
    print(f"{name:20s} steps {len(losses):4d}  loss first 3 {first:7.2f} -> last 3 {last:7.2f}  "
          f"best validation score {best['score']:.3f} at step {best['step']}")
    assert len(losses) == log["step"] and np.all(np.isfinite(losses))
for ax, title in zip(axes, ("stage 1: MaxEnt NLL", "stage 2: L_P + L_T + L_G + 3 L_cls", "BC: L_T + L_G + 3 L_cls")):
    ax.set_title(title), ax.legend(fontsize=8)
plt.tight_layout()

# %% [markdown]
# ### 3.2 The results table
#
# `results.md` as the run wrote it: one row per method on the test split, with the Argoverse 1
# metrics of Sec. 4.1 (top 6 modes, and minFDE of the most probable mode alone), then the barricade
# experiment. In the small run every model saw a few dozen scenes for tens of steps, so the ordering
# of the rows is not meaningful; constant velocity is a strong baseline on these short 3-s horizons.

# %%
results_dir = RUN_DIR / "results"
result = json.loads((results_dir / "results.json").read_text())
table = (results_dir / "results.md").read_text()
display(Markdown(table))

expected = ["GoIRL", ex.SNAPPED] + [f"GoIRL ({a.replace('_', ' ')})" for a in settings.ablations if a != "full"] + \
           [ex.BC_NAMES["bc"], "nearest neighbour", ex.LANE_ROUTES, "constant velocity (K=6: speed x yaw rate)",
            ex.CV_FIT, "constant velocity (K=1)"]
assert list(result["metrics"]) == expected, list(result["metrics"])
for name in expected:
    assert f"| {name} |" in table, name
    for k in ("k6", "k1"):
        values = result["metrics"][name][k]
        assert set(values) - {"spread"} == {"min_ade", "min_fde", "miss", "brier_min_fde", "brier"}   # + spread6 (k6)
        assert all(np.isfinite(v) and v >= 0 for v in values.values()), (name, k)
        assert 0 <= values["miss"] <= 1 and 0 <= values["brier"] <= 1
        assert values["min_fde"] <= values["brier_min_fde"] + 1e-12
    assert result["metrics"][name]["k6"]["min_fde"] <= result["metrics"][name]["k1"]["min_fde"] + 1e-12
print("barricade:", json.dumps(result["barricade"], indent=1))

# %% [markdown]
# ### 3.3 Figures
#
# `figures/predictions.png`: test scenes (columns; one of each ground-truth manoeuvre first) for the
# methods of `experiments.FIGURE_METHODS` this run trained (rows: GoIRL, BC, lane routes), in the
# Argoverse look (DA lattice grey, lane centerlines with arrows in the direction of travel, history
# orange-red, ground truth magenta, predictions green, darker and thicker the more probable; the
# legend gives each mode's probability, the title the layout and the manoeuvre), each scene zoomed to
# what its panels draw. `figures/barricade.png`: for GoIRL (top) and BC (bottom), test scenes before
# (the block a dashed outline) and after a barricade (red hatching) closes the junction arm the ground
# truth takes. Preprocessing drops the DA nodes inside the barricade, so the feature adaptor leaves zeros
# there: GoIRL sees the change in $\mathcal{C}_{fine}$, hence in its reward map and its plans; BC sees
# it only through its encoder's fused features. The table's last section measures the probability
# mass of predictions that still enter the blocked arm. In this small run both models have learnt
# too little for the difference to show; the full run measures it with better-trained models.

# %%
figure_files = sorted((results_dir / "figures").glob("*.png"))
for path in figure_files:
    print(path.name)
    display(Image(filename=str(path), width=900))
assert (results_dir / "figures" / "predictions.png").exists()
assert result["barricade"]["n_scenes"] == 0 or (results_dir / "figures" / "barricade.png").exists()

# %% [markdown]
# ### 3.4 The kept models predict valid distributions
#
# The `best.npz` files are plain `.npz` parameter dicts (`experiments.load_best`). Reloaded, they
# predict $K = 6$ trajectories per scene whose probabilities are non-negative and sum to one, for
# GoIRL (fused $\mathcal{P}$ of Eq. (11), $L = 600$ plans) and for BC (a softmax over its scores).

# %%
config = model.GoIRLConfig.from_json((RUN_DIR / "config.json").read_text())
probe = ex.prepare(ex.load_split_scenarios(DATA_DIR, "test", limit=8), config)[0]
with threadpool_limits(1):
    params1 = ex.load_best(RUN_DIR / "stage1")
    for ablation in settings.ablations:
        cfg = config.with_ablation(ablation)
        folder = RUN_DIR / f"stage2_{ablation}"
        pred, prob = ex.goirl_predict_all(ex.load_best(folder), ex.Stage1Memo(params1, probe, cfg), probe, cfg)
        assert pred.shape == (len(probe), 6, 30, 2) and np.all(np.isfinite(pred)), ablation
        assert np.all(prob >= 0) and np.allclose(prob.sum(axis=1), 1.0, atol=1e-12), ablation
        print(f"GoIRL {ablation:12s} p of the most probable mode: {prob.max(axis=1).round(2)}")
    pred, prob = ex.bc_predict_all(ex.load_best(RUN_DIR / "bc"), probe, config)
assert np.all(prob >= 0) and np.allclose(prob.sum(axis=1), 1.0, atol=1e-12) and np.all(np.isfinite(pred))
print(f"BC                 p of the most probable mode: {prob.max(axis=1).round(2)}")
print(f"notebook CPU time so far: {time.process_time() - t_start:.0f} s")

# %% [markdown]
# ### 3.5 The same models on a real window
#
# Nothing in the pipeline is specific to the synthetic data: a window cut from a real Argoverse 2
# sensor log (tutorial 02, section 6; `goirl_ref.scene.av2_sensor.load_sensor_log`) goes through the
# same `experiments.prepare` and the same predictors. Below: the window of the first committed log
# whose focal vehicle travels farthest, with GoIRL's six modes (this small run's model, trained on
# synthetic traffic only) beside constant velocity (K = 6), and each one's minFDE6 on this window, in
# the agent frame.
# One window is an anecdote: `python -m goirl_ref evaluate-real` scores a run on every window of
# both logs (the real-track tables of [docs/results.md](../docs/results.md#the-scaled-down-dataset-run)). The logs are
# in `toy_data/argoverse2/sensor_logs/` (Argoverse 2 data by Argo AI, CC BY-NC-SA 4.0).

# %%
from goirl_ref.baselines import constant_velocity_multimodal
from goirl_ref.metrics import forecasting_metrics
from goirl_ref.scene.av2_sensor import load_sensor_log, log_folders
from goirl_ref.scene.av2_toy_data import SENSOR_LOGS_DIR

real_logs = log_folders(SENSOR_LOGS_DIR)
windows = load_sensor_log(real_logs[0], n_observed=20, n_future=30, stride=50)
real_scenes, real_kept, real_skipped = ex.prepare(windows, config)
travel = [np.linalg.norm(s.focal_future[29]) for s in real_scenes]
pick = int(np.argmax(travel))
scene = real_scenes[pick]
cfg = config.with_ablation("full")
with threadpool_limits(1):
    pred_g, prob_g = ex.goirl_predict_all(ex.load_best(RUN_DIR / "stage2_full"),
                                          ex.Stage1Memo(params1, [scene], cfg), [scene], cfg)
pred_c, prob_c = constant_velocity_multimodal(scene.agent_history[None, 0], 30,
                                              valid=scene.agent_history_valid[None, 0])
gt = scene.focal_future[None, :30]
fig, axes = plt.subplots(1, 2, figsize=(13, 7.5))
for ax, (name, pred, prob) in zip(axes, [("GoIRL (this small run)", pred_g, prob_g), ("CV-6", pred_c, prob_c)]):
    fde = forecasting_metrics(pred, prob, gt, k=6)["min_fde"][0]
    viz.plot_prediction_scene(scene, pred[0], prob[0], ax=ax, ground_truth=gt[0], method=f"{name}: minFDE6 {fde:.2f} m")
    print(f"{name:24s} minFDE6 on this window {fde:.2f} m")
    assert np.isfinite(fde) and np.allclose(prob.sum(axis=1), 1.0)
plt.show()
print(f"{len(windows)} windows of log {real_logs[0].name[:8]} at stride 50, {len(real_scenes)} kept "
      f"(skipped: {real_skipped}); the focal vehicle travels {travel[pick]:.1f} m")

# %% [markdown]
# ## 4. The full run
#
# To run the real thing (1200 steps per stage: on the order of an hour on 2 cores, the dataset a few
# minutes; [docs/results.md](../docs/results.md#the-scaled-down-dataset-run) records its runs' step times):
#
# ```bash
# cd <repository>
# python -m goirl_ref generate --out data/synthetic --seed 0
# python -m goirl_ref run --data data/synthetic --run runs/dataset
# ```
#
# or `GOIRL_FULL_RUN=1 python tutorials/render.py 06_` to run them from this notebook. The results
# land in `runs/dataset/results/` (results.json, results.md, figures/); checkpoints and logs in
# `runs/dataset/stage1/`, `stage2_<ablation>/`, `bc/` and `bc_grid/`; `python -m goirl_ref checkpoint --run RUN --data
# DATA` copies GoIRL of a finished run into a checkpoint folder like `toy_data/checkpoint`. `--av2-dir`
# takes real Argoverse 2 scenario folders instead of `--data`. The cell below only reads: it shows a
# finished full run if there is one.

# %%
if (FULL_RESULTS / "results.json").exists():
    full = json.loads((FULL_RESULTS / "results.json").read_text())
    print("full run:", full["meta"])
    display(Markdown((FULL_RESULTS / "results.md").read_text()))
    for path in sorted((FULL_RESULTS / "figures").glob("*.png")):
        display(Image(filename=str(path), width=900))
    for name, r in full["metrics"].items():
        assert all(np.isfinite(v) for v in r["k6"].values()), name
else:
    print(f"no finished full run at {FULL_RESULTS.relative_to(ROOT)}/results.json: run the two commands above")
