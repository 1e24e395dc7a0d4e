"""conv1d / conv2d (stride, padding, odd sizes, batch > 1), conv1x1, upsample1d vs torch and finite
differences; read-only backward, NaN propagation, bad input, init."""
import numpy as np
import pytest

from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads
from goirl_ref.nn.conv import (
    conv1d_backward, conv1d_forward, conv1x1_backward, conv1x1_forward, conv2d_backward, conv2d_forward,
    init_conv, upsample1d_backward, upsample1d_forward,
)


def _freeze(cache):
    for field in cache:
        if isinstance(field, np.ndarray):
            field.setflags(write=False)
    return cache


def _check_against_torch(torch, torch_fn, forward, backward, x, params, rng):
    out, cache = forward(x, params)
    dout = rng.normal(size=out.shape)
    dx, grads = backward(dout, cache)
    assert sorted(grads) == sorted(params)
    out_t, g = torch_grads(torch_fn, {"x": x, **params}, dout, torch=torch)
    assert_close(out, out_t, name="forward")
    assert_close(dx, g["x"], name="dx")
    for k in params:
        assert_close(grads[k], g[k], name=k)


# B, C_in, T, C_out, k, stride, padding, bias
CONV1D = [(2, 3, 9, 4, 3, 1, 0, True), (3, 2, 10, 5, 3, 2, 1, True), (2, 3, 7, 2, 4, 2, 1, False),
          (1, 1, 5, 1, 5, 1, 2, True), (2, 4, 11, 3, 1, 3, 0, True), (2, 2, 8, 3, 3, 3, 2, True)]


@pytest.mark.parametrize("case", CONV1D, ids=str)
def test_conv1d_matches_torch(case, torch, rng):
    b, c_in, t, c_out, k, stride, padding, bias = case
    params = init_conv(rng, c_in, c_out, k, dims=1, bias=bias)
    x = rng.normal(size=(b, c_in, t))
    out, _ = conv1d_forward(x, params, stride=stride, padding=padding)
    assert out.shape == (b, c_out, (t + 2 * padding - k) // stride + 1)
    _check_against_torch(
        torch, lambda x, weight, bias=None: torch.nn.functional.conv1d(x, weight, bias, stride=stride, padding=padding),
        lambda x, p: conv1d_forward(x, p, stride=stride, padding=padding), conv1d_backward, x, params, rng)


# B, C_in, H, W, C_out, kernel, stride, padding, bias
CONV2D = [(2, 3, 7, 9, 4, (3, 3), 1, 0, True), (3, 2, 9, 8, 3, (3, 3), 2, 1, True),
          (2, 3, 10, 7, 4, (2, 3), (2, 1), (1, 0), False), (2, 2, 5, 5, 3, (4, 4), 2, 1, True),
          (1, 3, 6, 6, 2, (1, 1), 2, 0, True), (2, 2, 8, 8, 2, (3, 3), 4, 1, True)]


@pytest.mark.parametrize("case", CONV2D, ids=str)
def test_conv2d_matches_torch(case, torch, rng):
    b, c_in, h, w, c_out, kernel, stride, padding, bias = case
    params = init_conv(rng, c_in, c_out, kernel, dims=2, bias=bias)
    x = rng.normal(size=(b, c_in, h, w))
    _check_against_torch(
        torch, lambda x, weight, bias=None: torch.nn.functional.conv2d(x, weight, bias, stride=stride, padding=padding),
        lambda x, p: conv2d_forward(x, p, stride=stride, padding=padding), conv2d_backward, x, params, rng)


@pytest.mark.parametrize("bias", [True, False])
def test_conv1x1_matches_torch(bias, torch, rng):
    params = init_conv(rng, 5, 3, 1, dims=2, bias=bias)
    x = rng.normal(size=(2, 5, 4, 6))
    _check_against_torch(torch, lambda x, weight, bias=None: torch.nn.functional.conv2d(x, weight, bias),
                         conv1x1_forward, conv1x1_backward, x, params, rng)
    np.testing.assert_allclose(conv1x1_forward(x, params)[0], conv2d_forward(x, params)[0], rtol=1e-12)


@pytest.mark.parametrize("mode", ["nearest", "linear"])
@pytest.mark.parametrize("scale,t", [(2, 5), (3, 4), (2, 1), (1, 6), (4, 7)])
def test_upsample1d_matches_torch(mode, scale, t, torch, rng):
    x = rng.normal(size=(2, 3, t))
    out, cache = upsample1d_forward(x, scale, mode=mode)
    dout = rng.normal(size=out.shape)
    kwargs = {} if mode == "nearest" else {"align_corners": False}
    out_t, g = torch_grads(
        lambda x: torch.nn.functional.interpolate(x, scale_factor=scale, mode=mode, **kwargs), {"x": x}, dout,
        torch=torch)
    assert out.shape == (2, 3, t * scale)
    assert_close(out, out_t, name="upsample forward")
    assert_close(upsample1d_backward(dout, cache), g["x"], name="upsample dx")


# ---------------------------------------------------------------- centred differences

def _finite_difference_check(forward, backward, x, params, rng):
    out, cache = forward(x, params)
    dout = rng.normal(size=out.shape)
    dx, grads = backward(dout, cache)
    assert rel_error(dx, numerical_grad(lambda v: forward(v, params)[0], x, dout)) < 1e-7
    for k in params:
        f = lambda v: forward(x, {**params, k: v})[0]   # noqa: E731
        assert rel_error(grads[k], numerical_grad(f, params[k], dout)) < 1e-7, k


def test_conv1d_finite_differences(rng):
    params = init_conv(rng, 2, 3, 3, dims=1)
    _finite_difference_check(lambda x, p: conv1d_forward(x, p, stride=2, padding=1), conv1d_backward,
                             rng.normal(size=(2, 2, 7)), params, rng)


def test_conv2d_finite_differences(rng):
    params = init_conv(rng, 2, 2, (3, 2), dims=2)
    _finite_difference_check(lambda x, p: conv2d_forward(x, p, stride=2, padding=1), conv2d_backward,
                             rng.normal(size=(2, 2, 5, 4)), params, rng)


def test_conv1x1_finite_differences(rng):
    _finite_difference_check(conv1x1_forward, conv1x1_backward, rng.normal(size=(2, 3, 2, 3)),
                             init_conv(rng, 3, 2, 1, dims=2), rng)


@pytest.mark.parametrize("mode", ["nearest", "linear"])
def test_upsample1d_finite_differences(mode, rng):
    x = rng.normal(size=(2, 2, 4))
    out, cache = upsample1d_forward(x, 3, mode=mode)
    dout = rng.normal(size=out.shape)
    dx_num = numerical_grad(lambda v: upsample1d_forward(v, 3, mode=mode)[0], x, dout)
    assert rel_error(upsample1d_backward(dout, cache), dx_num) < 1e-7


# ---------------------------------------------------------------- read-only, NaN, bad input, init

def test_backward_readonly(rng):
    x = rng.normal(size=(2, 3, 7, 6))
    params = init_conv(rng, 3, 4, 3, dims=2)
    dout = rng.normal(size=(2, 4, 4, 3))
    dx_ref, g_ref = conv2d_backward(dout, conv2d_forward(x, params, stride=2, padding=1)[1])
    x_ro, dout_ro, w_ro, b_ro = readonly(x, dout, params["weight"], params["bias"])
    cache = _freeze(conv2d_forward(x_ro, {"weight": w_ro, "bias": b_ro}, stride=2, padding=1)[1])
    dx, g = conv2d_backward(dout_ro, cache)
    np.testing.assert_array_equal(dx, dx_ref)
    for k in g_ref:
        np.testing.assert_array_equal(g[k], g_ref[k])
    np.testing.assert_array_equal(x_ro, x)
    # conv1d, 1x1 and upsampling: same results from read-only inputs and frozen caches
    x1 = rng.normal(size=(2, 3, 5))
    p1 = init_conv(rng, 3, 2, 3, dims=1)
    d1 = rng.normal(size=(2, 2, 3))
    p11 = init_conv(rng, 3, 4, 1, dims=2)
    d11 = rng.normal(size=(2, 4, 7, 6))
    x1_ro, d1_ro, d11_ro = readonly(x1, d1, d11)
    runs = [(conv1d_backward, lambda x, p: conv1d_forward(x, p, stride=2, padding=1), x1, x1_ro, p1, d1, d1_ro),
            (conv1x1_backward, conv1x1_forward, x, x_ro, p11, d11, d11_ro)]
    for backward, forward, xa, xa_ro, pa, da, da_ro in runs:
        dx_ref, g_ref = backward(da, forward(xa, pa)[1])
        dx, g = backward(da_ro, _freeze(forward(xa_ro, {k: readonly(v) for k, v in pa.items()})[1]))
        np.testing.assert_array_equal(dx, dx_ref)
        for k in g_ref:
            np.testing.assert_array_equal(g[k], g_ref[k])
    d_up = rng.normal(size=(2, 3, 10))
    for mode in ("nearest", "linear"):
        dx_ref = upsample1d_backward(d_up, upsample1d_forward(x1, 2, mode=mode)[1])
        dx = upsample1d_backward(readonly(d_up), _freeze(upsample1d_forward(x1_ro, 2, mode=mode)[1]))
        np.testing.assert_array_equal(dx, dx_ref)
    np.testing.assert_array_equal(x1_ro, x1)


def test_nan_reaches_exactly_the_windows_that_cover_it(rng):
    params = init_conv(rng, 2, 3, 3, dims=1)
    x = rng.normal(size=(2, 2, 9))
    x[1, 0, 4] = np.nan
    out, _ = conv1d_forward(x, params, stride=1, padding=1)      # output t reads x[t-1 .. t+1]
    nan_out = np.zeros(out.shape, dtype=bool)
    nan_out[1, :, 3:6] = True
    np.testing.assert_array_equal(np.isnan(out), nan_out)
    x2 = rng.normal(size=(1, 1, 5, 5))
    x2[0, 0, 4, 4] = np.nan
    out2, _ = conv2d_forward(x2, init_conv(rng, 1, 1, 3, dims=2), stride=2)   # only window (1, 1) covers it
    np.testing.assert_array_equal(np.isnan(out2[0, 0]), [[False, False], [False, True]])
    up, _ = upsample1d_forward(x, 2, mode="linear")
    assert np.isnan(up[1, 0, 7:11]).all() and np.isfinite(up[1, 0, :7]).all() and np.isfinite(up[0]).all()


def test_bad_input_raises(rng):
    p1 = init_conv(rng, 3, 4, 3, dims=1)
    p2 = init_conv(rng, 3, 4, 3, dims=2)
    with pytest.raises(ValueError, match="C_in = 2"):
        conv1d_forward(np.zeros((2, 2, 8)), p1)
    with pytest.raises(ValueError, match=r"\(B, C_in, T\)"):
        conv1d_forward(np.zeros((2, 3, 8, 8)), p1)
    with pytest.raises(ValueError, match="larger than the padded input"):
        conv2d_forward(np.zeros((1, 3, 2, 5)), p2)
    with pytest.raises(ValueError, match="stride"):
        conv2d_forward(np.zeros((1, 3, 6, 6)), p2, stride=0)
    with pytest.raises(ValueError, match="padding"):
        conv2d_forward(np.zeros((1, 3, 6, 6)), p2, padding=(1, 1, 1))
    with pytest.raises(ValueError, match=r"weight must be \(C_out, 3, 1, 1\)"):
        conv1x1_forward(np.zeros((1, 3, 4, 4)), p2)
    with pytest.raises(ValueError, match="integer"):
        upsample1d_forward(np.zeros((1, 2, 4)), 1.5)
    with pytest.raises(ValueError, match="mode"):
        upsample1d_forward(np.zeros((1, 2, 4)), 2, mode="cubic")


def test_init_conv_is_torch_default_uniform(rng):
    p = init_conv(rng, 8, 300, (3, 3), dims=2)
    bound = 1.0 / np.sqrt(8 * 9)
    assert p["weight"].shape == (300, 8, 3, 3) and p["bias"].shape == (300,)
    assert bound * 0.99 < np.abs(p["weight"]).max() <= bound and np.abs(p["bias"]).max() <= bound
    assert abs(p["weight"].var() - bound ** 2 / 3) < 0.05 * bound ** 2 / 3
    assert init_conv(rng, 2, 3, 5, dims=1, bias=False).keys() == {"weight"}
    assert init_conv(rng, 2, 3, 5, dims=1)["weight"].shape == (3, 2, 5)
    with pytest.raises(ValueError, match="dims"):
        init_conv(rng, 2, 3, 3, dims=3)
