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

Both cores (or a cluster): ``parallel_loss_and_grads`` splits a mini-batch into shards, runs one
``loss_and_grads`` per shard (shard 0 in the calling process, the others in worker processes; BLAS
pinned to one thread each) and returns the size-weighted sums, i.e. exactly the full-batch means.
Users who outgrow one machine run the same code on a Dask cluster through joblib's dask backend
(``pip install dask distributed``; dask is optional, never a dependency of this package)::

    from dask.distributed import Client
    import joblib
    client = Client("tcp://scheduler:8786")            # or Client() for a local cluster
    with joblib.parallel_backend("dask"):
        loss, parts, grads = parallel_loss_and_grads(fn, scenes, n_jobs=8, backend=None)
"""
from __future__ import annotations

import json
import os
import tempfile
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np

from goirl_ref.nn import load_npz, save_npz
from goirl_ref.nn.dtypes import as_float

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


# --------------------------------------------------------------------------- data-parallel gradients

_BLAS_CONTROLLER = None     # one threadpoolctl scan per process (a fresh scan costs ~4 ms per call)
_POOL = None                # (n_workers, loky ProcessPoolExecutor) of parallel_loss_and_grads


def _worker_pool(n_workers):
    """The module's worker pool with ``n_workers`` processes, started on first use and kept across
    calls (a fresh pool costs a second or two of interpreter start-up). Its own pool, not loky's
    process-wide reusable one, so that joblib.Parallel calls elsewhere keep theirs."""
    global _POOL
    if _POOL is None or _POOL[0] != n_workers:
        _close_worker_pool()
        from joblib.externals.loky import ProcessPoolExecutor    # installed with scikit-learn
        _POOL = (n_workers, ProcessPoolExecutor(max_workers=n_workers))
    return _POOL[1]


def _close_worker_pool():
    global _POOL
    if _POOL is not None:
        _POOL[1].shutdown(wait=False, kill_workers=True)
        _POOL = None


def _one_blas_thread():
    """A context that pins BLAS / OpenMP to one thread, from a controller built once per process."""
    global _BLAS_CONTROLLER
    if _BLAS_CONTROLLER is None:
        from threadpoolctl import ThreadpoolController    # a scikit-learn dependency, like joblib
        _BLAS_CONTROLLER = ThreadpoolController()
    return _BLAS_CONTROLLER.limit(limits=1)


def _shard_sums(loss_and_grads, shard):
    """Worker: (loss * n, parts * n, grads * n, n) of one shard, BLAS pinned to one thread."""
    with _one_blas_thread():
        loss, parts, grads = loss_and_grads(shard)
    n = len(shard)
    return float(loss) * n, parts, {k: as_float(g) * n for k, g in grads.items()}, n


def _merge_parts(shard_parts, sizes, total):
    """Size-weighted mean of every scalar in ``parts``; per-item arrays (first axis = shard size) are
    concatenated in shard order; anything else is taken from the first shard."""
    merged = {}
    for key, first in shard_parts[0].items():
        values = [p[key] for p in shard_parts]
        if np.ndim(first) == 0 and isinstance(first, (int, float, np.number)) and not isinstance(first, bool):
            merged[key] = float(sum(float(v) * n for v, n in zip(values, sizes)) / total)
        elif isinstance(first, np.ndarray) and first.ndim >= 1 and all(len(v) == n for v, n in zip(values, sizes)):
            merged[key] = np.concatenate(values)
        else:
            merged[key] = first
    return merged


def parallel_loss_and_grads(loss_and_grads, batch, n_jobs: int, backend: str | None = "loky"):
    """The full-batch ``(loss, parts, grads)`` of a mini-batch computed in ``n_jobs`` processes.

    With ``loss_and_grads(items) -> (loss, parts, grads)`` the *mean* over ``items`` (every stage's
    loss is a mean over its scenes), shard s of size n_s returns ``n_s * (loss_s, parts_s, grads_s)``
    and the parent divides the sums by ``N = sum_s n_s``:

        loss = (1/N) sum_s n_s loss_s,   grads = (1/N) sum_s n_s grads_s

    which is the full-batch mean whenever the loss is a sum of per-item terms over N (true for stage 1,
    stage 2 and BC: no op mixes scenes). Data-parallel SGD, the step that ``train_loop`` applies is the
    one a single process would (the test checks 1e-12 in float64).

    Inputs:
      loss_and_grads  picklable callable (closures are fine: joblib uses cloudpickle); it should close over
                      the parameters and config only, the per-step data travels in ``batch``
      batch           a sequence (list of scenes, index array, ...) split into contiguous shards of
                      near-equal size (``np.array_split`` sizes); each shard is ``batch[i:j]``
      n_jobs          number of shards / workers (clamped to len(batch)); 1 runs in this process
      backend         a joblib backend name ("loky": processes on this machine), or None for the active
                      ``joblib.parallel_backend`` context (e.g. "dask", module docstring)
    Returns: (loss float, parts dict, grads dict) as one process would return for the whole batch.
    With the default "loky" backend shard 0 runs in the calling process while n_jobs - 1 worker
    processes run the others (2 cores: this process and one worker); any other backend runs every
    shard in its workers. Each shard pins BLAS to one thread (``threadpoolctl``).
    """
    n_items = len(batch)
    if n_items < 1:
        raise ValueError("parallel_loss_and_grads: got an empty batch")
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, (int, np.integer)) or n_jobs < 1:
        raise ValueError(f"parallel_loss_and_grads: n_jobs must be an int >= 1, got {n_jobs!r}")
    n_jobs = min(int(n_jobs), n_items)
    bounds = np.cumsum([0] + [len(a) for a in np.array_split(np.arange(n_items), n_jobs)])
    shards = [batch[bounds[i]:bounds[i + 1]] for i in range(n_jobs)]
    if n_jobs == 1:
        results = [_shard_sums(loss_and_grads, shards[0])]
    elif backend == "loky":
        # This process computes shard 0 while n_jobs - 1 worker processes compute the others: nobody
        # sits idle waiting, and one pickling round trip per step is saved. The workers are a loky
        # process pool of this module's own (loky is the engine of joblib's "loky" backend, vendored
        # with joblib); submitting to it skips the dispatch and memmapping machinery of a
        # joblib.Parallel call, which cost tens of ms on a 0.2-s step.
        pool = _worker_pool(n_jobs - 1)
        futures = [pool.submit(_shard_sums, loss_and_grads, s) for s in shards[1:]]
        try:
            results = [_shard_sums(loss_and_grads, shards[0])] + [f.result() for f in futures]
        except BrokenProcessPool:                   # a worker died (e.g. out of memory): next call starts anew
            _close_worker_pool()
            raise
    else:
        from joblib import Parallel, delayed      # installed with scikit-learn
        kwargs = {} if backend is None else {"backend": backend}
        results = Parallel(n_jobs=n_jobs, **kwargs)(delayed(_shard_sums)(loss_and_grads, s) for s in shards)
    sizes = [r[3] for r in results]
    total = sum(sizes)
    loss = sum(r[0] for r in results) / total
    grads = {k: sum(r[2][k] for r in results) / total for k in results[0][2]}
    parts = _merge_parts([r[1] for r in results], sizes, total)
    return loss, parts, grads


# ----------------------------------------------------------------------------- two jobs side by side

def side_by_side(main_job, beside_job):
    """Run two independent jobs at once: ``beside_job()`` in a forked child process, ``main_job()``
    here; returns ``(main_job(), beside_job())``.

    For work that does not depend on each other (BC training beside the GoIRL stages, the barricade
    experiment beside the test metrics): each job keeps its own seeds, checkpoints and files, so the
    numbers are exactly those of running them one after the other, and a crash of either loses
    nothing the job had checkpointed. The child inherits this process's memory (fork: nothing is
    copied or pickled on the way in) and its BLAS thread limit; its result comes back pickled through
    a pipe. An exception in the child is raised here, after ``main_job`` finished, with the child's
    traceback attached. Where ``fork`` does not exist (Windows; macOS defaults to spawn) the jobs run
    one after the other in this process.
    """
    import multiprocessing as mp
    import sys
    import traceback

    if "fork" not in mp.get_all_start_methods():
        return main_job(), beside_job()
    ctx = mp.get_context("fork")
    receive, send = ctx.Pipe(duplex=False)
    sys.stdout.flush()
    sys.stderr.flush()

    def child():
        try:
            message = ("ok", beside_job())
        except BaseException as exc:           # noqa: BLE001 -- everything goes back to the parent
            message = ("error", (exc, traceback.format_exc()))
        try:
            send.send(message)
        except Exception as exc:                # an unpicklable result or exception
            send.send(("error", (RuntimeError(f"side_by_side: cannot return the result: {exc}"),
                                 traceback.format_exc())))

    process = ctx.Process(target=child, daemon=False)
    process.start()
    send.close()
    try:
        main_result = main_job()
    except BaseException:
        process.terminate()
        process.join()
        raise
    try:
        status, payload = receive.recv()
    except EOFError:                            # the child died without a word (killed, out of memory)
        process.join()
        raise RuntimeError(f"side_by_side: the beside job's process ended with exit code {process.exitcode} "
                           "and no result") from None
    process.join()
    if status == "error":
        exc, text = payload
        raise exc from RuntimeError("in the beside job's process:\n" + text)
    return main_result, payload
