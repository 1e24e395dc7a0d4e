"""Activations: forward == torch, backward == torch autograd and centred differences, read-only safe."""
import warnings

import numpy as np
import pytest

from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads
from goirl_ref.nn.activations import (
    leaky_relu_backward, leaky_relu_forward, logsigmoid_backward, logsigmoid_forward,
    relu_backward, relu_forward, sigmoid_backward, sigmoid_forward, tanh_backward, tanh_forward,
)

# name -> (forward, backward, torch twin)
OPS = {
    "relu": (relu_forward, relu_backward, lambda t, x: t.relu(x)),
    "leaky_relu": (leaky_relu_forward, leaky_relu_backward,
                   lambda t, x: t.nn.functional.leaky_relu(x, 0.01)),
    "leaky_relu_0.2": (lambda x: leaky_relu_forward(x, negative_slope=0.2), leaky_relu_backward,
                       lambda t, x: t.nn.functional.leaky_relu(x, 0.2)),
    "tanh": (tanh_forward, tanh_backward, lambda t, x: t.tanh(x)),
    "sigmoid": (sigmoid_forward, sigmoid_backward, lambda t, x: t.sigmoid(x)),
    "logsigmoid": (logsigmoid_forward, logsigmoid_backward,
                   lambda t, x: t.nn.functional.logsigmoid(x)),
}


def _away_from_zero(rng, shape, scale=2.0):
    """Normal samples pushed at least 0.1 away from the ReLU kink at 0."""
    x = rng.normal(scale=scale, size=shape)
    return np.sign(x) * (0.1 + np.abs(x))


def _freeze(cache):
    for field in cache:
        if isinstance(field, np.ndarray):
            field.setflags(write=False)
    return cache


@pytest.mark.parametrize("name", list(OPS))
def test_matches_torch(name, torch, rng):
    forward, backward, torch_fn = OPS[name]
    x = _away_from_zero(rng, (3, 4, 5))
    dout = rng.normal(size=x.shape)
    out, cache = forward(x)
    dx = backward(dout, cache)
    out_t, grads_t = torch_grads(lambda x: torch_fn(torch, x), {"x": x}, dout, torch=torch)
    assert_close(out, out_t, name=f"{name} forward")
    assert_close(dx, grads_t["x"], name=f"{name} dx")


@pytest.mark.parametrize("name", list(OPS))
def test_finite_differences(name, rng):
    forward, backward, _ = OPS[name]
    x = _away_from_zero(rng, (2, 3))
    dout = rng.normal(size=x.shape)
    dx = backward(dout, forward(x)[1])
    # h = 1e-5 (~eps^(1/3)): LeakyReLU's 0.01-slope entries are small, so rounding (~eps/h) must stay low
    dx_num = numerical_grad(lambda v: forward(v)[0], x, dout, h=1e-5)
    assert rel_error(dx, dx_num) < 1e-7


@pytest.mark.parametrize("name", list(OPS))
def test_backward_readonly_inputs_and_cache(name, rng):
    forward, backward, _ = OPS[name]
    x = _away_from_zero(rng, (4, 3))
    dout = rng.normal(size=x.shape)
    expected = backward(dout.copy(), forward(x.copy())[1])
    x_ro, dout_ro = readonly(x, dout)
    dx = backward(dout_ro, _freeze(forward(x_ro)[1]))
    np.testing.assert_array_equal(dx, expected)
    np.testing.assert_array_equal(x_ro, x)
    np.testing.assert_array_equal(dout_ro, dout)


@pytest.mark.parametrize("name", list(OPS))
def test_nan_propagates_elementwise(name, torch, rng):
    forward, backward, torch_fn = OPS[name]
    x = _away_from_zero(rng, (3, 4))
    x[1, 2] = np.nan
    dout = rng.normal(size=x.shape)
    out, cache = forward(x)
    dx = backward(dout, cache)
    finite = np.ones(x.shape, dtype=bool)
    finite[1, 2] = False
    assert np.isnan(out[1, 2]) and np.all(np.isfinite(out[finite]))
    assert np.all(np.isfinite(dx[finite]))
    # at the NaN entry: ReLU 0, LeakyReLU the slope (NaN > 0 is False), the others NaN -- as torch
    out_t, grads_t = torch_grads(lambda x: torch_fn(torch, x), {"x": x}, dout, torch=torch)
    for ours, theirs in ((out, out_t), (dx, grads_t["x"])):
        np.testing.assert_array_equal(np.isnan(ours), np.isnan(theirs))
        assert_close(ours[finite], theirs[finite], name=f"{name} with a NaN input")
    assert np.isnan(dx[1, 2]) == (name in ("tanh", "sigmoid", "logsigmoid"))


def test_sigmoid_and_logsigmoid_extremes(torch):
    x = np.array([-800.0, -40.0, -1e-3, 0.0, 1e-3, 40.0, 800.0])
    with np.errstate(over="raise", invalid="raise", divide="raise"):
        s, s_cache = sigmoid_forward(x)
        ls, ls_cache = logsigmoid_forward(x)
        ds = sigmoid_backward(np.ones_like(x), s_cache)
        dls = logsigmoid_backward(np.ones_like(x), ls_cache)
    xt = torch.tensor(x, requires_grad=True)
    torch.nn.functional.logsigmoid(xt).sum().backward()
    assert_close(ls, torch.nn.functional.logsigmoid(torch.tensor(x)).numpy(), name="logsigmoid")
    assert_close(dls, xt.grad.numpy(), name="dlogsigmoid")
    assert_close(s, torch.sigmoid(torch.tensor(x)).numpy(), name="sigmoid")
    assert ls[0] == -800.0 and ls[-1] == pytest.approx(-np.exp(-800.0), abs=0) and ls[-2] < 0
    assert ls[3] == pytest.approx(-np.log(2.0), rel=1e-15)
    assert s[0] == 0.0 and s[-1] == 1.0 and ds[0] == 0.0
    assert np.all(ls <= 0.0)


def test_integer_input_is_promoted_to_float64():
    out, _ = relu_forward(np.array([-2, 3]))
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, [0.0, 3.0])


def test_fast_tanh_is_tanh_to_the_last_bits(torch, rng):
    """``nn.activations.tanh`` (2 sigma(2x) - 1, the decoder's hot tanh): absolute error <= 4e-16 in
    float64 and 2.4e-7 in float32 against np.tanh and torch.tanh over 14 decades and the extremes;
    NaN propagates, +-inf give +-1, ``out=`` writes in place."""
    from goirl_ref.nn.activations import tanh
    x = np.concatenate([rng.normal(size=20000) * s for s in 10.0 ** np.arange(-12, 3)]
                       + [np.array([0.0, -0.0, 1e-300, -1e-300, 20.0, -20.0, 709.0, -710.0, 1e308])])
    y = tanh(x)
    assert y.dtype == np.float64
    assert np.max(np.abs(y - np.tanh(x))) <= 4e-16
    assert np.max(np.abs(y - torch.tanh(torch.tensor(x)).numpy())) <= 4e-16
    assert np.all(np.abs(y) <= 1.0)
    x32 = x[np.abs(x) < 1e38].astype(np.float32)
    y32 = tanh(x32)
    assert y32.dtype == np.float32 and np.max(np.abs(y32 - np.tanh(x32))) <= 2.4e-7
    assert np.all(np.abs(y32) <= 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                          # exp(-2x) = inf must not warn
        ext = tanh(np.array([np.inf, -np.inf, 3e38, -3e38, 50.0, -50.0, np.nan], dtype=np.float32))
    np.testing.assert_array_equal(ext[:6], [1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
    assert np.isnan(ext[6])
    np.testing.assert_array_equal(tanh(np.array([np.inf, -np.inf])), [1.0, -1.0])
    assert np.isnan(tanh(np.array([np.nan]))[0])
    buf = x.copy()
    assert tanh(buf, out=buf) is buf
    np.testing.assert_array_equal(buf, y)


def test_gru_sigmoid_matches_torch_in_both_dtypes(torch, rng):
    """The GRU gates' logistic function (``nn.rnn._sigmoid``): float64 within one ulp of 1 (2.2e-16) of torch.sigmoid,
    float32 within 1.2e-7 absolute of the float64 value; 0 / 1 at the extremes without a warning;
    NaN propagates; ``out=`` may be the input."""
    from goirl_ref.nn.rnn import _sigmoid
    x = np.concatenate([rng.normal(size=20000) * s for s in 10.0 ** np.arange(-6, 3)])
    ref = torch.sigmoid(torch.tensor(x)).numpy()
    assert np.max(np.abs(_sigmoid(x) - ref)) <= 2.3e-16                  # one ulp of 1
    y32 = _sigmoid(x.astype(np.float32))
    assert y32.dtype == np.float32 and np.max(np.abs(y32 - torch.sigmoid(torch.tensor(x.astype(np.float32)).double()).numpy())) <= 1.2e-7
    for dtype in (np.float32, np.float64):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            ext = _sigmoid(np.array([np.inf, -np.inf, 1e30, -1e30, -200.0, np.nan], dtype=dtype))
        np.testing.assert_array_equal(ext[:5], [1.0, 0.0, 1.0, 0.0, 0.0] if dtype == np.float32 else
                                      [1.0, 0.0, 1.0, 0.0, ext[4]])
        assert np.isnan(ext[5]) and 0.0 <= ext[4] < (1e-86 if dtype == np.float64 else 1e-38)
        buf = x[:100].astype(dtype)
        expected = _sigmoid(buf.copy())
        assert _sigmoid(buf, out=buf) is buf
        np.testing.assert_array_equal(buf, expected)
