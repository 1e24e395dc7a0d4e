"""LayerNorm / GroupNorm: torch forward and autograd, centred differences, read-only, NaN, bad input."""
import numpy as np
import pytest

from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads
from goirl_ref.nn.norm import (
    group_norm_backward, group_norm_forward, init_group_norm, init_layer_norm, layer_norm_backward,
    layer_norm_forward,
)


def _affine(rng, n):
    return {"weight": rng.normal(size=n), "bias": rng.normal(size=n)}


def _freeze(cache):
    for field in cache:
        if isinstance(field, np.ndarray):
            field.setflags(write=False)
    return cache


# name -> (forward(x, params), backward, torch twin(torch, x, weight, bias), x shape, channels)
CASES = {
    "layer_2d": (lambda x, p: layer_norm_forward(x, p), layer_norm_backward,
                 lambda t, x, w, b: t.nn.functional.layer_norm(x, (8,), w, b, 1e-5), (5, 8), 8),
    "layer_3d_eps": (lambda x, p: layer_norm_forward(x, p, eps=1e-2), layer_norm_backward,
                     lambda t, x, w, b: t.nn.functional.layer_norm(x, (6,), w, b, 1e-2), (2, 3, 6), 6),
    "group_bc": (lambda x, p: group_norm_forward(x, p, 2), group_norm_backward,
                 lambda t, x, w, b: t.nn.functional.group_norm(x, 2, w, b, 1e-5), (3, 4), 4),
    "group_bct": (lambda x, p: group_norm_forward(x, p, 3), group_norm_backward,
                  lambda t, x, w, b: t.nn.functional.group_norm(x, 3, w, b, 1e-5), (2, 6, 5), 6),
    "group_bchw": (lambda x, p: group_norm_forward(x, p, 2), group_norm_backward,
                   lambda t, x, w, b: t.nn.functional.group_norm(x, 2, w, b, 1e-5), (2, 4, 3, 5), 4),
    "group_1": (lambda x, p: group_norm_forward(x, p, 1, eps=1e-3), group_norm_backward,
                lambda t, x, w, b: t.nn.functional.group_norm(x, 1, w, b, 1e-3), (2, 4, 3), 4),
    "group_per_channel": (lambda x, p: group_norm_forward(x, p, 4), group_norm_backward,
                          lambda t, x, w, b: t.nn.functional.group_norm(x, 4, w, b, 1e-5), (2, 4, 3), 4),
}


@pytest.mark.parametrize("name", list(CASES))
def test_matches_torch(name, torch, rng):
    forward, backward, torch_fn, shape, n = CASES[name]
    params = _affine(rng, n)
    x = rng.normal(loc=1.5, scale=2.0, size=shape)
    dout = rng.normal(size=shape)
    out, cache = forward(x, params)
    dx, grads = backward(dout, cache)
    out_t, g = torch_grads(lambda x, weight, bias: torch_fn(torch, x, weight, bias), {"x": x, **params}, dout,
                           torch=torch)
    assert_close(out, out_t, name=f"{name} forward")
    assert_close(dx, g["x"], name=f"{name} dx")
    assert sorted(grads) == ["bias", "weight"]
    for k in grads:
        assert_close(grads[k], g[k], name=f"{name} d{k}")


@pytest.mark.parametrize("name", ["layer_3d_eps", "group_bct", "group_1"])
def test_finite_differences(name, rng):
    forward, backward, _, shape, n = CASES[name]
    params = _affine(rng, n)
    x = rng.normal(size=shape)
    dout = rng.normal(size=shape)
    dx, grads = backward(dout, forward(x, params)[1])
    assert rel_error(dx, numerical_grad(lambda v: forward(v, params)[0], x, dout)) < 1e-7
    for k in params:
        f = lambda v: forward(x, {**params, k: v})[0]   # noqa: E731
        assert rel_error(grads[k], numerical_grad(f, params[k], dout)) < 1e-7, k


@pytest.mark.parametrize("name", ["layer_2d", "group_bchw"])
def test_backward_readonly(name, rng):
    forward, backward, _, shape, n = CASES[name]
    params = _affine(rng, n)
    x, dout = rng.normal(size=shape), rng.normal(size=shape)
    dx_ref, g_ref = backward(dout, forward(x, params)[1])
    x_ro, dout_ro, w_ro, b_ro = readonly(x, dout, params["weight"], params["bias"])
    dx, g = backward(dout_ro, _freeze(forward(x_ro, {"weight": w_ro, "bias": b_ro})[1]))
    np.testing.assert_array_equal(dx, dx_ref)
    for k in g_ref:
        np.testing.assert_array_equal(g[k], g_ref[k])
    np.testing.assert_array_equal(x_ro, x)


def test_constant_rows_normalise_to_the_bias(torch, rng):
    params = _affine(rng, 5)
    x = np.repeat(rng.normal(size=(3, 1)), 5, axis=1)          # zero variance: xhat = 0
    dout = rng.normal(size=x.shape)
    out, cache = layer_norm_forward(x, params)
    np.testing.assert_allclose(out, np.broadcast_to(params["bias"], x.shape), rtol=0, atol=1e-12)
    _, g = torch_grads(lambda x, weight, bias: torch.nn.functional.layer_norm(x, (5,), weight, bias),
                       {"x": x, **params}, dout, torch=torch)
    assert_close(layer_norm_backward(dout, cache)[0], g["x"])


def test_nan_fills_its_normalisation_group_only(rng):
    x = rng.normal(size=(3, 6))
    x[1, 4] = np.nan
    out, _ = layer_norm_forward(x, init_layer_norm(6))
    assert np.all(np.isnan(out[1])) and np.all(np.isfinite(out[[0, 2]]))
    x = rng.normal(size=(2, 6, 4))
    x[1, 2, 3] = np.nan                                         # channel 2 is in group 1 of 3
    out, _ = group_norm_forward(x, init_group_norm(6), 3)
    assert np.all(np.isnan(out[1, 2:4])) and np.isfinite(out[0]).all()
    assert np.isfinite(out[1, [0, 1, 4, 5]]).all()


def test_init_and_bad_input(rng):
    p = init_layer_norm(4)
    np.testing.assert_array_equal(p["weight"], np.ones(4))
    np.testing.assert_array_equal(p["bias"], np.zeros(4))
    assert sorted(init_group_norm(6)) == ["bias", "weight"] and init_group_norm(6)["weight"].shape == (6,)
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        layer_norm_forward(np.zeros((2, 5)), p)
    with pytest.raises(ValueError, match="must divide the C = 6"):
        group_norm_forward(np.zeros((2, 6, 3)), init_group_norm(6), 4)
    with pytest.raises(ValueError, match=r"\(B, C, \*spatial\)"):
        group_norm_forward(np.zeros(6), init_group_norm(6), 2)
    with pytest.raises(ValueError, match="missing"):
        group_norm_forward(np.zeros((2, 6)), {"weight": np.ones(6)}, 2)
