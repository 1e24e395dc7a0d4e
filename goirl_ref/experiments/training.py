"""Training of the run's models: stage 1, each stage-2 variant and both BCs, each kept by validation in its
run folder (``best.npz``); the sizes of a run (``RunSettings``) and how a trained stage was picked."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import numpy as np

from goirl_ref import bc, model, nn
from goirl_ref.experiments.data import Stage1Memo, _grids
from goirl_ref.metrics import forecasting_metrics, mode_spread, summarize
from goirl_ref.scene.cache import summaries
from goirl_ref.parallel import check_backend, joblib_backend, parallel_loss_and_grads
from goirl_ref.train import epoch_order, train_loop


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
    params = model.init_stage2_for(np.random.default_rng([settings.seed, 2]), cfg)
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

