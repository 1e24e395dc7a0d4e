"""Shared test configuration.

``GOIRL_REQUIRE_TORCH=1`` (set by ``.ci/run``) turns every skip caused by a missing torch into a
failure, so a CI run can never report torch-checked gradients as passing when they did not run.
"""
import os

import numpy as np
import pytest

REQUIRE_TORCH = os.environ.get("GOIRL_REQUIRE_TORCH", "") == "1"

if os.environ.get("PYTEST_XDIST_WORKER"):
    # `pytest -n 2`: two worker processes already fill the two cores, so each one (and every notebook
    # kernel or subprocess it starts, through the environment) keeps BLAS to one thread; the small
    # matrices of these tests run slower when threads contend
    for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_name, "1")
    from threadpoolctl import threadpool_limits
    threadpool_limits(1)


def require_torch():
    """Import torch in float64 mode, or skip (fail under ``GOIRL_REQUIRE_TORCH=1``)."""
    try:
        import torch
    except ImportError:  # pragma: no cover - depends on the machine
        if REQUIRE_TORCH:
            pytest.fail("torch is required (GOIRL_REQUIRE_TORCH=1) but cannot be imported")
        pytest.skip("torch not installed")
    torch.set_default_dtype(torch.float64)
    if os.environ.get("PYTEST_XDIST_WORKER"):
        torch.set_num_threads(1)
    return torch


@pytest.fixture
def torch():
    return require_torch()


@pytest.fixture
def rng():
    return np.random.default_rng(20250713)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if REQUIRE_TORCH and report.skipped and "torch" in str(report.longrepr).lower():
        report.outcome = "failed"
        report.longrepr = f"skipped for lack of torch under GOIRL_REQUIRE_TORCH=1: {report.longrepr}"
