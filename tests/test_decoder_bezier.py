"""Bezier curve (Eq. 8-9): Bernstein basis properties, forward / backward vs torch and differences."""
from math import comb

import numpy as np
import pytest

from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads
from goirl_ref.decoder.bezier import bernstein_basis, bezier_backward, bezier_forward, bezier_times


@pytest.mark.parametrize("n", [1, 2, 5, 8])
def test_bernstein_partition_of_unity_and_endpoints(n):
    t = np.linspace(0.0, 1.0, 17)
    basis = bernstein_basis(n, t)
    assert basis.shape == (17, n + 1)
    np.testing.assert_allclose(basis.sum(axis=1), 1.0, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(basis[0], np.eye(n + 1)[0])      # B(0) = p_0
    np.testing.assert_array_equal(basis[-1], np.eye(n + 1)[n])     # B(1) = p_n
    assert basis.min() >= 0.0 and basis.max() <= 1.0


def test_bernstein_equals_direct_binomial_formula():
    n = 5
    t = np.array([0.0, 0.1, 1 / 3, 0.5, 0.77, 1.0])
    direct = np.array([[comb(n, i) * s**i * (1 - s) ** (n - i) for i in range(n + 1)] for s in t])
    np.testing.assert_allclose(bernstein_basis(n, t), direct, rtol=1e-14, atol=0)


def test_bezier_times_are_ts_over_tf():
    np.testing.assert_array_equal(bezier_times(4), [0.25, 0.5, 0.75, 1.0])


def test_bezier_endpoint_and_straight_line():
    # control points on a line at uniform spacing -> the curve is that line at uniform speed
    cp = np.stack([np.linspace(0, 10, 6), np.linspace(0, -5, 6)], axis=-1)
    traj, _ = bezier_forward(cp, 10)
    np.testing.assert_allclose(traj[-1], cp[-1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj, cp[0] + np.outer(np.arange(1, 11) / 10, cp[-1] - cp[0]), rtol=0, atol=1e-12)


def test_bezier_backward_vs_torch_and_differences(torch, rng):
    cp = rng.normal(size=(3, 4, 6, 2))
    dout = rng.normal(size=(3, 4, 7, 2))
    traj, cache = bezier_forward(cp, 7)
    dcp = bezier_backward(readonly(dout), cache)
    basis = torch.tensor(bernstein_basis(5, bezier_times(7)))
    out_t, grads = torch_grads(lambda cp: torch.einsum("si,abic->absc", basis, cp), {"cp": cp}, dout, torch)
    assert_close(traj, out_t, name="trajectory")
    assert_close(dcp, grads["cp"], name="dcontrol_points")
    num = numerical_grad(lambda x: bezier_forward(x, 7)[0], cp, dout)
    assert rel_error(dcp, num) < 1e-7


def test_bezier_torch_formula_matches_basis(torch):
    # independent oracle: torch evaluating the binomial formula itself
    t = torch.arange(1, 31, dtype=torch.float64) / 30
    i = torch.arange(6, dtype=torch.float64)
    binom = torch.tensor([float(comb(5, k)) for k in range(6)])
    assert_close(bernstein_basis(5, bezier_times(30)), (binom * t[:, None] ** i * (1 - t[:, None]) ** (5 - i)).numpy())


@pytest.mark.parametrize("bad", [0, -1, 2.0, True])
def test_bernstein_rejects_bad_degree(bad):
    with pytest.raises(ValueError, match="degree"):
        bernstein_basis(bad, np.array([0.5]))


def test_bernstein_rejects_t_outside_unit_interval():
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        bernstein_basis(3, np.array([0.5, 1.5]))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        bernstein_basis(3, np.array([np.nan]))


def test_bezier_forward_rejects_bad_shape():
    with pytest.raises(ValueError, match="control_points"):
        bezier_forward(np.zeros((4, 3)), 5)
