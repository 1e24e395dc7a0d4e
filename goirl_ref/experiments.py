"""The paper's experiments in miniature: training both stages, baselines, ablations, the barricade.

Everything a command of ``python -m goirl_ref`` runs lives here; ``model.py`` holds the maths.

Run folder layout (all resumable: a rerun skips or continues what is there)::

    <run>/config.json                 GoIRLConfig + run settings
    <run>/stage1/                     checkpoint.npz, log.json, best.npz (picked by validation NLL)
    <run>/stage2_<ablation>/          the same for each decoder variant (Table 4), best by val brier-minFDE6
    <run>/bc/                         behaviour cloning, best by val brier-minFDE6
    <run>/results/                    results.json, results.md, figures/*.png

"Picked by validation": every ``validate_every`` steps the model is scored on the validation split and
the best parameters so far are kept in ``best.npz``; the test split is only read by ``evaluate``.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from goirl_ref import model, nn
from goirl_ref.baselines import NearestNeighbour, constant_velocity, constant_velocity_multimodal
from goirl_ref.encoder.stage1 import collate, stage1_loss, stage1_validation
from goirl_ref.metrics import forecasting_metrics, metric_table, summarize
from goirl_ref.reward_probe import ordering_table, reward_ordering
from goirl_ref.scene.barricade import barricade_case, barricade_measures, block
from goirl_ref.scene.barricade_data import junction_barricade_set
from goirl_ref.scene.preprocess import preprocess
from goirl_ref.scene.scenario import load_scenario_npz
from goirl_ref.train import epoch_order, train_loop

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover
    def tqdm(x, **_):
        return x


@dataclass(frozen=True)
class RunSettings:
    """Sizes of a training run (the numbers the CLI's flags set)."""
    stage1_steps: int = 250
    stage2_steps: int = 300
    bc_steps: int = 250
    batch_size: int = 4
    lr: float = 2e-3
    weight_decay: float = 1e-4
    validate_every: int = 50
    checkpoint_every: int = 25
    n_val: int = 64             # validation scenes used for model picking
    seed: int = 0
    ablations: tuple = tuple(model.ABLATIONS)


# ------------------------------------------------------------------------------------------- data

def load_split(data_dir=None, split="train", av2_dir=None, limit=None) -> list:
    """Scenarios of one split: ``<data_dir>/<split>/*.npz`` (generated) or ``<av2_dir>/<split>/*/``
    (real Argoverse 2 scenario folders). Raises ValueError when the folder is missing or empty."""
    if av2_dir is not None:
        from goirl_ref.scene.av2 import load_scenario
        folder = Path(av2_dir) / split
        items = sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []
        reader = load_scenario
    else:
        folder = Path(data_dir) / split
        items = sorted(folder.glob("*.npz")) if folder.is_dir() else []
        reader = load_scenario_npz
    if not items:
        raise ValueError(f"load_split: no scenarios in {folder} (generate them with `python -m goirl_ref "
                         f"generate --out {data_dir}` or pass --av2-dir)")
    return [reader(p) for p in items[:limit]]


def prepare(scenarios, config: model.GoIRLConfig):
    """Preprocess scenarios; keep those with a fully observed future of t_f steps whose focal agent
    is on the grid. Returns (scenes, kept scenarios, skipped: dict reason -> count)."""
    scenes, kept, skipped = [], [], {}
    t_f = config.stage2.t_f
    for scenario in scenarios:
        try:
            scene = preprocess(scenario, config.preprocess)
        except ValueError as exc:
            reason = str(exc).split(":")[0][:60]
            skipped[reason] = skipped.get(reason, 0) + 1
            continue
        if len(scene.focal_future_valid) < t_f or not np.all(scene.focal_future_valid[:t_f]):
            skipped["future not fully observed"] = skipped.get("future not fully observed", 0) + 1
            continue
        scenes.append(scene)
        kept.append(scenario)
    return scenes, kept, skipped


def _grids(scenes):
    return scenes[0].coarse_grid, scenes[0].fine_grid


def stage1_cache(params1, scenes, config, batch_size=8, progress=False) -> dict:
    """Frozen stage-1 outputs for every scene, stacked: {key: (N, ...)} (``model.stage1_outputs``)."""
    parts = []
    for i in tqdm(range(0, len(scenes), batch_size), desc="stage-1 outputs", disable=not progress):
        parts.append(model.stage1_outputs(params1, scenes[i:i + batch_size], config))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _rows(cache: dict, idx) -> dict:
    return {k: v[idx] for k, v in cache.items()}


class Stage1Memo:
    """Stage-1 outputs computed on first use and kept: ``rows(idx)`` -> the dict ``_rows`` gives.

    Stage 1 is frozen during stage 2, and every ablation visits the scenes in the same order, so
    a long split is only encoded for the scenes the steps actually draw (each at most once)."""

    def __init__(self, params1, scenes, config):
        self.params1, self.scenes, self.config, self.done = params1, scenes, config, {}

    def rows(self, idx) -> dict:
        idx = np.atleast_1d(np.arange(len(self.scenes))[idx])
        missing = [int(i) for i in dict.fromkeys(idx.tolist()) if int(i) not in self.done]
        if missing:
            out = model.stage1_outputs(self.params1, [self.scenes[i] for i in missing], self.config)
            for j, i in enumerate(missing):
                self.done[i] = {k: v[j] for k, v in out.items()}
        return {k: np.stack([self.done[int(i)][k] for i in idx]) for k in self.done[int(idx[0])]}


# --------------------------------------------------------------------------------------- training

def _keep_best(run_dir: Path, params: dict, score: float, step: int) -> dict:
    """Save ``params`` to best.npz when ``score`` beats the stored best (lower is better)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    meta_path = run_dir / "best.json"
    best = json.loads(meta_path.read_text()) if meta_path.exists() else None
    if best is None or score < best["score"]:
        nn.save_npz(run_dir / "best.npz", params)
        meta_path.write_text(json.dumps({"score": score, "step": step}))
        return {"best": True}
    return {"best": False}


def load_best(run_dir) -> dict:
    run_dir = Path(run_dir)
    path = run_dir / "best.npz" if (run_dir / "best.npz").exists() else None
    if path is None:
        raise ValueError(f"{run_dir}: no best.npz (train this stage first)")
    return nn.load_npz(path)


def _optimizer(params, settings):
    return nn.AdamW(params, lr=settings.lr, weight_decay=settings.weight_decay)


def train_stage1(scenes, val_scenes, config, run_dir, settings: RunSettings, progress=True) -> dict:
    run_dir = Path(run_dir) / "stage1"
    params = model.init_goirl(np.random.default_rng([settings.seed, 1]), config)[0]
    val_batches = [collate(val_scenes[i:i + 8]) for i in range(0, min(len(val_scenes), settings.n_val), 8)]
    counter = {"step": len(log_steps(run_dir))}

    def loss_and_grads(p, idx):
        counter["step"] += 1
        loss, grads, _ = stage1_loss(p, collate([scenes[i] for i in idx]), config.stage1)
        return loss, grads

    def validate(p):
        report = stage1_validation(p, val_batches, config.stage1)
        return {**report, **_keep_best(run_dir, p, report["nll"], counter["step"])}

    train_loop(loss_and_grads, lambda s: epoch_order(len(scenes), s, settings.batch_size, settings.seed),
               params, _optimizer(params, settings), settings.stage1_steps, run_dir,
               validate=validate, validate_every=settings.validate_every, checkpoint_every=settings.checkpoint_every,
               config={"stage": 1, **asdict(settings)}, progress=progress, desc="stage 1")
    return load_best(run_dir)


def log_steps(run_dir: Path) -> list:
    path = Path(run_dir) / "log.json"
    return json.loads(path.read_text()).get("losses", []) if path.exists() else []


def _val_metrics(pred, prob, gt) -> dict:
    """K = 6 validation metrics (``min_ade6``, ``min_fde6``, ``mr6``, ``brier_min_fde6``)."""
    s = summarize(forecasting_metrics(pred, prob, gt, k=6))
    return {"min_ade6": s["min_ade"], "min_fde6": s["min_fde"], "mr6": s["miss"],
            "brier_min_fde6": s["brier_min_fde"]}


def train_stage2(params1, scenes, val_scenes, config, run_dir, settings: RunSettings, ablation="full",
                 cache=None, val_cache=None, progress=True) -> dict:
    cfg = config.with_ablation(ablation)
    run_dir = Path(run_dir) / f"stage2_{ablation}"
    params = model.init_goirl(np.random.default_rng([settings.seed, 2]), cfg)[1]
    cache = Stage1Memo(params1, scenes, cfg) if cache is None else cache
    rows = cache.rows if isinstance(cache, Stage1Memo) else (lambda idx: _rows(cache, idx))
    val_scenes = val_scenes[:settings.n_val]
    val_cache = stage1_cache(params1, val_scenes, cfg) if val_cache is None else val_cache
    gt, _ = model.focal_future(scenes, cfg.stage2.t_f)
    val_gt, _ = model.focal_future(val_scenes, cfg.stage2.t_f)
    grids = _grids(scenes)
    counter = {"step": len(log_steps(run_dir))}

    def loss_and_grads(p, idx):
        rng = np.random.default_rng([settings.seed, 20, counter["step"]])    # plans depend on the step only
        counter["step"] += 1
        loss, _, grads = model.stage2_loss_and_grads(p, rows(idx), gt[idx], grids, cfg, rng)
        return loss, grads

    def validate(p):
        pred, prob, _ = model.predict_from_stage1(p, val_cache, grids, cfg, np.random.default_rng(7),
                                                  n_plans=min(cfg.stage2.n_plans_eval, 200))
        report = _val_metrics(pred, prob, val_gt)
        return {**report, **_keep_best(run_dir, p, report["brier_min_fde6"], counter["step"])}

    train_loop(loss_and_grads, lambda s: epoch_order(len(scenes), s, settings.batch_size, settings.seed + 2),
               params, _optimizer(params, settings), settings.stage2_steps, run_dir,
               validate=validate, validate_every=settings.validate_every, checkpoint_every=settings.checkpoint_every,
               config={"stage": 2, "ablation": ablation, **asdict(settings)}, progress=progress,
               desc=f"stage 2 ({ablation})")
    return load_best(run_dir)


def train_bc(scenes, val_scenes, config, run_dir, settings: RunSettings, progress=True) -> dict:
    run_dir = Path(run_dir) / "bc"
    params = model.init_bc(np.random.default_rng([settings.seed, 3]), config)
    val_scenes = val_scenes[:settings.n_val]
    val_gt, _ = model.focal_future(val_scenes, config.stage2.t_f)
    counter = {"step": len(log_steps(run_dir))}

    def loss_and_grads(p, idx):
        counter["step"] += 1
        loss, _, grads = model.bc_loss_and_grads(p, [scenes[i] for i in idx], config)
        return loss, grads

    def validate(p):
        pred, prob = bc_predict_all(p, val_scenes, config)
        report = _val_metrics(pred, prob, val_gt)
        return {**report, **_keep_best(run_dir, p, report["brier_min_fde6"], counter["step"])}

    train_loop(loss_and_grads, lambda s: epoch_order(len(scenes), s, settings.batch_size, settings.seed + 3),
               params, _optimizer(params, settings), settings.bc_steps, run_dir,
               validate=validate, validate_every=settings.validate_every, checkpoint_every=settings.checkpoint_every,
               config={"stage": "bc", **asdict(settings)}, progress=progress, desc="BC")
    return load_best(run_dir)


def bc_predict_all(params, scenes, config, batch_size=8):
    out = [model.bc_predict(params, scenes[i:i + batch_size], config) for i in range(0, len(scenes), batch_size)]
    return np.concatenate([o[0] for o in out]), np.concatenate([o[1] for o in out])


def goirl_predict_all(params2, cache, scenes, config, seed=0, batch_size=8, n_plans=None, progress=False):
    preds, probs = [], []
    for i in tqdm(range(0, len(scenes), batch_size), desc="GoIRL predict", disable=not progress):
        rng = np.random.default_rng([seed, i])
        pred, prob, _ = model.predict_from_stage1(params2, _rows(cache, slice(i, i + batch_size)), _grids(scenes),
                                                  config, rng, n_plans)
        preds.append(pred)
        probs.append(prob)
    return np.concatenate(preds), np.concatenate(probs)


# ------------------------------------------------------------------------------------- evaluation

def _both_k(pred, prob, gt) -> dict:
    return {"k6": summarize(forecasting_metrics(pred, prob, gt, k=6)),
            "k1": summarize(forecasting_metrics(pred, prob, gt, k=1))}


def evaluate_all(run_dir, config, train_scenes, test_scenes, settings: RunSettings, progress=True):
    """Metrics of every trained GoIRL variant, BC, nearest neighbour and constant velocity on the
    test scenes. Returns (rows {method: {"k6": ..., "k1": ...}}, predictions {method: (pred, prob)})."""
    run_dir = Path(run_dir)
    t_f = config.stage2.t_f
    gt, _ = model.focal_future(test_scenes, t_f)
    hist = model.focal_history(test_scenes)
    hist_valid = np.stack([s.agent_history_valid[0] for s in test_scenes])
    rows, preds = {}, {}
    params1 = load_best(run_dir / "stage1")
    cache = stage1_cache(params1, test_scenes, config, progress=progress)
    for ablation in settings.ablations:
        folder = run_dir / f"stage2_{ablation}"
        if not (folder / "best.npz").exists():
            continue
        cfg = config.with_ablation(ablation)
        pred, prob = goirl_predict_all(load_best(folder), cache, test_scenes, cfg, seed=settings.seed,
                                       progress=progress)
        name = "GoIRL" if ablation == "full" else f"GoIRL ({ablation.replace('_', ' ')})"
        rows[name], preds[name] = _both_k(pred, prob, gt), (pred, prob)
    if (run_dir / "bc" / "best.npz").exists():
        pred, prob = bc_predict_all(load_best(run_dir / "bc"), test_scenes, config)
        rows["BC (same encoder)"], preds["BC (same encoder)"] = _both_k(pred, prob, gt), (pred, prob)
    train_hist = model.focal_history(train_scenes)
    train_valid = np.stack([s.agent_history_valid[0] for s in train_scenes])
    train_fut, _ = model.focal_future(train_scenes, t_f)
    knn = NearestNeighbour().fit(train_hist, train_fut, valid=train_valid)
    pred, prob = knn.predict(hist, t_f, k=6, valid=hist_valid)
    rows["nearest neighbour"], preds["nearest neighbour"] = _both_k(pred, prob, gt), (pred, prob)
    pred, prob = constant_velocity_multimodal(hist, t_f, valid=hist_valid)
    rows["constant velocity (K=6: speed x yaw rate)"] = _both_k(pred, prob, gt)
    preds["constant velocity (K=6: speed x yaw rate)"] = (pred, prob)
    pred, prob = constant_velocity(hist, t_f, valid=hist_valid)
    rows["constant velocity (K=1)"], preds["constant velocity (K=1)"] = _both_k(pred, prob, gt), (pred, prob)
    return rows, preds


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


def barricade_experiment(run_dir, config, test_scenarios, test_scenes, settings: RunSettings, limit=60,
                         top_up=True):
    """Paper Fig. 1/5, App. C.1: block the exit arm each qualifying test ground truth takes, at test time.

    Scenes: the test scenes that qualify (``scene.barricade.barricade_case``: the block starts where the
    truth's lane route has left the others and spans its exit arm; another route stays free), topped
    up to ``limit`` with generated junction scenes (``junction_barricade_set(settings.seed)``) unless
    ``top_up`` is False. For GoIRL, BC and CV-6 (``constant_velocity_multimodal``, which cannot react),
    before and after blocking (``barricade_measures``, agent frame): the mass of predicted
    trajectories entering the block, the mass on the remaining routes and, for GoIRL, the share of
    sampled plans (L = ``n_plans_eval``) with a cell centre inside the block.
    Returns (summary dict, examples for figures)."""
    run_dir = Path(run_dir)
    chosen, counts = _barricade_cases(config, test_scenarios, test_scenes, limit, settings.seed, top_up)
    if not chosen:
        return {"n_scenes": 0, "counts": counts}, []
    before = [c[1] for c in chosen]
    after = [preprocess(block(s, c.polygon), config.preprocess) for s, _, c in chosen]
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
    if (run_dir / "stage2_full" / "best.npz").exists():
        params1, params2 = load_best(run_dir / "stage1"), load_best(run_dir / "stage2_full")

        def goirl(scenes):
            cache = stage1_cache(params1, scenes, config)
            pred, prob = goirl_predict_all(params2, cache, scenes, config, seed=settings.seed)
            _, plans, lengths = model.sample_from_policy(cache, config, np.random.default_rng([settings.seed, 9]), L)
            return pred, prob, plans, lengths
        methods["GoIRL"] = goirl
        out["reward_ordering"] = reward_ordering(params1, before, config, after, regions)
    if (run_dir / "bc" / "best.npz").exists():
        params_bc = load_best(run_dir / "bc")
        methods["BC (same encoder)"] = lambda scenes: bc_predict_all(params_bc, scenes, config) + (None, None)

    def cv6(scenes):
        valid = np.stack([s.agent_history_valid[0] for s in scenes])
        return constant_velocity_multimodal(model.focal_history(scenes), t_f, valid=valid) + (None, None)
    methods["CV-6"] = cv6
    coarse = before[0].coarse_grid
    for name, fn in methods.items():
        row = {}
        for tag, scenes in (("before", before), ("after", after)):
            pred, prob, plans, lengths = fn(scenes)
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


# ---------------------------------------------------------------------------------------- reports

def barricade_table(summary: dict) -> str:
    lines = ["| method | mass entering the block, before | after | relative drop | mass on the remaining routes, "
             "before | after | plans entering, before | after |", "|---|---|---|---|---|---|---|---|"]
    for name in ("GoIRL", "BC (same encoder)", "CV-6"):
        if name in summary:
            r = summary[name]
            plans = (f"{r['plan_share_before']:.3f} | {r['plan_share_after']:.3f}" if "plan_share_before" in r
                     else "- | -")
            lines.append(f"| {name} | {r['mass_before']:.3f} | {r['mass_after']:.3f} | {r['relative_drop']:.1%} | "
                         f"{r['mass_remaining_before']:.3f} | {r['mass_remaining_after']:.3f} | {plans} |")
    counts = summary.get("counts", {})
    generated = counts.get("generated", {})
    source = (f"{counts.get('own', 0)} of {counts.get('tried', 0)} test scenes qualify"
              + (f"; {summary.get('n_scenes', 0) - counts.get('own', 0)} more from {generated.get('generated', 0)} "
                 f"generated junction scenes" if generated else ""))
    probe = ("\n\nMean stage-1 reward by coarse cell (reward_probe.reward_ordering):\n\n"
             + ordering_table(summary["reward_ordering"])) if "reward_ordering" in summary else ""
    return "\n".join(lines) + probe + f"\n\n{summary.get('n_scenes', 0)} scenes ({source}): the block closes the exit " \
        f"arm of the ground truth's lane route after the routes split, and another route stays free; it removes " \
        f"{summary.get('da_nodes_removed_mean', 0):.0f} drivable-area nodes on average. Plans: share with a cell " \
        f"centre inside the block. Remaining routes: endpoint within 2 m of a free route, past the split.\n"


def _prediction_panel(ax, scene, pred, prob, gt, title, region=None):
    """One scene in the agent frame: drivable lattice, an optional hatched barricade, predictions."""
    from goirl_ref import viz
    viz.plot_scene_inputs(scene, ax=ax, show_agents=False, show_lanes=False, title="")
    if region is not None:
        ax.fill(*region.T, facecolor="none", edgecolor="red", hatch="//", lw=1.5, zorder=4)
    viz.plot_predictions(pred, prob, ax=ax, history=scene.agent_history[0], ground_truth=gt, annotate=False,
                         title=title)
    ax.set_xlim(-30, 50)
    ax.set_ylim(-40, 40)


def write_figures(out_dir, test_scenes, preds, barricade_examples, n_examples=4):
    """PNG figures: prediction examples per method, and the barricade before/after for GoIRL and BC."""
    from matplotlib.figure import Figure    # no pyplot: the caller's backend (a notebook's inline one) stays

    fig_dir = Path(out_dir) / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    written = []
    gt, _ = model.focal_future(test_scenes, preds[next(iter(preds))][0].shape[2])
    methods = [m for m in preds if "K=1" not in m][:4]
    fig = Figure(figsize=(3.2 * n_examples, 3.2 * len(methods)))
    axes = fig.subplots(len(methods), n_examples, squeeze=False)
    for r, name in enumerate(methods):
        pred, prob = preds[name]
        for c in range(min(n_examples, len(test_scenes))):
            _prediction_panel(axes[r, c], test_scenes[c], pred[c], prob[c], gt[c], name if c == 0 else None)
    fig.tight_layout()
    path = fig_dir / "predictions.png"
    fig.savefig(path, dpi=80)
    written.append(path)
    if barricade_examples and "GoIRL" in barricade_examples:
        names = [n for n in ("GoIRL", "BC (same encoder)") if n in barricade_examples]
        k = min(3, len(barricade_examples["regions"]))
        fig = Figure(figsize=(3.0 * 2 * k, 3.2 * len(names)))
        axes = fig.subplots(len(names), 2 * k, squeeze=False)
        for r, name in enumerate(names):
            pb, qb, pa, qa = barricade_examples[name]
            for j in range(k):
                for col, (scene, p, q, tag) in enumerate(((barricade_examples["before"][j], pb[j], qb[j], "before"),
                                                          (barricade_examples["after"][j], pa[j], qa[j], "blocked"))):
                    _prediction_panel(axes[r, 2 * j + col], scene, p, q, None, f"{name}: {tag}",
                                      region=barricade_examples["regions"][j])
        fig.tight_layout()
        path = fig_dir / "barricade.png"
        fig.savefig(path, dpi=80)
        written.append(path)
    return written


def write_results(out_dir, rows, barricade, meta) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = {"meta": meta, "metrics": rows, "barricade": barricade}
    (out_dir / "results.json").write_text(json.dumps(result, indent=1))
    md = ["# goirl-ref results", "", f"Command: `{meta.get('command', '')}`", "",
          f"Test scenes: {meta.get('n_test')}; train scenes: {meta.get('n_train')}; seed {meta.get('seed')}.", "",
          metric_table(rows), "## Barricade (drivable-area change)", "", barricade_table(barricade)]
    (out_dir / "results.md").write_text("\n".join(md))
    return result

