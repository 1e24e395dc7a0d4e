"""Process machinery: data-parallel gradients over worker processes (or a Dask cluster), two jobs side by side.

``parallel_loss_and_grads`` splits a mini-batch into shards, runs one ``loss_and_grads`` per shard
(on this machine: shard 0 in the calling process, the others in loky worker processes; BLAS pinned to
one thread each) and returns the size-weighted sums, i.e. exactly the full-batch means. ``train_stage1`` uses it with
``RunSettings.workers > 1`` (``--workers N``).

Users who outgrow one machine run the same code on a Dask cluster through joblib's dask backend
(``pip install dask distributed``; dask is optional, never a dependency of this package).
``joblib_backend("dask", "tcp://scheduler:8786")`` connects a ``distributed.Client`` and makes joblib
send every shard to the cluster's workers (``--backend dask --scheduler ADDRESS``)::

    with joblib_backend("dask", "tcp://scheduler:8786") as backend:     # backend: None, the active one
        loss, parts, grads = parallel_loss_and_grads(fn, scenes, n_jobs=8, backend=backend)

``side_by_side`` runs two independent jobs at once, one in a forked child process.
"""
from __future__ import annotations

from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager

import numpy as np

from goirl_ref.nn.dtypes import as_float

BACKENDS = ("loky", "dask")
SCHEDULER_TIMEOUT = 10.0    # seconds a Dask client waits for its scheduler before giving up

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
                      ``joblib.parallel_config`` context (e.g. "dask": ``joblib_backend``)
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


# ------------------------------------------------------------------------- loky here, or a Dask cluster

def _import_distributed():
    """The ``distributed`` package (Dask's cluster scheduler), or a ValueError saying how to install it."""
    try:
        import distributed
    except ImportError as exc:
        raise ValueError(f"the dask backend needs the packages dask and distributed ({exc}): "
                         "pip install dask distributed") from None
    return distributed


def check_backend(backend: str, scheduler: str | None = None, workers: int | None = None) -> None:
    """Raise ValueError unless ``backend`` (``--backend``), ``scheduler`` (``--scheduler``) and ``workers``
    (``--workers``; None: not checked) make a data-parallel setup: "loky" without a scheduler, or "dask"
    with a scheduler address, 2 or more workers (shards) and dask installed. Reaching the scheduler is
    ``joblib_backend``'s check."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown parallel backend {backend!r} (one of {', '.join(BACKENDS)})")
    if backend != "dask":
        if scheduler is not None:
            raise ValueError(f"--scheduler {scheduler} is the address of a Dask scheduler: it needs --backend dask "
                             f"(the backend is {backend})")
        return
    if scheduler is None:
        raise ValueError("--backend dask needs --scheduler ADDRESS, the address of a running Dask scheduler "
                         "(e.g. tcp://HOST:8786, as `dask scheduler` prints it)")
    if workers is not None and workers < 2:
        raise ValueError(f"--backend dask shares each stage-1 minibatch over --workers shards on the cluster: "
                         f"pass --workers 2 or more (got {workers})")
    _import_distributed()


@contextmanager
def joblib_backend(backend: str = "loky", scheduler: str | None = None, timeout: float = SCHEDULER_TIMEOUT):
    """The ``backend`` argument of ``parallel_loss_and_grads`` for a named backend, set up for the block.

    "loky": yields "loky" (this module's own process pool; nothing to set up). "dask": connects a
    ``distributed.Client`` to ``scheduler`` (waiting at most ``timeout`` seconds), makes it joblib's
    backend for the block (``joblib.parallel_config(backend="dask", client=client)``) and yields None,
    the active backend; the client is closed on leaving. It is not made Dask's default client, so
    nothing else in this process sends work to the cluster. Each shard still pins BLAS to one thread in
    its worker (``_shard_sums``). The workers must be able to import ``goirl_ref`` (a remote cluster
    needs it installed). Raises ValueError (see ``check_backend``) when dask is missing or the
    scheduler cannot be reached in ``timeout`` seconds."""
    check_backend(backend, scheduler)
    if backend == "loky":
        yield "loky"
        return
    distributed = _import_distributed()
    import joblib                                  # installed with scikit-learn
    try:
        client = distributed.Client(scheduler, timeout=timeout, set_as_default=False)
    except ValueError as exc:                      # distributed's word for an address it cannot parse
        raise ValueError(f"--scheduler {scheduler} is not a Dask scheduler address ({exc}); "
                         "expected e.g. tcp://HOST:8786") from None
    except (OSError, TimeoutError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise ValueError(f"cannot reach the Dask scheduler at {scheduler} within {timeout:g} s ({reason})") from None
    with client, joblib.parallel_config(backend="dask", client=client):
        yield None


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
