"""Linear layer: torch forward/backward, centred differences for x, weight, bias; init; bad input."""
import numpy as np
import pytest

from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads
from goirl_ref.nn.linear import init_linear, linear_backward, linear_forward


@pytest.mark.parametrize("x_shape", [(5, 4), (2, 3, 4), (4,)])
@pytest.mark.parametrize("bias", [True, False])
def test_matches_torch(x_shape, bias, torch, rng):
    params = init_linear(rng, 4, 3, bias=bias)
    x = rng.normal(size=x_shape)
    dout = rng.normal(size=x_shape[:-1] + (3,))
    out, cache = linear_forward(x, params)
    dx, grads = linear_backward(dout, cache)
    assert sorted(grads) == sorted(params)
    inputs = {"x": x, **params}
    out_t, g = torch_grads(lambda x, weight, bias=None: torch.nn.functional.linear(x, weight, bias), inputs, dout,
                           torch=torch)
    assert_close(out, out_t, name="linear forward")
    assert_close(dx, g["x"], name="dx")
    for k in params:
        assert_close(grads[k], g[k], name=k)


def test_finite_differences(rng):
    params = init_linear(rng, 3, 2)
    x = rng.normal(size=(2, 2, 3))
    dout = rng.normal(size=(2, 2, 2))
    dx, grads = linear_backward(dout, linear_forward(x, params)[1])
    assert rel_error(dx, numerical_grad(lambda v: linear_forward(v, params)[0], x, dout)) < 1e-7
    for k in params:
        f = lambda v: linear_forward(x, {**params, k: v})[0]   # noqa: E731
        assert rel_error(grads[k], numerical_grad(f, params[k], dout)) < 1e-7, k


def test_backward_readonly(rng):
    params = init_linear(rng, 4, 3)
    x, dout = rng.normal(size=(6, 4)), rng.normal(size=(6, 3))
    dx_ref, g_ref = linear_backward(dout, linear_forward(x, params)[1])
    x_ro, dout_ro, w_ro, b_ro = readonly(x, dout, params["weight"], params["bias"])
    _, cache = linear_forward(x_ro, {"weight": w_ro, "bias": b_ro})
    for field in cache:
        if isinstance(field, np.ndarray):
            field.setflags(write=False)
    dx, g = linear_backward(dout_ro, cache)
    np.testing.assert_array_equal(dx, dx_ref)
    for k in g_ref:
        np.testing.assert_array_equal(g[k], g_ref[k])
    np.testing.assert_array_equal(x_ro, x)
    np.testing.assert_array_equal(w_ro, params["weight"])


def test_nan_row_propagates_to_its_output_row_only(rng):
    params = init_linear(rng, 4, 3)
    x = rng.normal(size=(5, 4))
    x[2, 1] = np.nan
    out, _ = linear_forward(x, params)
    assert np.all(np.isnan(out[2]))
    assert np.all(np.isfinite(np.delete(out, 2, axis=0)))


def test_init_is_torch_default_uniform(rng):
    p = init_linear(rng, 64, 200)
    bound = 1.0 / 8.0
    assert p["weight"].shape == (200, 64) and p["bias"].shape == (200,)
    assert p["weight"].dtype == np.float64
    assert np.abs(p["weight"]).max() <= bound and np.abs(p["weight"]).max() > 0.99 * bound
    assert abs(p["weight"].var() - bound ** 2 / 3) < 0.05 * bound ** 2 / 3   # U(-b, b) has variance b^2/3
    assert np.abs(p["bias"]).max() <= bound
    assert sorted(init_linear(rng, 3, 2, bias=False)) == ["weight"]
    np.testing.assert_array_equal(init_linear(np.random.default_rng(1), 3, 2)["weight"],
                                  init_linear(np.random.default_rng(1), 3, 2)["weight"])


def test_bad_input_raises(rng):
    params = init_linear(rng, 4, 3)
    with pytest.raises(ValueError, match="must end in F_in = 4"):
        linear_forward(np.zeros((2, 5)), params)
    with pytest.raises(ValueError, match=r"bias must have shape \(3,\)"):
        linear_forward(np.zeros((2, 4)), {**params, "bias": np.zeros(4)})
    with pytest.raises(ValueError, match="unexpected"):
        linear_forward(np.zeros((2, 4)), {**params, "scale": np.zeros(3)})
    with pytest.raises(ValueError, match="missing"):
        linear_forward(np.zeros((2, 4)), {"bias": params["bias"]})
