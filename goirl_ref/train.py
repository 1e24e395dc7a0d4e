"""Training loops: mini-batch AdamW, tqdm progress, resumable ``.npz`` checkpoints, JSON logs.

The loop is generic: a stage supplies ``loss_and_grads(params, batch) -> (loss, grads)`` and
``batch_for_step(step) -> batch``. Because the batch depends only on the step index (the data order
is a seeded permutation per epoch), a run interrupted at any point and resumed from its last
checkpoint continues *exactly* as the uninterrupted run would: same batches, same optimizer state,
same parameters (``tests/test_train.py`` interrupts a run and checks this bit for bit).

Checkpoint layout (``<run_dir>/checkpoint.npz``, written atomically: temp file + rename, so a crash
while writing leaves the previous checkpoint intact):

    param.<name>        every parameter array
    optim.<name>        the optimizer state (``AdamW.state_dict()``)
    step                number of completed steps
    losses              (step,) training loss of every completed step

``<run_dir>/log.json`` holds the config, the loss curve and every validation report.

Data-parallel gradients and two jobs side by side live in ``parallel``.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from goirl_ref.nn import load_npz, save_npz

try:  # tqdm is a runtime dependency; keep the module importable without it for minimal installs
    from tqdm import tqdm
except ImportError:  # pragma: no cover
    tqdm = None


def epoch_order(n_items: int, step: int, batch_size: int, seed: int) -> np.ndarray:
    """Indices of the mini-batch of ``step``: epochs are seeded permutations, batches consecutive slices.

    A batch never straddles two epochs: the last, shorter slice of an epoch is dropped when
    ``n_items`` is not a multiple of ``batch_size`` (all batches have the same size)."""
    if n_items < 1 or batch_size < 1:
        raise ValueError(f"epoch_order: need n_items >= 1 and batch_size >= 1, got {n_items}, {batch_size}")
    batch_size = min(batch_size, n_items)
    per_epoch = n_items // batch_size
    epoch, slot = divmod(step, per_epoch)
    perm = np.random.default_rng([seed, epoch]).permutation(n_items)
    return perm[slot * batch_size:(slot + 1) * batch_size]


def _atomic_write_text(path: Path, text: str):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def save_checkpoint(path, params: dict, optimizer, step: int, losses) -> None:
    arrays = {f"param.{k}": v for k, v in params.items()}
    arrays.update({f"optim.{k}": v for k, v in optimizer.state_dict().items()})
    arrays["step"] = np.asarray(step, dtype=np.int64)
    arrays["losses"] = np.asarray(losses, dtype=np.float64)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_npz(path, arrays)             # atomic: temp file + rename


def load_checkpoint(path, params: dict, optimizer):
    """Load a checkpoint *into* ``params`` (in place, so the optimizer's references stay valid).

    Returns ``(step, losses)``. Raises ValueError naming the file when it is unreadable or does not
    match the parameters (missing key, wrong shape)."""
    path = Path(path)
    try:
        stored = load_npz(path)
    except ValueError as exc:
        raise ValueError(f"{path}: not a readable checkpoint ({exc})") from exc
    for key in ("step", "losses"):
        if key not in stored:
            raise ValueError(f"{path}: checkpoint has no field '{key}'")
    for name, value in params.items():
        key = f"param.{name}"
        if key not in stored:
            raise ValueError(f"{path}: checkpoint lacks parameter '{name}'")
        if stored[key].shape != value.shape:
            raise ValueError(f"{path}: parameter '{name}' has shape {stored[key].shape}, expected {value.shape}")
        value[...] = stored[key]
    optimizer.load_state_dict({k[len("optim."):]: v for k, v in stored.items() if k.startswith("optim.")})
    return int(stored["step"]), list(stored["losses"])


def train_loop(loss_and_grads, batch_for_step, params: dict, optimizer, n_steps: int, run_dir,
               *, checkpoint_every: int = 50, validate=None, validate_every: int = 0,
               config: dict | None = None, progress: bool = True, desc: str = "train") -> dict:
    """Run (or resume) ``n_steps`` optimizer steps, checkpointing into ``run_dir``.

    Inputs:
      loss_and_grads(params, batch) -> (loss float, grads dict with the keys of params)
      batch_for_step(step) -> batch       deterministic in ``step`` (see ``epoch_order``)
      validate(params) -> dict            optional; run every ``validate_every`` steps and at the end
    Returns the log dict (also written to ``run_dir/log.json``): losses, validations, config.
    A NaN or inf loss stops the run with a ValueError *before* the step is applied, so the last
    checkpoint stays the last good state.
    """
    run_dir = Path(run_dir)
    ckpt = run_dir / "checkpoint.npz"
    log_path = run_dir / "log.json"
    step, losses = 0, []
    log = {"config": config or {}, "validation": []}
    if ckpt.exists():
        step, losses = load_checkpoint(ckpt, params, optimizer)
        if log_path.exists():
            log = json.loads(log_path.read_text())
            log["validation"] = [v for v in log.get("validation", []) if v["step"] <= step]

    def write_log():
        log["losses"] = [float(x) for x in losses]
        log["step"] = step
        _atomic_write_text(log_path, json.dumps(log, indent=1))

    bar = tqdm(total=n_steps, initial=step, desc=desc, disable=not progress or tqdm is None,
               dynamic_ncols=True) if tqdm is not None else None
    try:
        while step < n_steps:
            loss, grads = loss_and_grads(params, batch_for_step(step))
            if not np.isfinite(loss):
                raise ValueError(f"{desc}: loss is {loss} at step {step}; stopping before the update "
                                 f"(last checkpoint: {ckpt})")
            optimizer.step(grads)
            losses.append(float(loss))
            step += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}")
            if validate is not None and validate_every and step % validate_every == 0 and step < n_steps:
                log["validation"].append({"step": step, **validate(params)})
            if step % checkpoint_every == 0 or step == n_steps:
                save_checkpoint(ckpt, params, optimizer, step, losses)
                write_log()
    finally:
        if bar is not None:
            bar.close()
    if validate is not None and (not log["validation"] or log["validation"][-1]["step"] != step):
        log["validation"].append({"step": step, **validate(params)})
    write_log()
    return log
