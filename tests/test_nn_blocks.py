"""MLP and LaneGCN residual block: torch twin from the same param dict, centred differences for x and
every parameter, read-only nested caches, key validation, init."""
import numpy as np
import pytest

from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads
from goirl_ref.nn.blocks import (
    init_mlp, init_residual_block, mlp_backward, mlp_forward, residual_block_backward, residual_block_forward,
)


def _perturbed(params, rng):
    """Init params with every entry moved, so LayerNorm weights / biases are not the trivial ones / zeros."""
    return {k: v + 0.3 * rng.normal(size=v.shape) for k, v in params.items()}


def _freeze(cache):
    """Make every array reachable from a (nested) cache read-only."""
    if isinstance(cache, np.ndarray):
        cache.setflags(write=False)
    elif isinstance(cache, tuple):
        for field in cache:
            _freeze(field)
    return cache


def _torch_mlp(torch, x, p, norm, final_activation):
    F = torch.nn.functional
    h = F.linear(x, p["0.weight"], p["0.bias"])
    if norm == "layer":
        h = F.layer_norm(h, h.shape[-1:], p["norm.weight"], p["norm.bias"])
    out = F.linear(torch.relu(h), p["1.weight"], p["1.bias"])
    return torch.relu(out) if final_activation else out


def _torch_residual(torch, x, p):
    F = torch.nn.functional
    n = p["lin1.weight"].shape[0]
    h = torch.relu(F.layer_norm(F.linear(x, p["lin1.weight"]), (n,), p["norm1.weight"], p["norm1.bias"]))
    h = F.layer_norm(F.linear(h, p["lin2.weight"]), (n,), p["norm2.weight"], p["norm2.bias"])
    if "shortcut.weight" in p:
        skip = F.layer_norm(F.linear(x, p["shortcut.weight"]), (n,), p["shortcut_norm.weight"], p["shortcut_norm.bias"])
    else:
        skip = x
    return torch.relu(h + skip)


@pytest.mark.parametrize("norm", ["layer", None])
@pytest.mark.parametrize("final_activation", [False, True])
@pytest.mark.parametrize("x_shape", [(7, 5), (2, 3, 5)])
def test_mlp_matches_torch(norm, final_activation, x_shape, torch, rng):
    params = _perturbed(init_mlp(rng, 5, 8, 3, norm=norm), rng)
    x = rng.normal(size=x_shape)
    out, cache = mlp_forward(x, params, norm=norm, final_activation=final_activation)
    dout = rng.normal(size=out.shape)
    dx, grads = mlp_backward(dout, cache)
    assert sorted(grads) == sorted(params)
    out_t, g = torch_grads(lambda x, **p: _torch_mlp(torch, x, p, norm, final_activation), {"x": x, **params},
                           dout, torch=torch)
    assert_close(out, out_t, name="mlp forward")
    assert_close(dx, g["x"], name="mlp dx")
    for k in params:
        assert_close(grads[k], g[k], name=k)


@pytest.mark.parametrize("f_in,f_out", [(6, 6), (4, 6)])
@pytest.mark.parametrize("x_shape", [(9,), (2, 4)])
def test_residual_block_matches_torch(f_in, f_out, x_shape, torch, rng):
    params = _perturbed(init_residual_block(rng, f_in, f_out), rng)
    assert ("shortcut.weight" in params) == (f_in != f_out)
    x = rng.normal(size=x_shape + (f_in,))
    out, cache = residual_block_forward(x, params)
    dout = rng.normal(size=out.shape)
    dx, grads = residual_block_backward(dout, cache)
    assert sorted(grads) == sorted(params)
    assert 0 < np.mean(out > 0) < 1                              # the final ReLU is active on some entries only
    out_t, g = torch_grads(lambda x, **p: _torch_residual(torch, x, p), {"x": x, **params}, dout, torch=torch)
    assert_close(out, out_t, name="residual forward")
    assert_close(dx, g["x"], name="residual dx")
    for k in params:
        assert_close(grads[k], g[k], name=k)


def _finite_difference_check(forward, backward, x, params, rng):
    """Centred differences with h = 1e-5 (about eps^(1/3), the step that balances truncation against
    rounding): the blocks' objective sum(y * dout) is O(10), so with h = 1e-6 its rounding alone is ~1e-9."""
    out, cache = forward(x, params)
    dout = rng.normal(size=out.shape)
    dx, grads = backward(dout, cache)
    assert rel_error(dx, numerical_grad(lambda v: forward(v, params)[0], x, dout, h=1e-5)) < 1e-7
    for k in params:
        f = lambda v: forward(x, {**params, k: v})[0]   # noqa: E731
        assert rel_error(grads[k], numerical_grad(f, params[k], dout, h=1e-5)) < 1e-7, k


@pytest.mark.parametrize("norm", ["layer", None])
def test_mlp_finite_differences(norm, rng):
    params = _perturbed(init_mlp(rng, 3, 4, 2, norm=norm), rng)
    _finite_difference_check(lambda x, p: mlp_forward(x, p, norm=norm, final_activation=True), mlp_backward,
                             rng.normal(size=(3, 3)), params, rng)


@pytest.mark.parametrize("f_in,f_out", [(6, 6), (4, 6)])
def test_residual_block_finite_differences(f_in, f_out, rng):
    params = _perturbed(init_residual_block(rng, f_in, f_out), rng)
    x = rng.normal(size=(3, f_in))
    # With a single active hidden unit, relu(LN_1(.)) is c * e_k and LN_2(W_2 c e_k) does not depend on c
    # (up to eps): the main branch's gradient is then ~eps-small, below what centred differences resolve.
    # Keep to inputs with >= 2 active hidden units per row (the analogue of staying away from kinks).
    assert np.min(np.sum(residual_block_forward(x, params)[1].relu1.x > 0, axis=-1)) >= 2
    _finite_difference_check(residual_block_forward, residual_block_backward, x, params, rng)


def test_backward_readonly_nested_caches(rng):
    for forward, backward, params, x in [
            (mlp_forward, mlp_backward, init_mlp(rng, 4, 5, 3), rng.normal(size=(6, 4))),
            (residual_block_forward, residual_block_backward, init_residual_block(rng, 4, 5), rng.normal(size=(6, 4)))]:
        params = _perturbed(params, rng)
        out, cache = forward(x, params)
        dout = rng.normal(size=out.shape)
        dx_ref, g_ref = backward(dout, cache)
        x_ro, dout_ro = readonly(x, dout)
        p_ro = {k: readonly(v) for k, v in params.items()}
        dx, g = backward(dout_ro, _freeze(forward(x_ro, p_ro)[1]))
        np.testing.assert_array_equal(dx, dx_ref)
        for k in g_ref:
            np.testing.assert_array_equal(g[k], g_ref[k])
        for k in params:
            np.testing.assert_array_equal(p_ro[k], params[k])


def test_nan_row_propagates_to_its_output_row_only(rng):
    x = rng.normal(size=(4, 5))
    x[2, 3] = np.nan
    for out in (mlp_forward(x, init_mlp(rng, 5, 6, 3))[0], residual_block_forward(x, init_residual_block(rng, 5, 3))[0],
                residual_block_forward(x, init_residual_block(rng, 5, 5))[0]):
        assert np.all(np.isnan(out[2])) and np.all(np.isfinite(np.delete(out, 2, axis=0)))


def test_keys_are_validated(rng):
    mlp = init_mlp(rng, 4, 5, 3)
    with pytest.raises(ValueError, match="unexpected"):
        mlp_forward(np.zeros((2, 4)), mlp, norm=None)             # norm keys given but norm=None
    with pytest.raises(ValueError, match="missing"):
        mlp_forward(np.zeros((2, 4)), init_mlp(rng, 4, 5, 3, norm=None), norm="layer")
    with pytest.raises(ValueError, match="norm must be"):
        mlp_forward(np.zeros((2, 4)), mlp, norm="batch")
    square = init_residual_block(rng, 4, 4)
    with pytest.raises(ValueError, match="exactly when F_in != F_out"):
        residual_block_forward(np.zeros((2, 4)), {**square, **{k: v for k, v in init_residual_block(rng, 3, 4).items()
                                                                if k.startswith("shortcut")}})
    wide = init_residual_block(rng, 3, 4)
    del wide["shortcut_norm.bias"]
    with pytest.raises(ValueError, match="exactly when F_in != F_out"):
        residual_block_forward(np.zeros((2, 3)), wide)


def test_init_keys_and_shapes(rng):
    p = init_mlp(rng, 5, 8, 3)
    assert {k: v.shape for k, v in p.items()} == {
        "0.weight": (8, 5), "0.bias": (8,), "norm.weight": (8,), "norm.bias": (8,), "1.weight": (3, 8), "1.bias": (3,)}
    r = init_residual_block(rng, 3, 4)
    assert {k: v.shape for k, v in r.items()} == {
        "lin1.weight": (4, 3), "norm1.weight": (4,), "norm1.bias": (4,), "lin2.weight": (4, 4),
        "norm2.weight": (4,), "norm2.bias": (4,), "shortcut.weight": (4, 3), "shortcut_norm.weight": (4,),
        "shortcut_norm.bias": (4,)}
    assert sorted(init_residual_block(rng, 4, 4)) == sorted(k for k in r if not k.startswith("shortcut"))
