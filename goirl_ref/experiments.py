"""The paper's experiments in miniature: training both stages, baselines, ablations, the barricade.

Everything a command of ``python -m goirl_ref`` runs lives here; ``model.py`` holds the maths.

Run folder layout (all resumable: a rerun skips or continues what is there)::

    <run>/config.json                 GoIRLConfig + run settings
    <run>/stage1/                     checkpoint.npz, log.json, best.npz (picked by validation NLL)
    <run>/stage2_<ablation>/          the same for each decoder variant (Table 4), best by val brier-minFDE6
    <run>/bc/                         agent-feature BC (from scratch), best by val brier-minFDE6
    <run>/bc_grid/                    grid BC on the frozen stage 1, best by val brier-minFDE6
    <run>/results/                    results.json, results.md, per_scene.npz, figures/*.png

"Picked by validation": every ``validate_every`` steps the model is scored on the validation split and
the best parameters so far are kept in ``best.npz``; the test split is only read by ``evaluate``.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import numpy as np

from goirl_ref import bc, model, nn
from goirl_ref.baselines import (
    FittedConstantVelocity, NearestNeighbour, constant_velocity, constant_velocity_multimodal, lane_route_multimodal,
    snap_to_lane_routes,
)
from goirl_ref.metrics import (cluster_of, difference_table, forecasting_metrics, metric_table, mode_spread,
                               paired_differences, per_scene_metrics, save_per_scene, summarize)
from goirl_ref.reward_probe import ordering_table
from goirl_ref.scene.cache import RowStore, SceneCache, ScenarioFiles, prepare_cached, summaries
from goirl_ref.scene.preprocess import prepare_scenes
from goirl_ref.scene.npz import load_scenario_npz
from goirl_ref.parallel import check_backend, joblib_backend, parallel_loss_and_grads
from goirl_ref.train import epoch_order, train_loop

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover
    def tqdm(x, **_):
        return x


@dataclass(frozen=True)
class RunSettings:
    """Sizes of a training run (the numbers the CLI's flags set)."""
    stage1_steps: int = 1200    # 1200 / 1200 on the 2-m lattice (docs/studies.md, "The 2-m lattice trained
    stage2_steps: int = 1200    # longer": on validation 1200 steps beat 750); the grid BC trains stage2_steps
    bc_steps: int | None = None  # agent-feature BC (from scratch); None: GoIRL's total, stage1 + stage2 steps
    batch_size: int = 4
    lr: float = 2e-3
    weight_decay: float = 1e-4
    validate_every: int = 150
    checkpoint_every: int = 25
    n_val: int = 64             # validation scenes used for model picking
    n_barricade: int = 60       # scenes of the barricade experiment (qualifying test scenes, topped up)
    seed: int = 0
    workers: int = 1            # stage 1: processes that share each minibatch (parallel.parallel_loss_and_grads)
    backend: str = "loky"       # where those shards run: "loky" (this machine) or "dask" (a cluster at `scheduler`,
    scheduler: str | None = None  # e.g. "tcp://HOST:8786"; parallel.joblib_backend)
    ablations: tuple = ("full", "paper")   # stage-2 variants trained by `run` (`--ablations all`: every
                                           # row of model.ABLATIONS; about 7 min more per variant)
    side_by_side: bool = False  # `run` / `demo`: the agent BC trains beside the GoIRL stages (the grid BC, which
                                # reads stage 1, trains after them) and the barricade experiment runs beside
                                # the test metrics, in a second process (parallel.side_by_side; same numbers,
                                # both cores busy). Off where seeds already run in parallel.

    @property
    def agent_bc_steps(self) -> int:
        """Steps of the agent-feature BC: ``bc_steps``, or GoIRL's whole budget when it is None."""
        return self.stage1_steps + self.stage2_steps if self.bc_steps is None else self.bc_steps


# The sizes the studies of docs/studies.md train at (with the `small` config, on the 1-m lattice): short
# enough for several variants and seeds on 2 cores. `benchmarks/barricade_levers.py` and
# `benchmarks/plan_following.py` pin them, so a study keeps its meaning whatever `run`'s defaults are.
STUDY_SETTINGS = RunSettings(stage1_steps=250, stage2_steps=300, bc_steps=250, validate_every=50)


# the two behaviour-cloning baselines (``goirl_ref.bc``) by run folder, as every table names them
BC_NAMES = {"bc": "BC (agent feature, from scratch)", "bc_grid": "BC (stage-1 grid features, frozen encoder)"}


# ------------------------------------------------------------------------------------------- data

def load_split_scenarios(data_dir=None, split="train", av2_dir=None, limit=None, lazy=False):
    """The raw ``Scenario``s of one split, from ``--data`` or ``--av2-dir`` (``prepare`` preprocesses
    them): ``<data_dir>/<split>/*.npz`` (generated) or ``<av2_dir>/<split>/*/`` (real Argoverse 2
    scenario folders), the first ``limit`` in name order. A list, or with ``lazy`` a
    ``scene.cache.ScenarioFiles`` that reads a file when indexed (nothing read yet). Raises ValueError
    when the folder is missing or empty."""
    if av2_dir is not None:
        from goirl_ref.scene.av2 import load_scenario
        folder = Path(av2_dir) / split
        items = sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []
        reader = load_scenario
    else:
        folder = Path(data_dir) / split
        items = sorted(folder.glob("*.npz")) if folder.is_dir() else []
        reader = load_scenario_npz
    if not items and av2_dir is not None:
        raise ValueError(f"load_split_scenarios: no scenarios in {folder} (--av2-dir expects "
                         f"<dir>/{split}/<scenario_id>/ folders, each with scenario_<id>.parquet and "
                         f"log_map_archive_*.json)")
    if not items:
        raise ValueError(f"load_split_scenarios: no scenarios in {folder} (generate them with `python -m goirl_ref "
                         f"generate --out {data_dir}` or pass --av2-dir)")
    files = ScenarioFiles(items[:limit], reader)
    return files if lazy else list(files)


def prepare(scenarios, config: model.GoIRLConfig):
    """Preprocess scenarios; keep those with a fully observed future of t_f steps whose focal agent
    is on the grid. Returns (scenes, kept scenarios, skipped: dict reason -> count)
    (``scene.preprocess.prepare_scenes`` with ``config.preprocess`` and ``config.stage2.t_f``)."""
    return prepare_scenes(scenarios, config.preprocess, config.stage2.t_f)


def prepare_split(scenarios, config: model.GoIRLConfig, cache_root=None):
    """``prepare`` in memory (``cache_root`` None: a list of SceneInputs) or through the scene cache in
    ``cache_root`` (a ``SceneCache``, read per batch; ``scenarios`` then a ``ScenarioFiles``, whose kept
    part is returned as one too). Returns (scenes, kept scenarios, skipped)."""
    if cache_root is None:
        return prepare(scenarios, config)
    if not isinstance(scenarios, ScenarioFiles):
        raise ValueError(f"prepare_split: the scene cache reads a ScenarioFiles (load_split_scenarios(..., "
                         f"lazy=True)), got {type(scenarios).__name__}")
    scenes, rows, skipped = prepare_cached(scenarios, scenarios.fingerprint(), config.preprocess, config.stage2.t_f,
                                           cache_root)
    return scenes, scenarios[rows], skipped


def _grids(scenes):
    return scenes[0].coarse_grid, scenes[0].fine_grid


class Stage1Memo:
    """The one stage-1 cache of every experiment: the frozen ``model.stage1_outputs`` of a list of scenes.

    ``rows(idx)`` (int, list, array or slice) -> a dict of arrays stacked over ``idx``, the form
    ``model.stage2_loss_and_grads`` and ``model.predict_from_stage1`` read; ``all()`` -> the same for
    every scene; ``fill(progress)`` encodes every scene up front. Scenes not yet encoded are encoded
    in the order asked for, ``batch_size`` per stage-1 pass (a scene's last bits depend on its batch).
    Stage 1 is frozen during stage 2 and every ablation visits the scenes in the same order, so a long
    split is only encoded for the scenes the steps actually draw (each at most once)."""

    def __init__(self, params1, scenes, config, batch_size: int = 8):
        if batch_size < 1:
            raise ValueError(f"Stage1Memo: batch_size must be >= 1, got {batch_size}")
        self.params1, self.scenes, self.config, self.batch_size = params1, scenes, config, int(batch_size)
        # the rows of a SceneCache go to a temporary file in its folder (1.5 MB a scene at the small config)
        self.done = RowStore(scenes.folder) if isinstance(scenes, SceneCache) else {}
        self._stacked = None

    @classmethod
    def of_outputs(cls, outputs: dict) -> "Stage1Memo":
        """A memo holding given stacked stage-1 outputs ({key: (N, ...)}, e.g. edited ones): nothing to encode."""
        return cls(None, [None] * len(next(iter(outputs.values()))), None)._keep(outputs)

    def _keep(self, stacked) -> "Stage1Memo":
        self._stacked = stacked
        self.done = {i: {k: v[i] for k, v in stacked.items()} for i in range(len(self.scenes))}  # lists too
        return self

    def _encode(self, missing, progress=False):
        for i in tqdm(range(0, len(missing), self.batch_size), desc="stage-1 outputs", disable=not progress):
            chunk = missing[i:i + self.batch_size]
            out = model.stage1_outputs(self.params1, [self.scenes[j] for j in chunk], self.config)
            for j, scene in enumerate(chunk):
                self.done[scene] = {k: v[j] for k, v in out.items()}

    def fill(self, progress=False) -> "Stage1Memo":
        """Encode every scene not yet encoded, in scene order; returns self."""
        self._encode([i for i in range(len(self.scenes)) if i not in self.done], progress)
        return self

    def rows(self, idx) -> dict:
        idx = np.atleast_1d(np.arange(len(self.scenes))[idx])
        self._encode([int(i) for i in dict.fromkeys(idx.tolist()) if int(i) not in self.done])
        got = [self.done[int(i)] for i in idx]    # one read per scene of a RowStore
        return {k: (list if isinstance(got[0][k], tuple) else np.stack)([row[k] for row in got])  # records listed
                for k in got[0]}

    def all(self, progress=False) -> dict:
        """Every scene's outputs stacked ({key: (N, ...)}); kept, and the per-scene rows become views of it."""
        if self._stacked is None:
            self._keep(self.fill(progress).rows(slice(None)))
        return self._stacked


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


def training_record(stage_dir) -> dict:
    """How a trained stage was picked: ``steps`` trained, ``kept_step`` / ``last_step`` and the kept step's
    ``val_brier_min_fde6`` (``kept_validation``), and ``curve``: [step, val brier-minFDE6] of every
    validation (``log.json``)."""
    kept = kept_validation(stage_dir)
    entries = json.loads((Path(stage_dir) / "log.json").read_text()).get("validation", [])
    return {"steps": len(log_steps(stage_dir)), "kept_step": kept["kept_step"], "last_step": kept["last_step"],
            "val_brier_min_fde6": kept.get("brier_min_fde6"),
            "curve": [[e["step"], e["brier_min_fde6"]] for e in entries if "brier_min_fde6" in e]}


def training_table(rows: dict) -> str:
    """Markdown: steps trained, kept step and the validation brier-minFDE6 curve of every row with ``training``."""
    lines = ["| method | steps trained | kept step | val brier-minFDE6 at the kept step | val brier-minFDE6 by step |",
             "|---|---|---|---|---|"]
    for name, r in rows.items():
        if "training" in r:
            t = r["training"]
            curve = ", ".join(f"{step}: {value:.3f}" for step, value in t["curve"])
            lines.append(f"| {name} | {t['steps']} | {t['kept_step']} | {t['val_brier_min_fde6']:.3f} | {curve} |")
    return "\n".join(lines) + "\n"


def kept_validation(stage_dir) -> dict:
    """The validation report of the step a stage kept (``best.json`` names it, ``log.json`` holds it; the
    last report of that step if a resumed run repeated it), plus ``kept_step`` and ``last_step`` (the
    last validated step). Raises ValueError when the log has no report of the kept step."""
    stage_dir = Path(stage_dir)
    step = json.loads((stage_dir / "best.json").read_text())["step"]
    entries = json.loads((stage_dir / "log.json").read_text()).get("validation", [])
    kept = [e for e in entries if e.get("step") == step]
    if not kept:
        raise ValueError(f"{stage_dir}: best.json names step {step}, which log.json has no validation of")
    return {**kept[-1], "kept_step": step, "last_step": max(e["step"] for e in entries)}


def load_best(run_dir) -> dict:
    path = Path(run_dir) / "best.npz"
    if not path.exists():
        raise ValueError(f"{path.parent}: no best.npz (train this stage first)")
    return nn.load_npz(path)


def _optimizer(params, settings):
    return nn.AdamW(params, lr=settings.lr, weight_decay=settings.weight_decay)


def train_stage1(scenes, val_scenes, config, run_dir, settings: RunSettings, progress=True) -> dict:
    """MaxEnt stage 1 on ``scenes`` (SceneInputs); the parameters of the best validation NLL (``best.npz``)."""
    if isinstance(settings.workers, bool) or not isinstance(settings.workers, int) or settings.workers < 1:
        raise ValueError(f"train_stage1: RunSettings.workers must be an int >= 1, got {settings.workers!r}")
    check_backend(settings.backend, settings.scheduler, settings.workers)
    run_dir = Path(run_dir) / "stage1"
    params = model.init_goirl(np.random.default_rng([settings.seed, 1]), config)[0]
    val_batches = [model.collate(val_scenes[i:i + 8]) for i in range(0, min(len(val_scenes), settings.n_val), 8)]
    counter = {"step": len(log_steps(run_dir))}

    def loss_and_grads(p, idx):
        counter["step"] += 1
        batch = [scenes[i] for i in idx]
        if settings.workers > 1:          # data-parallel: each worker takes a shard, the parent averages
            loss, _, grads = parallel_loss_and_grads(partial(stage1_shard_loss, p, config.stage1), batch,
                                                     settings.workers, backend)
        else:
            loss, grads, _ = model.stage1_loss(p, model.collate(batch), config.stage1)
        return loss, grads

    def validate(p):
        report = model.stage1_validation(p, val_batches, config.stage1)
        return {**report, **_keep_best(run_dir, p, report["nll"], counter["step"])}

    with joblib_backend(settings.backend, settings.scheduler) as backend:     # read by loss_and_grads
        train_loop(loss_and_grads, lambda s: epoch_order(len(scenes), s, settings.batch_size, settings.seed),
                   params, _optimizer(params, settings), settings.stage1_steps, run_dir,
                   validate=validate, validate_every=settings.validate_every,
                   checkpoint_every=settings.checkpoint_every, config={"stage": 1, **asdict(settings)},
                   progress=progress, desc="stage 1")
    return load_best(run_dir)


def stage1_shard_loss(params, config, scenes):
    """(mean NLL, parts, grads) of ``scenes``: what a ``parallel_loss_and_grads`` worker computes in stage 1."""
    loss, grads, _ = model.stage1_loss(params, model.collate(scenes), config)
    return loss, {"nll": loss}, grads


def log_steps(run_dir: Path) -> list:
    path = Path(run_dir) / "log.json"
    return json.loads(path.read_text()).get("losses", []) if path.exists() else []


def _val_metrics(pred, prob, gt) -> dict:
    """K = 6 validation metrics (``min_ade6``, ``min_fde6``, ``mr6``, ``brier_min_fde6``, ``spread6``)."""
    s = summarize(forecasting_metrics(pred, prob, gt, k=6))
    return {"min_ade6": s["min_ade"], "min_fde6": s["min_fde"], "mr6": s["miss"],
            "brier_min_fde6": s["brier_min_fde"], "spread6": float(mode_spread(pred, prob).mean())}


def train_stage2(params1, scenes, val_scenes, config, run_dir, settings: RunSettings, ablation="full",
                 cache=None, val_cache=None, progress=True) -> dict:
    cfg = config.with_ablation(ablation)
    run_dir = Path(run_dir) / f"stage2_{ablation}"
    params = model.init_stage2_for(np.random.default_rng([settings.seed, 2]), cfg, params1)
    # the training memo encodes each step's new scenes in one pass (batch_size = the step's batch)
    cache = Stage1Memo(params1, scenes, cfg, settings.batch_size) if cache is None else cache
    val_scenes = val_scenes[:settings.n_val]
    val_rows = (Stage1Memo(params1, val_scenes, cfg) if val_cache is None else val_cache).all()
    gt, _ = model.focal_future(summaries(scenes), cfg.stage2.t_f)
    val_gt, _ = model.focal_future(summaries(val_scenes), cfg.stage2.t_f)
    grids = _grids(scenes)
    counter = {"step": len(log_steps(run_dir))}

    def loss_and_grads(p, idx):
        rng = np.random.default_rng([settings.seed, 20, counter["step"]])    # plans depend on the step only
        counter["step"] += 1
        loss, _, grads = model.stage2_loss_and_grads(p, cache.rows(idx), gt[idx], grids, cfg, rng)
        return loss, grads

    def validate(p):
        pred, prob, _ = model.predict_from_stage1(p, val_rows, grids, cfg, np.random.default_rng(7),
                                                  n_plans=min(cfg.stage2.n_plans_eval, 200))
        report = {**_val_metrics(pred, prob, val_gt), **model.demonstration_fde(p, val_rows, val_gt, grids, cfg)}
        return {**report, **_keep_best(run_dir, p, report["brier_min_fde6"], counter["step"])}

    train_loop(loss_and_grads, lambda s: epoch_order(len(scenes), s, settings.batch_size, settings.seed + 2),
               params, _optimizer(params, settings), settings.stage2_steps, run_dir,
               validate=validate, validate_every=settings.validate_every, checkpoint_every=settings.checkpoint_every,
               config={"stage": 2, "ablation": ablation, **asdict(settings)}, progress=progress,
               desc=f"stage 2 ({ablation})")
    return load_best(run_dir)


def train_bc(scenes, val_scenes, config, run_dir, settings: RunSettings, progress=True) -> dict:
    """The agent-feature BC (``bc.init_bc``: its own stage-1 encoder, from scratch) for
    ``settings.agent_bc_steps``; kept by validation brier-minFDE6 in ``<run>/bc/``."""
    run_dir = Path(run_dir) / "bc"
    params = bc.init_bc(np.random.default_rng([settings.seed, 3]), config)
    val_scenes = val_scenes[:settings.n_val]
    val_gt, _ = model.focal_future(summaries(val_scenes), config.stage2.t_f)
    counter = {"step": len(log_steps(run_dir))}

    def loss_and_grads(p, idx):
        counter["step"] += 1
        loss, _, grads = bc.bc_loss_and_grads(p, [scenes[i] for i in idx], config)
        return loss, grads

    def validate(p):
        pred, prob = bc_predict_all(p, val_scenes, config)
        report = _val_metrics(pred, prob, val_gt)
        return {**report, **_keep_best(run_dir, p, report["brier_min_fde6"], counter["step"])}

    train_loop(loss_and_grads, lambda s: epoch_order(len(scenes), s, settings.batch_size, settings.seed + 3),
               params, _optimizer(params, settings), settings.agent_bc_steps, run_dir,
               validate=validate, validate_every=settings.validate_every, checkpoint_every=settings.checkpoint_every,
               config={"stage": "bc", **asdict(settings)}, progress=progress, desc="BC")
    return load_best(run_dir)


def bc_predict_all(params, scenes, config, batch_size=8):
    out = [bc.bc_predict(params, scenes[i:i + batch_size], config) for i in range(0, len(scenes), batch_size)]
    return np.concatenate([o[0] for o in out]), np.concatenate([o[1] for o in out])


def train_bc_grid(params1, scenes, val_scenes, config, run_dir, settings: RunSettings, cache=None, val_cache=None,
                  progress=True) -> dict:
    """The grid BC (``bc.init_bc_grid``) on the frozen stage-1 outputs of ``params1``, for the decoder's
    budget ``settings.stage2_steps``, kept by validation brier-minFDE6 in ``<run>/bc_grid/`` (as stage 2;
    ``cache`` / ``val_cache``: the stage-1 memos stage 2 reads, shared)."""
    run_dir = Path(run_dir) / "bc_grid"
    params = bc.init_bc_grid(np.random.default_rng([settings.seed, 4]), config)
    cache = Stage1Memo(params1, scenes, config, settings.batch_size) if cache is None else cache
    val_scenes = val_scenes[:settings.n_val]
    val_cache = Stage1Memo(params1, val_scenes, config) if val_cache is None else val_cache
    gt, _ = model.focal_future(summaries(scenes), config.stage2.t_f)
    val_gt, _ = model.focal_future(summaries(val_scenes), config.stage2.t_f)
    counter = {"step": len(log_steps(run_dir))}

    def loss_and_grads(p, idx):
        counter["step"] += 1
        loss, _, grads = bc.bc_grid_loss_and_grads(p, cache.rows(idx), gt[idx], config)
        return loss, grads

    def validate(p):
        pred, prob = bc_grid_predict_all(p, val_cache, config)
        report = _val_metrics(pred, prob, val_gt)
        return {**report, **_keep_best(run_dir, p, report["brier_min_fde6"], counter["step"])}

    train_loop(loss_and_grads, lambda s: epoch_order(len(scenes), s, settings.batch_size, settings.seed + 4),
               params, _optimizer(params, settings), settings.stage2_steps, run_dir,
               validate=validate, validate_every=settings.validate_every, checkpoint_every=settings.checkpoint_every,
               config={"stage": "bc_grid", **asdict(settings)}, progress=progress, desc="BC (grid)")
    return load_best(run_dir)


def bc_grid_predict_all(params, cache: Stage1Memo, config, batch_size=8):
    """Grid BC predictions for every scene of the stage-1 memo ``cache``, ``batch_size`` scenes per call."""
    n = len(cache.scenes)
    out = [bc.bc_grid_predict(params, cache.rows(slice(i, i + batch_size)), config) for i in range(0, n, batch_size)]
    return np.concatenate([o[0] for o in out]), np.concatenate([o[1] for o in out])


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


# ------------------------------------------------------------------------------------- evaluation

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


# ---------------------------------------------------------------------------------------- reports

def barricade_table(summary: dict) -> str:
    lines = ["| method | mass entering the block, before | after | relative drop | mass on the remaining routes, "
             "before | after | plans entering, before | after |", "|---|---|---|---|---|---|---|---|"]
    goirl = [name for name in summary if name.startswith("GoIRL")]       # a pre-trained model's row first
    for name in (*goirl, *BC_NAMES.values(), LANE_ROUTES, "CV-6", CV_FIT):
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
    routes = (" The lane-route rule sees the block: it drops the routes whose centerline enters it within the "
              "fastest mode's reach while another route stays drivable; the two CV-6 rows cannot react."
              if LANE_ROUTES in summary else "")
    return "\n".join(lines) + probe + f"\n\n{summary.get('n_scenes', 0)} scenes ({source}): the block closes the exit " \
        f"arm of the ground truth's lane route after the routes split, and another route stays free; it removes " \
        f"{summary.get('da_nodes_removed_mean', 0):.0f} drivable-area nodes on average. Plans: share with a cell " \
        f"centre inside the block. Remaining routes: endpoint within 2 m of a free route, past the split.{routes}\n"


BOOTSTRAP_RESAMPLES = 10000     # paired cluster bootstrap: resamples and seed of the "GoIRL - method" intervals
BOOTSTRAP_SEED = 0


def split_per_scene(rows: dict) -> tuple:
    """``evaluate_all`` rows -> (rows without ``per_scene``, scenario ids, {method: per-scene metrics}).
    Raises ValueError when two rows were scored on different scenes."""
    plain = {name: {k: v for k, v in row.items() if k != "per_scene"} for name, row in rows.items()}
    scored = {name: row["per_scene"] for name, row in rows.items() if "per_scene" in row}
    ids = next(iter(scored.values()))["scenario_id"] if scored else []
    for name, values in scored.items():
        if list(values["scenario_id"]) != list(ids):
            raise ValueError(f"split_per_scene: row {name!r} was scored on other scenes than the first row")
    return plain, list(ids), {name: {k: v for k, v in values.items() if k != "scenario_id"}
                              for name, values in scored.items()}


def bootstrap_differences(per_scene: dict, ids: list, reference: str = "GoIRL") -> dict:
    """``metrics.paired_differences`` of the row ``reference`` against every other row ({} without that
    row), clusters ``metrics.cluster_of(id)``, ``BOOTSTRAP_RESAMPLES`` resamples, seed ``BOOTSTRAP_SEED``."""
    return paired_differences(per_scene, [cluster_of(i) for i in ids], reference=reference,
                              n_boot=BOOTSTRAP_RESAMPLES, seed=BOOTSTRAP_SEED)


def write_results(out_dir, rows, barricade, meta, reference: str = "GoIRL") -> dict:
    """results.json (without the per-scene values), per_scene.npz (``metrics.save_per_scene``) and results.md
    of ``evaluate_all`` rows and a barricade summary; the paired bootstrap compares the row ``reference``
    with every other row."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, ids, per_scene = split_per_scene(rows)
    if per_scene:
        save_per_scene(out_dir / "per_scene.npz", ids, per_scene)
    differences = bootstrap_differences(per_scene, ids, reference)
    lines = [f"## {reference} - method: paired cluster bootstrap", "", difference_table(differences, reference),
             f"Mean per-scene difference over the {len(ids)} scenes and its 95 % percentile interval: "
             f"{len({cluster_of(i) for i in ids})} clusters (metrics.cluster_of: a synthetic traffic run, a real "
             f"vehicle, else the scene) drawn with replacement, all scenes of a drawn cluster, {BOOTSTRAP_RESAMPLES} "
             f"resamples (metrics.paired_bootstrap). Negative: {reference}'s error is lower.", ""
             ] if differences else []
    result = {"meta": meta, "metrics": rows, "barricade": barricade, "differences": differences,
              "reference": reference}
    (out_dir / "results.json").write_text(json.dumps(result, indent=1))
    md = ["# goirl-ref results", "", f"Command: `{meta.get('command', '')}`", "",
          f"Scenes of the {meta.get('split', 'test')} split: {meta.get('n_test')}; train scenes: {meta.get('n_train')}; seed {meta.get('seed')}.", "",
          metric_table(rows), *lines, "## Training (models kept by validation brier-minFDE6)", "",
          training_table(rows), "## Barricade (drivable-area change)", "", barricade_table(barricade)]
    (out_dir / "results.md").write_text("\n".join(md))
    return result

