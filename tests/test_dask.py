"""The dask backend of data-parallel training (``--backend dask``) on a local cluster == one process.

A ``distributed.LocalCluster`` of 2 worker processes (1 thread each) on 127.0.0.1 only, started once
per test process; every test here has a time limit (pytest-timeout), so a cluster that hangs fails the
test instead of blocking the run. dask and distributed are test requirements (requirements-dev.txt)
and imported outright: without them this file fails, it never skips.

The workers start with BLAS allowed 2 threads, so that the check that each shard pins BLAS to one
thread (``parallel._shard_sums``) can fail.
"""
import os
import socket
import sys
import warnings
from dataclasses import replace

import dask
import distributed
import numpy as np
import pytest

from goirl_ref import commands, experiments as ex, model
from goirl_ref.__main__ import build_parser, main
from goirl_ref.parallel import check_backend, joblib_backend, parallel_loss_and_grads
from stage1_scenes import tiny_preprocess_config, tiny_scenes, tiny_stage1_config
from test_train_parallel import assert_same, stage1_problem, stage2_problem  # noqa: F401 (fixtures)

pytestmark = pytest.mark.timeout(180)

BLAS_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@pytest.fixture(scope="module")
def scheduler():
    """The address of a 2-worker local cluster whose workers' BLAS may use 2 threads."""
    two = {name: "2" for name in BLAS_VARIABLES}
    with pytest.MonkeyPatch.context() as mp, warnings.catch_warnings():
        for name in BLAS_VARIABLES:                     # the nanny lets the parent's variables win
            mp.setenv(name, "2")
        # the scheduler's small HTTP server (health checks; no dashboard) takes 8787 on the loopback, or
        # another port when the cluster of a second xdist worker has it already
        warnings.filterwarnings("ignore", message="Port 8787 is already in use")
        with dask.config.set({f"distributed.nanny.pre-spawn-environ.{k}": v for k, v in two.items()}):
            cluster = distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1",
                                               dashboard_address=None, timeout=120)
    with cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        assert cluster.scheduler.http_server.address == "127.0.0.1"       # loopback only
        yield cluster.scheduler_address


def _blas_threads():
    from threadpoolctl import threadpool_info
    return max(pool["num_threads"] for pool in threadpool_info())


def _where_and_blas(items):
    """A mean-type loss_and_grads that reports the process (per item) and its BLAS thread count."""
    items = np.asarray(items, dtype=float)
    parts = {"pid": np.full(len(items), os.getpid()), "blas_threads": float(_blas_threads())}
    return float(items.mean()), parts, {"w": np.array([items.mean()])}


def _executed(address):
    """Tasks every worker of the cluster at ``address`` has run so far, summed."""
    with distributed.Client(address, timeout=30, set_as_default=False) as client:
        return sum(client.run(lambda dask_worker: dask_worker.state.executed_count).values())


def test_shards_run_on_the_workers_with_one_blas_thread(scheduler):
    with distributed.Client(scheduler, timeout=30, set_as_default=False) as client:
        worker_pids = set(client.run(os.getpid).values())
        assert set(client.run(_blas_threads).values()) == {2}            # the workers' own BLAS setting
    with joblib_backend("dask", scheduler) as backend:
        assert backend is None                                          # parallel_loss_and_grads: the active one
        loss, parts, grads = parallel_loss_and_grads(_where_and_blas, np.array([1.0, 2.0, 6.0, 3.0, 8.0]), 2, backend)
    assert loss == pytest.approx(4.0, abs=1e-15) and grads["w"][0] == pytest.approx(4.0, abs=1e-15)
    assert set(parts["pid"].tolist()) <= worker_pids and os.getpid() not in parts["pid"]
    assert parts["blas_threads"] == 1.0                                 # pinned in every shard


def test_stage1_and_stage2_shards_on_the_cluster_equal_one_process(scheduler, stage1_problem,  # noqa: F811
                                                                     stage2_problem):  # noqa: F811
    for fn, batch in (stage1_problem, stage2_problem):
        full = fn(batch)
        with joblib_backend("dask", scheduler) as backend:
            par = parallel_loss_and_grads(fn, batch, n_jobs=2, backend=backend)
        assert_same(par, full)                                          # 1e-12 in float64


def test_stage1_training_on_the_cluster_takes_the_single_process_steps(scheduler, tmp_path):
    """``RunSettings(workers=2, backend="dask")`` (``--workers 2 --backend dask --scheduler ADDRESS``): every
    minibatch is split over the cluster's workers; the trained parameters equal the one-process run's."""
    config = model.GoIRLConfig(preprocess=tiny_preprocess_config(), stage1=tiny_stage1_config())
    scenes = tiny_scenes(np.random.default_rng(3), 5)
    settings = ex.RunSettings(stage1_steps=3, batch_size=5, validate_every=0, checkpoint_every=10, n_val=2)
    one = ex.train_stage1(scenes, scenes, config, tmp_path / "one", settings, progress=False)
    before = _executed(scheduler)
    on_cluster = ex.train_stage1(scenes, scenes, config, tmp_path / "dask",
                                 replace(settings, workers=2, backend="dask", scheduler=scheduler), progress=False)
    assert _executed(scheduler) - before >= 3 * 2                      # 3 steps x 2 shards ran on the workers
    assert set(on_cluster) == set(one)
    for k in one:
        np.testing.assert_allclose(on_cluster[k], one[k], rtol=1e-9, atol=1e-12, err_msg=k)
    start = model.init_goirl(np.random.default_rng([0, 1]), config)[0]
    assert max(np.abs(one[k] - start[k]).max() for k in one) > 1e-4   # the steps moved the parameters


def _free_loopback_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_or_malformed_scheduler_is_a_one_line_error():
    address = f"tcp://127.0.0.1:{_free_loopback_port()}"                # nothing listens there
    with pytest.raises(ValueError, match=f"cannot reach the Dask scheduler at {address} within 1 s"):
        with joblib_backend("dask", address, timeout=1):
            pass
    with pytest.raises(ValueError, match="--scheduler nonsense is not a Dask scheduler address"):
        with joblib_backend("dask", "nonsense", timeout=1):
            pass


def test_backend_flags_that_do_not_fit_are_refused_before_anything_is_written(tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"

    def refused(*flags):
        assert main(["train", "--stage", "1", "--run", str(run), "--data", str(tmp_path), *flags]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and not run.exists(), err
        return err

    assert "--scheduler tcp://127.0.0.1:8786 is the address of a Dask scheduler: it needs --backend dask" in \
        refused("--scheduler", "tcp://127.0.0.1:8786", "--workers", "2")
    assert "--backend dask needs --scheduler ADDRESS" in refused("--backend", "dask", "--workers", "2")
    assert "pass --workers 2 or more (got 1)" in refused("--backend", "dask", "--scheduler", "tcp://127.0.0.1:8786")
    args = build_parser().parse_args(["run", "--backend", "dask", "--scheduler", "tcp://127.0.0.1:8799", "--workers", "3"])
    settings = commands._settings(args)                # the flags reach train_stage1's settings
    assert (settings.backend, settings.scheduler, settings.workers) == ("dask", "tcp://127.0.0.1:8799", 3)
    assert (ex.RunSettings().backend, ex.RunSettings().scheduler) == ("loky", None)
    monkeypatch.setitem(sys.modules, "distributed", None)             # as if dask were not installed
    assert "the dask backend needs the packages dask and distributed" in \
        refused("--backend", "dask", "--scheduler", "tcp://127.0.0.1:8786", "--workers", "2")
    with pytest.raises(ValueError, match="unknown parallel backend 'ray'"):
        check_backend("ray")
    check_backend("loky")                                              # the default needs nothing
