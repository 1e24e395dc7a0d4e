"""encoder.drivable: PointDA blocks and the DA encoder vs torch and finite differences."""
import numpy as np
import pytest

import twin_stage1 as twin
from goirl_ref.encoder.drivable import (
    check_edges, init_pointda, pointda_forward, pointda_backward, init_da_encoder, da_encoder_forward,
    da_encoder_backward,
)
from gradcheck import assert_close, readonly, rel_error
from helpers import lattice


def test_pointda_vs_torch(torch, rng):
    pos, edges = lattice(rng)
    f = rng.standard_normal((len(pos), 5))
    params = init_pointda(rng, 5)
    assert "neighbor.norm.weight" not in params and "fuse.norm.weight" in params    # LayerNorm in rho only
    out, cache = pointda_forward(readonly(f), pos, edges[0], edges[1], params)
    d = rng.standard_normal(out.shape)
    df, grads = pointda_backward(readonly(d), cache)
    src, dst = torch.tensor(edges[0]), torch.tensor(edges[1])
    t_out, t_grads, (t_df,) = twin.torch_reference(
        lambda P, f: twin.pointda(f, torch.tensor(pos), src, dst, P, torch), params, [f], d, torch)
    assert_close(out, t_out, name="pointda out")
    assert_close(df, t_df, name="pointda df")
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)


def test_pointda_finite_differences(rng):
    pos, edges = lattice(rng, n_side=3, drop=1)
    f = rng.standard_normal((len(pos), 3))
    params = init_pointda(rng, 3)
    out, cache = pointda_forward(f, pos, edges[0], edges[1], params)
    d = rng.standard_normal(out.shape)
    df, grads = pointda_backward(d, cache)
    fwd = lambda v, p=params: pointda_forward(v, pos, edges[0], edges[1], p)[0]   # noqa: E731
    assert rel_error(df, twin.numerical_grad4(fwd, f, d)) < 1e-7
    for k in ("neighbor.0.weight", "neighbor.1.bias", "fuse.0.weight", "fuse.norm.bias"):
        assert rel_error(grads[k], twin.param_numerical_grad(lambda p: fwd(f, p), params, k, d)) < 1e-7, k


def test_pointda_node_without_edges_pools_zero(rng):
    """An isolated node: g_i = 0, so f_i' = relu(f_i + rho([f_i, 0])) and it passes no gradient to others."""
    pos, edges = lattice(rng, n_side=3, drop=0)
    pos = np.vstack([pos, [[50.0, 50.0]]])                     # node 9: no edges
    f = rng.standard_normal((len(pos), 3))
    params = init_pointda(rng, 3)
    out, cache = pointda_forward(f, pos, edges[0], edges[1], params)
    from goirl_ref.nn import mlp_forward
    o, _ = mlp_forward(np.concatenate([f[9:], np.zeros((1, 3))], axis=1), {k[5:]: v for k, v in params.items()
                                                                            if k.startswith("fuse.")})
    assert_close(out[9], np.maximum(f[9] + o[0], 0))
    d = np.zeros_like(out)
    d[9] = 1.0
    df, _ = pointda_backward(d, cache)
    assert np.all(df[:9] == 0)


def test_da_encoder_vs_torch(torch, rng):
    pos, edges = lattice(rng)
    params = init_da_encoder(rng, 4, 2)
    C_D, cache = da_encoder_forward(pos, edges, params)
    d = rng.standard_normal(C_D.shape)
    grads = da_encoder_backward(readonly(d), cache)
    src, dst = torch.tensor(edges[0]), torch.tensor(edges[1])
    t_out, t_grads, _ = twin.torch_reference(lambda P: twin.da_encoder(torch.tensor(pos), src, dst, P, torch),
                                             params, [], d, torch)
    assert_close(C_D, t_out, name="C_D")
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)


def test_da_encoder_empty_and_bad_edges(rng):
    params = init_da_encoder(rng, 4, 1)
    C_D, cache = da_encoder_forward(np.zeros((0, 2)), np.zeros((2, 0), np.int64), params)
    assert C_D.shape == (0, 4)
    assert all(np.all(g == 0) for g in da_encoder_backward(np.zeros((0, 4)), cache).values())
    with pytest.raises(ValueError, match=r"da_edges must have shape \(2, E\)"):
        check_edges(np.zeros((3, 4), np.int64), 5)
    with pytest.raises(ValueError, match=r"da_edges values must lie in \[0, 5\)"):
        check_edges(np.array([[0, 1], [2, 5]]), 5)
    with pytest.raises(ValueError, match="integers"):
        check_edges(np.array([[0.0, 1.0], [2.0, 3.0]]), 5)
