"""The barricade experiment (paper Fig. 1 / 5, App. C.1) on a trained run: does a model move its
predictions off an exit arm that becomes undrivable at test time?

All barricade geometry lives in ``scene.barricade`` (routes, divergence point, the exit-arm block,
``barricade_measures``); the junction-heavy top-up set in ``scene.barricade_data``; the stage-1 reward
probe in ``reward_probe``. This module runs GoIRL, both BCs, lane routes, CV-6 and CV-6 with its grid
fit on train on the qualifying scenes before and after blocking; ``experiments.reports.barricade_table``
formats the summary.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from goirl_ref import model
from goirl_ref.baselines import constant_velocity_multimodal, lane_route_multimodal
from goirl_ref.experiments.data import Stage1Memo, prepare
from goirl_ref.experiments.evaluation import BC_NAMES, CV_FIT, LANE_ROUTES, fit_cv_grid, goirl_predict_all
from goirl_ref.experiments.training import RunSettings, bc_grid_predict_all, bc_predict_all, load_best
from goirl_ref.reward_probe import reward_ordering
from goirl_ref.scene.barricade import barricade_case, barricade_measures, block
from goirl_ref.scene.barricade_data import junction_barricade_set
from goirl_ref.scene.preprocess import preprocess

# the generated top-up scenes are one fixed set, whatever the training seed, so a spread over training
# seeds is the spread of training alone
TOP_UP_SEED = 0


def _barricade_cases(config, test_scenarios, test_scenes, limit, seed, top_up):
    """(scenario, scene, BarricadeCase) triples: the qualifying test scenes, topped up from
    ``junction_barricade_set(seed)`` to ``limit`` when ``top_up``; and the counts."""
    chosen, counts = [], {"tried": 0, "reasons": {}}
    for scenario, scene in zip(test_scenarios, test_scenes):
        if len(chosen) >= limit:
            break
        case, why = barricade_case(scenario)
        counts["tried"] += 1
        counts["reasons"][why] = counts["reasons"].get(why, 0) + 1
        if case is not None:
            chosen.append((scenario, scene, case))
    counts["own"] = len(chosen)
    if top_up and len(chosen) < limit:
        extra, cases, generated = junction_barricade_set(limit - len(chosen), seed=seed)
        scenes, kept, _ = prepare(extra, config)
        by_id = {id(s): c for s, c in zip(extra, cases)}
        chosen += [(s, scene, by_id[id(s)]) for s, scene in zip(kept, scenes)]
        counts["generated"] = generated
    return chosen, counts


def _goirl_method(params2, memos, config, seed, n_plans):
    """GoIRL on the "before" / "after" scenes: tag, scenes -> (pred, prob, plans, plan lengths), the stage-1
    outputs from ``memos[tag]``."""
    def goirl(tag, scenes):
        memo = memos[tag]
        pred, prob = goirl_predict_all(params2, memo, scenes, config, seed=seed)
        _, plans, lengths = model.sample_from_policy(memo.all(), config, np.random.default_rng([seed, 9]), n_plans)
        return pred, prob, plans, lengths
    return goirl


def barricade_experiment(run_dir, config, test_scenarios, test_scenes, settings: RunSettings, limit=60,
                         top_up=True, train_scenes=None, pretrained=None):
    """Paper Fig. 1/5, App. C.1: block the exit arm each qualifying test ground truth takes, at test time.

    Scenes: the test scenes that qualify (``scene.barricade.barricade_case``: the block starts where the
    truth's lane route has left the others and spans its exit arm; another route stays free), topped
    up to ``limit`` with generated junction scenes (``junction_barricade_set(TOP_UP_SEED)``) unless
    ``top_up`` is False. For GoIRL, the two BCs (``experiments.BC_NAMES``; GoIRL and the grid BC read
    the stage-1 outputs recomputed on the blocked scene), lane routes (``lane_route_multimodal`` on the
    blocked Scenario: it drops routes whose centerline enters the block while another route stays
    drivable), CV-6 (``constant_velocity_multimodal``, which cannot react) and, given ``train_scenes``,
    CV-6 with its grid fit on them (``experiments.fit_cv_grid``, which cannot react either), before and
    after blocking (``barricade_measures``, agent frame): the mass of predicted trajectories entering
    the block, the mass on the remaining routes and, for GoIRL, the share of sampled plans
    (L = ``n_plans_eval``) with a cell centre inside the block. ``pretrained``: {name: (params1, params2)}
    of GoIRL models trained elsewhere with ``config``, measured first, as GoIRL is.
    Returns (summary dict, examples for figures)."""
    run_dir = Path(run_dir)
    chosen, counts = _barricade_cases(config, test_scenarios, test_scenes, limit, TOP_UP_SEED, top_up)
    if not chosen:
        return {"n_scenes": 0, "counts": counts}, []
    before = [c[1] for c in chosen]
    scenarios = {"before": [s for s, _, _ in chosen], "after": [block(s, c.polygon) for s, _, c in chosen]}
    after = [preprocess(s, config.preprocess) for s in scenarios["after"]]
    regions = [scene.to_agent_frame(c.polygon) for scene, (_, _, c) in zip(before, chosen)]
    routes = [([scene.to_agent_frame(r.points) for r, b in zip(c.routes, c.blocked) if not b],
               [scene.to_agent_frame(r.points) for r, b in zip(c.routes, c.blocked) if b], c.divergence_s)
              for scene, (_, _, c) in zip(before, chosen)]
    removed = [len(b.da_nodes) - len(a.da_nodes) for b, a in zip(before, after)]
    out = {"n_scenes": len(chosen), "counts": counts, "da_nodes_removed_mean": float(np.mean(removed)),
           "decision_time_mean": float(np.mean([c.decision_time for _, _, c in chosen]))}
    examples = {"regions": regions, "before": before, "after": after}
    t_f, L = config.stage2.t_f, config.stage2.n_plans_eval
    methods = {}
    for name, (own1, own2) in (pretrained or {}).items():
        own = {"before": Stage1Memo(own1, before, config), "after": Stage1Memo(own1, after, config)}
        methods[name] = _goirl_method(own2, own, config, settings.seed, L)
    if (run_dir / "stage1" / "best.npz").exists():
        # stage 1 runs once per scene set (lazily): its outputs feed GoIRL, the grid BC and the reward probe
        params1 = load_best(run_dir / "stage1")
        memos = {"before": Stage1Memo(params1, before, config), "after": Stage1Memo(params1, after, config)}
    if (run_dir / "stage2_full" / "best.npz").exists():
        methods["GoIRL"] = _goirl_method(load_best(run_dir / "stage2_full"), memos, config, settings.seed, L)
        out["reward_ordering"] = reward_ordering(params1, before, config, after, regions,
                                                 rewards=(memos["before"].all()["reward"], memos["after"].all()["reward"]))
    if (run_dir / "bc" / "best.npz").exists():
        params_bc = load_best(run_dir / "bc")
        methods[BC_NAMES["bc"]] = lambda tag, scenes: bc_predict_all(params_bc, scenes, config) + (None, None)
    if (run_dir / "bc_grid" / "best.npz").exists():
        params_grid = load_best(run_dir / "bc_grid")
        methods[BC_NAMES["bc_grid"]] = lambda tag, scenes: (bc_grid_predict_all(params_grid, memos[tag], config)
                                                            + (None, None))

    def cv6(tag, scenes):
        valid = np.stack([s.agent_history_valid[0] for s in scenes])
        return constant_velocity_multimodal(model.focal_history(scenes), t_f, valid=valid) + (None, None)
    methods["CV-6"] = cv6
    methods[LANE_ROUTES] = lambda tag, scenes: lane_route_multimodal(scenarios[tag], scenes, t_f) + (None, None)
    if train_scenes is not None:
        fitted = fit_cv_grid(train_scenes, t_f)
        methods[CV_FIT] = lambda tag, scenes: fitted.predict(model.focal_history(scenes), t_f, valid=np.stack(
            [s.agent_history_valid[0] for s in scenes])) + (None, None)
    coarse = before[0].coarse_grid
    for name, fn in methods.items():
        row = {}
        for tag, scenes in (("before", before), ("after", after)):
            pred, prob, plans, lengths = fn(tag, scenes)
            m = [barricade_measures(pred[i], prob[i], regions[i], *routes[i],
                                    plans=None if plans is None else plans[i],
                                    plan_lengths=None if plans is None else lengths[i], coarse_grid=coarse)
                 for i in range(len(scenes))]
            for key in m[0]:
                row[f"{key}_{tag}"] = float(np.mean([x[key] for x in m]))
            examples.setdefault(name, ())
            examples[name] = examples[name] + (pred, prob)
        row["mass_before"], row["mass_after"] = row["mass_entering_before"], row["mass_entering_after"]
        # no mass entered before: nothing to drop (not a 100 % drop)
        row["relative_drop"] = float(1 - row["mass_after"] / row["mass_before"]) if row["mass_before"] > 0 else 0.0
        out[name] = row
    return out, examples


