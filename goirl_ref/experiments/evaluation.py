"""Evaluation on the test scenes: every trained model of a run and the baselines, scored at K = 6 and
K = 1 and per scene (``evaluate_all``), under the row names every table and figure uses."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from goirl_ref import model
from goirl_ref.baselines import (
    FittedConstantVelocity, NearestNeighbour, constant_velocity, constant_velocity_multimodal, lane_route_multimodal,
    snap_to_lane_routes,
)
from goirl_ref.experiments.data import Stage1Memo, _grids
from goirl_ref.experiments.training import (RunSettings, bc_grid_predict_all, bc_predict_all, load_best,
                                            training_record)
from goirl_ref.metrics import forecasting_metrics, mode_spread, per_scene_metrics, summarize
from goirl_ref.scene.cache import summaries

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover
    def tqdm(x, **_):
        return x


# the two behaviour-cloning baselines (``goirl_ref.bc``) by run folder, as every table names them
BC_NAMES = {"bc": "BC (agent feature, from scratch)", "bc_grid": "BC (stage-1 grid features, frozen encoder)"}


def goirl_predict_all(params2, cache: Stage1Memo, scenes, config, seed=0, batch_size=8, n_plans=None,
                      progress=False):
    """GoIRL predictions for every scene, ``batch_size`` scenes per call, from the stage-1 memo of ``scenes``."""
    preds, probs, grids = [], [], _grids(scenes)
    for i in tqdm(range(0, len(scenes), batch_size), desc="GoIRL predict", disable=not progress):
        rng = np.random.default_rng([seed, i])
        pred, prob, _ = model.predict_from_stage1(params2, cache.rows(slice(i, i + batch_size)), grids,
                                                  config, rng, n_plans)
        preds.append(pred)
        probs.append(prob)
    return np.concatenate(preds), np.concatenate(probs)


def demonstration_fde_all(params2, cache: Stage1Memo, gt, grids, config, batch_size=64) -> dict:
    """``model.demonstration_fde`` of every scene of the stage-1 memo ``cache``, ``batch_size`` scenes per
    call (only one batch of stage-1 outputs in memory): the batch means weighted by batch size (up to
    ``batch_size`` scenes: the one call's result as it is)."""
    n = len(cache.scenes)
    parts = [(min(batch_size, n - i), model.demonstration_fde(params2, cache.rows(slice(i, i + batch_size)),
                                                              gt[i:i + batch_size], grids, config))
             for i in range(0, n, batch_size)]
    if len(parts) == 1:
        return parts[0][1]
    return {k: float(sum(size * part[k] for size, part in parts) / n) for k in parts[0][1]}



def _both_k(pred, prob, gt) -> dict:
    return {"k6": {**summarize(forecasting_metrics(pred, prob, gt, k=6)), "spread": float(mode_spread(pred, prob).mean())},
            "k1": summarize(forecasting_metrics(pred, prob, gt, k=1))}


LANE_ROUTES = "lane routes (K=6: routes x speeds)"              # baselines.lane_route_multimodal
CV_FIT = "constant velocity (K=6, grid fit on train)"           # baselines.FittedConstantVelocity
SNAPPED = "GoIRL, modes snapped to lane routes"                 # baselines.snap_to_lane_routes, no training
# the rows of figures/predictions.png (viz.write_figures): the learnt policy, the two imitation baselines
# and the map-aware rule-based one, so a reader compares GoIRL with what it is measured against
FIGURE_METHODS = ("GoIRL", *BC_NAMES.values(), LANE_ROUTES)


def fit_cv_grid(train_scenes, t_f: int) -> FittedConstantVelocity:
    """CV-6 with its speed x yaw-rate grid fitted on the training scenes' focal futures."""
    train_scenes = summaries(train_scenes)
    valid = np.stack([s.agent_history_valid[0] for s in train_scenes])
    future, _ = model.focal_future(train_scenes, t_f)
    return FittedConstantVelocity().fit(model.focal_history(train_scenes), future, valid=valid)


def _goirl_row(params2, cache: Stage1Memo, test_scenes, gt, config, seed, progress):
    """(row with "k6", "k1", "demo"; (pred, prob)) of one GoIRL decoder on the stage-1 memo of ``test_scenes``."""
    pred, prob = goirl_predict_all(params2, cache, test_scenes, config, seed=seed, progress=progress)
    row = _both_k(pred, prob, gt)
    row["demo"] = demonstration_fde_all(params2, cache, gt, _grids(test_scenes), config)
    return row, (pred, prob)


def evaluate_all(run_dir, config, train_scenes, test_scenes, settings: RunSettings, progress=True, *,
                 test_scenarios, pretrained=None):
    """Metrics of every trained GoIRL variant, GoIRL with its modes snapped to the lane routes
    (``SNAPPED``), both BCs (``BC_NAMES``), nearest neighbour, lane routes and constant velocity (fixed
    and fitted grid, K = 1) on the test scenes; ``test_scenarios`` are the
    raw Scenarios behind ``test_scenes`` (``prepare``'s kept list), which the lane routes read.
    ``pretrained``: {name: (params1, params2)} of GoIRL models trained elsewhere with ``config`` (e.g.
    ``checkpoint.load_pretrained``), scored first, so they lead the table and the figures.
    Returns (rows {method: {"k6": ..., "k1": ..., "per_scene": ...}}, predictions {method: (pred, prob)});
    ``per_scene`` holds the test scenes' ``scenario_id`` list and ``metrics.per_scene_metrics``; the rows
    of trained methods also hold ``training`` (``training_record``)."""
    run_dir = Path(run_dir)
    t_f = config.stage2.t_f
    test_heads, train_heads = summaries(test_scenes), summaries(train_scenes)    # SceneCache: nothing loaded
    gt, _ = model.focal_future(test_heads, t_f)
    hist = model.focal_history(test_heads)
    hist_valid = np.stack([s.agent_history_valid[0] for s in test_heads])
    rows, preds = {}, {}
    for name, (params1, params2) in (pretrained or {}).items():
        cache = Stage1Memo(params1, test_scenes, config).fill(progress=progress)
        rows[name], preds[name] = _goirl_row(params2, cache, test_scenes, gt, config, settings.seed, progress)
    params1 = load_best(run_dir / "stage1")
    cache = Stage1Memo(params1, test_scenes, config).fill(progress=progress)
    for ablation in settings.ablations:
        folder = run_dir / f"stage2_{ablation}"
        if not (folder / "best.npz").exists():
            continue
        cfg, params2 = config.with_ablation(ablation), load_best(folder)
        name = "GoIRL" if ablation == "full" else f"GoIRL ({ablation.replace('_', ' ')})"
        rows[name], preds[name] = _goirl_row(params2, cache, test_scenes, gt, cfg, settings.seed, progress)
        rows[name]["training"] = training_record(folder)
        if ablation == "full":                        # the same modes on the lane centerlines: error across the road
            pred, prob = preds[name]
            snapped = snap_to_lane_routes(pred, test_scenarios, test_scenes)
            rows[SNAPPED], preds[SNAPPED] = _both_k(snapped, prob, gt), (snapped, prob)
    for folder, name in BC_NAMES.items():
        if (run_dir / folder / "best.npz").exists():
            params = load_best(run_dir / folder)
            pred, prob = (bc_predict_all(params, test_scenes, config) if folder == "bc"
                          else bc_grid_predict_all(params, cache, config))
            rows[name], preds[name] = _both_k(pred, prob, gt), (pred, prob)
            rows[name]["training"] = training_record(run_dir / folder)
    train_hist = model.focal_history(train_heads)
    train_valid = np.stack([s.agent_history_valid[0] for s in train_heads])
    train_fut, _ = model.focal_future(train_heads, t_f)
    knn = NearestNeighbour().fit(train_hist, train_fut, valid=train_valid)
    pred, prob = knn.predict(hist, t_f, k=6, valid=hist_valid)
    rows["nearest neighbour"], preds["nearest neighbour"] = _both_k(pred, prob, gt), (pred, prob)
    routes = [lane_route_multimodal(test_scenarios[i:i + 64], test_scenes[i:i + 64], t_f)   # 64 scenes loaded
              for i in range(0, len(test_scenes), 64)]
    pred, prob = np.concatenate([r[0] for r in routes]), np.concatenate([r[1] for r in routes])
    rows[LANE_ROUTES], preds[LANE_ROUTES] = _both_k(pred, prob, gt), (pred, prob)
    pred, prob = constant_velocity_multimodal(hist, t_f, valid=hist_valid)
    rows["constant velocity (K=6: speed x yaw rate)"] = _both_k(pred, prob, gt)
    preds["constant velocity (K=6: speed x yaw rate)"] = (pred, prob)
    pred, prob = fit_cv_grid(train_scenes, t_f).predict(hist, t_f, valid=hist_valid)
    rows[CV_FIT], preds[CV_FIT] = _both_k(pred, prob, gt), (pred, prob)
    pred, prob = constant_velocity(hist, t_f, valid=hist_valid)
    rows["constant velocity (K=1)"], preds["constant velocity (K=1)"] = _both_k(pred, prob, gt), (pred, prob)
    ids = [s.scenario_id for s in test_heads]
    for name, (pred, prob) in preds.items():          # per-scene values for the paired bootstrap (write_results)
        rows[name]["per_scene"] = {"scenario_id": ids, **per_scene_metrics(pred, prob, gt)}
    return rows, preds

