"""Masked softmax / log-softmax / logsumexp: torch, finite differences, masks, -inf, NaN, read-only."""
import numpy as np
import pytest

from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads
from goirl_ref.nn.softmax import (
    log_softmax_backward, log_softmax_forward, logsumexp_backward, logsumexp_forward,
    softmax_backward, softmax_forward,
)


def _mask(rng, shape, axis=-1, p_keep=0.6):
    """Random bool mask with at least one kept entry in every slice along ``axis``."""
    mask = rng.random(shape) < p_keep
    first = [slice(None)] * len(shape)
    first[axis] = 0
    mask[tuple(first)] = True
    return mask


def _freeze(cache):
    for field in cache:
        if isinstance(field, np.ndarray):
            field.setflags(write=False)
    return cache


# ---------------------------------------------------------------- softmax

@pytest.mark.parametrize("axis", [-1, 1, 0])
def test_softmax_matches_torch(axis, torch, rng):
    x = rng.normal(scale=2.0, size=(3, 4, 5))
    dout = rng.normal(size=x.shape)
    p, cache = softmax_forward(x, axis=axis)
    out_t, g = torch_grads(lambda x: torch.softmax(x, dim=axis), {"x": x}, dout, torch=torch)
    assert_close(p, out_t, name="softmax")
    assert_close(softmax_backward(dout, cache), g["x"], name="softmax dx")


@pytest.mark.parametrize("mask_shape", [(3, 4, 5), (3, 1, 5), (5,)])
def test_masked_softmax_matches_torch_and_is_exactly_zero(mask_shape, torch, rng):
    x = rng.normal(scale=2.0, size=(3, 4, 5))
    mask = _mask(rng, mask_shape)
    full = np.broadcast_to(mask, x.shape)
    dout = rng.normal(size=x.shape)
    p, cache = softmax_forward(x, mask=mask)
    dx = softmax_backward(dout, cache)
    m_t = torch.tensor(full)
    out_t, g = torch_grads(lambda x: torch.softmax(x.masked_fill(~m_t, -np.inf), dim=-1), {"x": x}, dout,
                           torch=torch)
    assert_close(p, out_t, name="masked softmax")
    assert_close(dx, g["x"], name="masked softmax dx")
    assert np.all(p[~full] == 0.0) and np.all(dx[~full] == 0.0)
    assert_close(p.sum(-1), np.ones((3, 4)))


def test_softmax_all_masked_slice_is_zero_not_nan(rng):
    x = rng.normal(size=(3, 4))
    mask = _mask(rng, x.shape)
    mask[1] = False
    p, cache = softmax_forward(x, mask=mask)
    dx = softmax_backward(rng.normal(size=x.shape), cache)
    assert np.all(p[1] == 0.0) and np.all(dx[1] == 0.0)
    assert not np.any(np.isnan(p)) and not np.any(np.isnan(dx))
    # the other rows are unaffected
    p_ref, _ = softmax_forward(x[[0, 2]], mask=mask[[0, 2]])
    np.testing.assert_array_equal(p[[0, 2]], p_ref)


def test_softmax_minus_inf_behaves_like_masked_and_large_values_do_not_overflow(rng):
    x = rng.normal(size=(2, 6))
    mask = _mask(rng, x.shape)
    x_inf = np.where(mask, x, -np.inf)
    np.testing.assert_array_equal(softmax_forward(x_inf)[0], softmax_forward(x, mask=mask)[0])
    with np.errstate(over="raise", invalid="raise"):
        p_big, _ = softmax_forward(x + 1000.0)
    assert_close(p_big, softmax_forward(x)[0])
    np.testing.assert_array_equal(softmax_forward(np.full((2, 3), -np.inf))[0], np.zeros((2, 3)))


def test_softmax_finite_differences(rng):
    x = rng.normal(size=(2, 5))
    mask = _mask(rng, x.shape)
    dout = rng.normal(size=x.shape)
    dx = softmax_backward(dout, softmax_forward(x, mask=mask)[1])
    assert rel_error(dx, numerical_grad(lambda v: softmax_forward(v, mask=mask)[0], x, dout)) < 1e-7


# ---------------------------------------------------------------- log-softmax

def test_log_softmax_matches_torch(torch, rng):
    x = rng.normal(scale=2.0, size=(3, 4, 5))
    mask = _mask(rng, x.shape, axis=1)
    dout = np.where(mask, rng.normal(size=x.shape), 0.0)    # masked outputs are constant -inf
    out, cache = log_softmax_forward(x, axis=1, mask=mask)
    dx = log_softmax_backward(dout, cache)
    m_t = torch.tensor(mask)
    out_t, g = torch_grads(lambda x: torch.log_softmax(x.masked_fill(~m_t, -np.inf), dim=1), {"x": x}, dout,
                           torch=torch)
    assert np.all(out[~mask] == -np.inf) and np.all(dx[~mask] == 0.0)
    assert_close(out[mask], out_t[mask], name="log_softmax")
    assert_close(dx, g["x"], name="log_softmax dx")
    # unmasked: plain torch.log_softmax
    out, cache = log_softmax_forward(x)
    out_t, g = torch_grads(lambda x: torch.log_softmax(x, dim=-1), {"x": x}, dout, torch=torch)
    assert_close(out, out_t)
    assert_close(log_softmax_backward(dout, cache), g["x"])


def test_log_softmax_ignores_upstream_gradient_at_masked_entries(rng):
    x = rng.normal(size=(3, 5))
    mask = _mask(rng, x.shape)
    dout = rng.normal(size=x.shape)
    cache = log_softmax_forward(x, mask=mask)[1]
    np.testing.assert_array_equal(log_softmax_backward(dout, cache),
                                  log_softmax_backward(np.where(mask, dout, 0.0), cache))


def test_log_softmax_finite_differences(rng):
    x = rng.normal(size=(2, 5))
    mask = _mask(rng, x.shape)
    dout = np.where(mask, rng.normal(size=x.shape), 0.0)
    dx = log_softmax_backward(dout, log_softmax_forward(x, mask=mask)[1])
    f = lambda v: np.where(mask, log_softmax_forward(v, mask=mask)[0], 0.0)   # noqa: E731
    assert rel_error(dx, numerical_grad(f, x, dout)) < 1e-7


def test_log_softmax_all_masked_slice_raises(rng):
    x = rng.normal(size=(3, 4))
    mask = np.ones_like(x, dtype=bool)
    mask[2] = False
    with pytest.raises(ValueError, match="every entry masked"):
        log_softmax_forward(x, mask=mask)
    x[0] = -np.inf
    with pytest.raises(ValueError, match="1 slice"):
        log_softmax_forward(x)


# ---------------------------------------------------------------- logsumexp

def test_logsumexp_matches_torch_with_mask_and_minus_inf(torch, rng):
    x = rng.normal(scale=3.0, size=(4, 9, 3))
    x[rng.random(x.shape) < 0.2] = -np.inf                # invalid moves, as in value iteration
    x[:, 0] = rng.normal(size=(4, 3))                     # every slice keeps something
    mask = _mask(rng, x.shape, axis=1)
    dout = rng.normal(size=(4, 3))
    out, cache = logsumexp_forward(x, axis=1, mask=mask)
    m_t = torch.tensor(mask)
    out_t, g = torch_grads(lambda x: torch.logsumexp(x.masked_fill(~m_t, -np.inf), dim=1), {"x": x}, dout,
                           torch=torch)
    assert_close(out, out_t, name="logsumexp")
    assert_close(logsumexp_backward(dout, cache), g["x"], name="logsumexp dx")


def test_logsumexp_all_minus_inf_gives_minus_inf_and_zero_gradient(rng):
    x = rng.normal(size=(3, 9))
    x[1] = -np.inf
    mask = np.ones_like(x, dtype=bool)
    mask[2] = False
    with np.errstate(all="raise"):
        out, cache = logsumexp_forward(x, mask=mask)
        dout = rng.normal(size=3)
        dx = logsumexp_backward(dout, cache)
    assert out[1] == -np.inf and out[2] == -np.inf
    assert np.all(dx[1:] == 0.0)
    assert out[0] == pytest.approx(np.log(np.sum(np.exp(x[0]))), rel=1e-14)
    assert_close(dx[0], dout[0] * np.exp(x[0] - out[0]))


def test_logsumexp_finite_differences_and_plus_inf(torch, rng):
    x = rng.normal(size=(3, 4))
    mask = _mask(rng, x.shape)
    dout = rng.normal(size=3)
    dx = logsumexp_backward(dout, logsumexp_forward(x, mask=mask)[1])
    assert rel_error(dx, numerical_grad(lambda v: logsumexp_forward(v, mask=mask)[0], x, dout)) < 1e-7
    x[0, 1] = np.inf
    with np.errstate(invalid="ignore"):                   # inf / inf: NaN gradient at the +inf entry
        out, cache = logsumexp_forward(x)
    dx = logsumexp_backward(dout, cache)
    np.testing.assert_array_equal(np.isnan(dx), np.arange(12).reshape(3, 4) == 1)
    assert np.all(dx[0, [0, 2, 3]] == 0.0)                # torch: exp(x - inf) = 0 there, NaN at the inf
    assert out[0] == np.inf and np.all(np.isfinite(out[1:]))
    xt = torch.tensor(x, requires_grad=True)
    lse = torch.logsumexp(xt, dim=-1)
    (lse * torch.tensor(dout)).sum().backward()
    assert out[0] == lse[0].item()
    np.testing.assert_array_equal(np.isnan(dx), np.isnan(xt.grad.numpy()))


# ---------------------------------------------------------------- shared behaviour

OPS = {
    "softmax": (softmax_forward, softmax_backward, False),
    "log_softmax": (log_softmax_forward, log_softmax_backward, False),
    "logsumexp": (logsumexp_forward, logsumexp_backward, True),
}


@pytest.mark.parametrize("name", list(OPS))
def test_nan_propagates_over_the_slice_and_masked_nan_is_ignored(name, rng):
    forward, _, reduces = OPS[name]
    x = rng.normal(size=(3, 4))
    mask = np.ones_like(x, dtype=bool)
    mask[2, 3] = False
    clean, _ = forward(x, mask=mask)
    x[0, 1] = np.nan                                       # kept: row 0 becomes NaN
    x[2, 3] = np.nan                                       # masked: ignored
    out, _ = forward(x, mask=mask)
    assert np.all(np.isnan(out[0]))
    np.testing.assert_array_equal(out[1:], clean[1:])


@pytest.mark.parametrize("name", list(OPS))
def test_backward_readonly(name, rng):
    forward, backward, reduces = OPS[name]
    x = rng.normal(size=(3, 5))
    mask = _mask(rng, x.shape)
    dout = rng.normal(size=(3,) if reduces else x.shape)
    expected = backward(dout.copy(), forward(x.copy(), mask=mask.copy())[1])
    x_ro, dout_ro, mask_ro = readonly(x, dout, mask)
    dx = backward(dout_ro, _freeze(forward(x_ro, mask=mask_ro)[1]))
    np.testing.assert_array_equal(dx, expected)
    np.testing.assert_array_equal(x_ro, x)


@pytest.mark.parametrize("name", list(OPS))
def test_bad_mask_and_axis_raise(name, rng):
    forward = OPS[name][0]
    x = rng.normal(size=(3, 4))
    with pytest.raises(ValueError, match="bool"):
        forward(x, mask=np.ones((3, 4)))
    with pytest.raises(ValueError, match="does not broadcast"):
        forward(x, mask=np.ones((2, 4), dtype=bool))
    with pytest.raises(ValueError, match="axis"):
        forward(x, axis=2)
