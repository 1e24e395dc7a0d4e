"""encoder.fusion: distance-threshold edges, graph attention and the seven fusion steps vs torch."""
import numpy as np
import pytest

import twin_stage1 as twin
from goirl_ref.encoder.fusion import (
    radius_edges, init_attention_layer, attention_forward, attention_backward, init_attention_stack,
    attention_stack_forward, attention_stack_backward, init_fusion, build_fusion_graph, fusion_forward,
    fusion_backward,
)
from gradcheck import assert_close, readonly, rel_error
from helpers import lattice, random_lane_graph


def test_radius_edges_equal_brute_force(rng):
    dst_pos, src_pos = rng.uniform(-5, 5, size=(30, 2)), rng.uniform(-5, 5, size=(20, 2))
    dst_batch, src_batch = rng.integers(0, 3, size=30), rng.integers(0, 3, size=20)
    src, dst = radius_edges(dst_pos, dst_batch, src_pos, src_batch, 2.5)
    d = np.linalg.norm(dst_pos[:, None] - src_pos[None], axis=-1)
    want_dst, want_src = np.nonzero((d <= 2.5) & (dst_batch[:, None] == src_batch[None, :]))   # sorted by dst
    assert np.array_equal(dst, want_dst) and np.array_equal(src, want_src)
    assert src.size > 10 and np.all(dst_batch[dst] == src_batch[src])
    e_src, e_dst = radius_edges(np.zeros((0, 2)), np.zeros(0, int), src_pos, src_batch, 2.5)
    assert e_src.size == 0 and e_dst.size == 0


def attention_case(rng, n_t=6, n_s=5, f_t=4, f_s=3, d=5, isolated=True):
    h, g = rng.standard_normal((n_t, f_t)), rng.standard_normal((n_s, f_s))
    tp, sp = rng.uniform(-3, 3, size=(n_t, 2)), rng.uniform(-3, 3, size=(n_s, 2))
    dst, src = np.nonzero(rng.random((n_t, n_s)) < 0.6)
    if isolated:                                             # target 0 receives nothing
        keep = dst != 0
        dst, src = dst[keep], src[keep]
    return h, tp, g, sp, src, dst, init_attention_layer(rng, f_t, f_s, d)


def test_attention_vs_torch(torch, rng):
    h, tp, g, sp, src, dst, params = attention_case(rng)
    out, cache = attention_forward(readonly(h), tp, readonly(g), sp, src, dst, params)
    dout = rng.standard_normal(out.shape)
    dh, dg, grads = attention_backward(readonly(dout), cache)
    fn = lambda P, h, g: twin.attention(h, torch.tensor(tp), g, torch.tensor(sp), torch.tensor(src),   # noqa: E731
                                        torch.tensor(dst), P, torch)
    t_out, t_grads, (t_dh, t_dg) = twin.torch_reference(fn, params, [h, g], dout, torch)
    assert_close(out, t_out, name="attention out")
    assert_close(dh, t_dh, name="dh")
    assert_close(dg, t_dg, name="dg")
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)
    alpha = cache.softmax.p                                    # each target's weights sum to 1
    sums = np.bincount(dst, weights=alpha, minlength=len(h))
    assert_close(sums[np.unique(dst)], np.ones(np.unique(dst).size))


def test_attention_finite_differences(rng):
    """F_t = 5: LayerNorm over 3 features leaves one degree of freedom and gradients ~1e-4 of the
    function's scale, below what differences resolve. The five-point stencil runs at h = 1e-3
    (roundoff ~1e-13), so the test first checks that no ReLU input lies within 1e-2 of its kink."""
    h, tp, g, sp, src, dst, params = attention_case(rng, n_t=4, n_s=3, f_t=5, f_s=3, d=4)
    out, cache = attention_forward(h, tp, g, sp, src, dst, params)
    kinks = np.concatenate([cache.relu1.x.ravel(), cache.relu_out.x.ravel(), cache.dist.relu.x.ravel()])
    assert np.abs(kinks).min() > 1e-2
    dout = rng.standard_normal(out.shape)
    dh, dg, grads = attention_backward(dout, cache)
    fwd = lambda h=h, g=g, p=params: attention_forward(h, tp, g, sp, src, dst, p)[0]   # noqa: E731
    assert rel_error(dh, twin.numerical_grad4(lambda v: fwd(h=v), h, dout, h=1e-3)) < 1e-7
    assert rel_error(dg, twin.numerical_grad4(lambda v: fwd(g=v), g, dout, h=1e-3)) < 1e-7
    for k in ("dist.0.weight", "query.weight", "key.weight", "value.bias", "message.weight", "skip.weight"):
        num = twin.param_numerical_grad(lambda p: fwd(p=p), params, k, dout, h=1e-3)
        assert rel_error(grads[k], num) < 1e-7, k


def test_attention_without_edges_and_targets(rng):
    h, tp, g, sp, _, _, params = attention_case(rng)
    none = np.zeros(0, np.int64)
    out, cache = attention_forward(h, tp, g, sp, none, none, params)
    dh, dg, grads = attention_backward(np.ones_like(out), cache)
    assert np.all(dg == 0) and np.all(grads["query.weight"] == 0) and np.any(dh != 0)
    out, cache = attention_forward(np.zeros((0, 4)), np.zeros((0, 2)), g, sp, none, none, params)
    assert out.shape == (0, 4)
    dh, dg, grads = attention_backward(np.zeros((0, 4)), cache)
    assert dh.shape == (0, 4) and np.all(dg == 0)


def test_self_attention_stack_vs_torch(torch, rng):
    """A2A: sources are the current targets in every layer (gradient folds into dh)."""
    h = rng.standard_normal((5, 4))
    pos = rng.uniform(-3, 3, size=(5, 2))
    src, dst = radius_edges(pos, np.zeros(5, int), pos, np.zeros(5, int), 3.0)
    params = init_attention_stack(rng, 4, 4, 4, 2)
    out, caches = attention_stack_forward(h, pos, h, pos, (src, dst), params, self_attention=True)
    dout = rng.standard_normal(out.shape)
    dh, dg, grads = attention_stack_backward(dout, caches, self_attention=True)
    assert dg is None
    fn = lambda P, h: twin.attention_stack(h, torch.tensor(pos), h, torch.tensor(pos),   # noqa: E731
                                           (torch.tensor(src), torch.tensor(dst)), P, torch, self_attention=True)
    t_out, t_grads, (t_dh,) = twin.torch_reference(fn, params, [h], dout, torch)
    assert_close(out, t_out)
    assert_close(dh, t_dh)
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)


def test_fusion_vs_torch(torch, rng):
    """All seven steps (A2L, L2L, D2L, L2D, D2D, L2A, A2A), two scenes, gradients into every input."""
    f, f_d = 5, 3
    n_l = 8
    relations = random_lane_graph(rng, n_l)
    da_pos, da_edges = lattice(rng, n_side=4, drop=2)
    agent_pos = rng.uniform(0, 4, size=(4, 2))
    lane_pos = rng.uniform(0, 4, size=(n_l, 2))
    batches = dict(agent=np.array([0, 0, 1, 1]), lane=np.repeat([0, 1], n_l // 2),
                   da=(np.arange(len(da_pos)) >= 7).astype(int))
    radii = dict(a2l=2.0, d2l=1.5, l2d=1.5, l2a=2.0, a2a=3.0)
    graph = build_fusion_graph(agent_pos, batches["agent"], lane_pos, batches["lane"], da_pos, batches["da"],
                               relations, da_edges[0], da_edges[1], radii)
    assert all(graph.edges[s][0].size > 0 for s in graph.edges)
    params = init_fusion(rng, f, f_d, 4, 2, att_layers=1, l2l_layers=1, d2d_blocks=1)
    A, L, D = rng.standard_normal((4, f)), rng.standard_normal((n_l, f)), rng.standard_normal((len(da_pos), f_d))
    (A1, L1, D1), cache = fusion_forward(A, L, D, graph, params)
    dA1, dL1, dD1 = (rng.standard_normal(x.shape) for x in (A1, L1, D1))
    dA, dL, dD, grads = fusion_backward(dA1, dL1, dD1, cache)

    def fn(P, A, L, D):
        T = lambda a: torch.tensor(np.asarray(a))                                 # noqa: E731
        E = {s: (T(src), T(dst)) for s, (src, dst) in graph.edges.items()}
        pa, pl, pd = T(agent_pos), T(lane_pos), T(da_pos)
        L = twin.attention_stack(L, pl, A, pa, E["a2l"], twin.sub(P, "a2l"), torch)
        L = twin.laneconv_stack(L, relations, twin.sub(P, "l2l"), torch)
        L = twin.attention_stack(L, pl, D, pd, E["d2l"], twin.sub(P, "d2l"), torch)
        D = twin.attention_stack(D, pd, L, pl, E["l2d"], twin.sub(P, "l2d"), torch)
        D = twin.pointda_stack(D, pd, T(da_edges[0]), T(da_edges[1]), twin.sub(P, "d2d"), torch)
        A = twin.attention_stack(A, pa, L, pl, E["l2a"], twin.sub(P, "l2a"), torch)
        A = twin.attention_stack(A, pa, A, pa, E["a2a"], twin.sub(P, "a2a"), torch, self_attention=True)
        return torch.cat([A.reshape(-1), L.reshape(-1), D.reshape(-1)])

    dout = np.concatenate([dA1.ravel(), dL1.ravel(), dD1.ravel()])
    t_out, t_grads, (t_dA, t_dL, t_dD) = twin.torch_reference(fn, params, [A, L, D], dout, torch)
    assert_close(np.concatenate([A1.ravel(), L1.ravel(), D1.ravel()]), t_out, name="fused")
    assert_close(dA, t_dA, name="dC_A")
    assert_close(dL, t_dL, name="dC_L")
    assert_close(dD, t_dD, name="dC_D")
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)


def test_fusion_none_gradients_mean_zero(rng):
    relations = random_lane_graph(rng, 6)
    da_pos, da_edges = lattice(rng, n_side=3, drop=0)
    graph = build_fusion_graph(rng.uniform(0, 3, (2, 2)), np.zeros(2, int), rng.uniform(0, 3, (6, 2)),
                               np.zeros(6, int), da_pos, np.zeros(len(da_pos), int), relations, da_edges[0],
                               da_edges[1], dict(a2l=2.0, d2l=1.5, l2d=1.5, l2a=2.0, a2a=3.0))
    params = init_fusion(rng, 4, 3, 4, 2, 1, 1, 1)
    A, L, D = rng.standard_normal((2, 4)), rng.standard_normal((6, 4)), rng.standard_normal((len(da_pos), 3))
    (A1, L1, D1), cache = fusion_forward(A, L, D, graph, params)
    dA1 = rng.standard_normal(A1.shape)
    with_none = fusion_backward(dA1, None, None, cache)
    with_zeros = fusion_backward(dA1, np.zeros_like(L1), np.zeros_like(D1), cache)
    for a, b in zip(with_none[:3], with_zeros[:3]):
        assert_close(a, b)
