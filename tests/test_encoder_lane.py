"""encoder.lane: Eq. 13 node features and the dilated LaneConv (Eq. 14) vs torch and finite differences."""
import numpy as np
import pytest
from scipy import sparse

import twin_stage1 as twin
from goirl_ref.encoder.lane import (
    lane_relations, init_laneconv, laneconv_forward, laneconv_backward, init_lane_encoder,
    lane_encoder_forward, lane_encoder_backward,
)
from gradcheck import assert_close, readonly, rel_error
from helpers import random_lane_graph


def test_laneconv_vs_torch(torch, rng):
    n, f = 9, 5
    relations = random_lane_graph(rng, n)
    params = init_laneconv(rng, f, 2)
    U = rng.standard_normal((n, f))
    out, cache = laneconv_forward(readonly(U), relations, params)
    d = rng.standard_normal(out.shape)
    dU, grads = laneconv_backward(readonly(d), cache)
    t_out, t_grads, (t_dU,) = twin.torch_reference(lambda P, U: twin.laneconv(U, relations, P, torch),
                                                   params, [U], d, torch)
    assert_close(out, t_out, name="laneconv out")
    assert_close(dU, t_dU, name="laneconv dU")
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)


def test_laneconv_matches_eq15_by_hand(rng):
    """The stacked single-matmul form equals the sum of Eq. 14 written term by term."""
    n, f = 7, 3
    relations = random_lane_graph(rng, n)
    params = init_laneconv(rng, f, 2)
    U = rng.standard_normal((n, f))
    _, cache = laneconv_forward(U, relations, params)
    T = U @ params["ctr.weight"].T + sum((m @ U) @ params[f"{name}.weight"].T for name, m in relations)
    assert_close(cache.fuse.x @ cache.fuse.weight.T, T)


def test_laneconv_finite_differences(rng):
    n, f = 8, 4
    relations = random_lane_graph(rng, n)
    params = init_laneconv(rng, f, 2)
    U = rng.standard_normal((n, f))
    out, cache = laneconv_forward(U, relations, params)
    d = rng.standard_normal(out.shape)
    dU, grads = laneconv_backward(d, cache)
    assert rel_error(dU, twin.numerical_grad4(lambda v: laneconv_forward(v, relations, params)[0], U, d)) < 1e-7
    for k in ("pre.1.weight", "suc.0.weight", "left.weight", "ctr2.weight", "norm.weight"):
        num = twin.param_numerical_grad(lambda p: laneconv_forward(U, relations, p)[0], params, k, d)
        assert rel_error(grads[k], num) < 1e-7, k


def test_lane_encoder_vs_torch_and_fd(torch, rng):
    n, f = 8, 4
    relations = random_lane_graph(rng, n)
    params = init_lane_encoder(rng, f, 2, 2)
    nodes, dv = rng.uniform(-10, 10, size=(n, 2)), rng.standard_normal((n, 2))
    C_L, cache = lane_encoder_forward(nodes, dv, relations, params)
    d = rng.standard_normal(C_L.shape)
    grads = lane_encoder_backward(readonly(d), cache)
    t_out, t_grads, _ = twin.torch_reference(lambda P: twin.lane_encoder(torch.tensor(nodes), torch.tensor(dv),
                                                                         relations, P, torch), params, [], d, torch)
    assert_close(C_L, t_out, name="C_L")
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)
    for k in ("psi_dv.0.weight", "psi_v.1.bias", "layers.1.right.weight"):
        num = twin.param_numerical_grad(lambda p: lane_encoder_forward(nodes, dv, relations, p)[0], params, k, d)
        assert rel_error(grads[k], num) < 1e-7, k


def test_lane_encoder_without_lanes(rng):
    """N_l = 0 (a scene without lanes): empty output, zero gradients, no error."""
    empty = sparse.csr_matrix((0, 0))
    relations = lane_relations([empty] * 2, [empty] * 2, empty, empty, 0)
    params = init_lane_encoder(rng, 4, 2, 2)
    C_L, cache = lane_encoder_forward(np.zeros((0, 2)), np.zeros((0, 2)), relations, params)
    assert C_L.shape == (0, 4)
    grads = lane_encoder_backward(np.zeros((0, 4)), cache)
    assert set(grads) == set(params) and all(np.all(g == 0) for g in grads.values())


def test_lane_relations_reject_bad_matrices():
    a = sparse.csr_matrix((3, 3))
    with pytest.raises(ValueError, match="'left' must be a scipy.sparse \\(3, 3\\)"):
        lane_relations([a], [a], np.zeros((3, 3)), a, 3)
    with pytest.raises(ValueError, match="'pre.0'"):
        lane_relations([sparse.csr_matrix((2, 2))], [a], a, a, 3)
    with pytest.raises(ValueError, match="1 predecessor but 2 successor"):
        lane_relations([a], [a, a], a, a, 3)
    params = init_laneconv(np.random.default_rng(0), 2, 1)
    with pytest.raises(ValueError, match="params lack"):
        laneconv_forward(np.zeros((3, 2)), lane_relations([a, a], [a, a], a, a, 3), params)
