"""encoder.agent: Res1d and the ActorNet FPN vs torch (rtol 1e-10) and finite differences."""
import numpy as np
import pytest

import twin_stage1 as twin
from goirl_ref.encoder.agent import (
    init_res1d, res1d_forward, res1d_backward, init_agent_encoder, agent_encoder_forward, agent_encoder_backward,
)
from gradcheck import assert_close, readonly, rel_error


@pytest.mark.parametrize("c_in, c_out, stride, T", [(3, 3, 1, 6), (3, 5, 2, 8), (4, 6, 1, 5), (2, 4, 2, 7)])
def test_res1d_vs_torch(torch, rng, c_in, c_out, stride, T):
    params = init_res1d(rng, c_in, c_out, stride)
    assert ("downsample.0.weight" in params) == (stride != 1 or c_in != c_out)
    x = rng.standard_normal((3, c_in, T))
    y, cache = res1d_forward(readonly(x), params, stride)
    assert y.shape == (3, c_out, -(-T // stride))
    dy = rng.standard_normal(y.shape)
    dx, grads = res1d_backward(readonly(dy), cache)
    t_y, t_grads, (t_dx,) = twin.torch_reference(lambda P, x: twin.res1d(x, P, stride, torch), params, [x], dy, torch)
    assert_close(y, t_y, name="res1d out")
    assert_close(dx, t_dx, name="res1d dx")
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)


def test_res1d_finite_differences(rng):
    params = init_res1d(rng, 2, 3, 2)
    x = rng.standard_normal((2, 2, 6))
    y, cache = res1d_forward(x, params, 2)
    dy = rng.standard_normal(y.shape)
    dx, grads = res1d_backward(dy, cache)
    assert rel_error(dx, twin.numerical_grad4(lambda v: res1d_forward(v, params, 2)[0], x, dy)) < 1e-7
    for k in ("conv1.weight", "bn2.bias", "downsample.0.weight"):
        num = twin.param_numerical_grad(lambda p: res1d_forward(x, p, 2)[0], params, k, dy)
        assert rel_error(grads[k], num) < 1e-7, k


@pytest.mark.parametrize("channels, n_blocks, T", [((4, 6), 1, 8), ((3, 4, 5), 2, 7), ((5,), 1, 5)])
def test_agent_encoder_vs_torch(torch, rng, channels, n_blocks, T):
    """Whole FPN incl. odd T (front padding) and 1-3 scales; gradients for features and every parameter."""
    params = init_agent_encoder(rng, 4, channels, 6, n_blocks)
    features = rng.standard_normal((5, T, 4))
    C_A, cache = agent_encoder_forward(readonly(features), params)
    assert C_A.shape == (5, 6)
    d = rng.standard_normal(C_A.shape)
    dfeat, grads = agent_encoder_backward(readonly(d), cache)
    t_out, t_grads, (t_df,) = twin.torch_reference(lambda P, f: twin.agent_encoder(f, P, torch), params,
                                                   [features], d, torch)
    assert_close(C_A, t_out, name="C_A")
    assert_close(dfeat, t_df, name="dfeatures")
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)


def test_agent_encoder_finite_differences(rng):
    params = init_agent_encoder(rng, 4, (3, 4), 4, 1)
    features = rng.standard_normal((2, 6, 4))
    C_A, cache = agent_encoder_forward(features, params)
    d = rng.standard_normal(C_A.shape)
    dfeat, grads = agent_encoder_backward(d, cache)
    assert rel_error(dfeat, twin.numerical_grad4(lambda v: agent_encoder_forward(v, params)[0], features, d)) < 1e-7
    for k in ("groups.0.0.conv1.weight", "groups.1.0.downsample.0.weight", "lateral.0.norm.weight",
              "output.conv2.weight"):
        num = twin.param_numerical_grad(lambda p: agent_encoder_forward(features, p)[0], params, k, d)
        assert rel_error(grads[k], num) < 1e-7, k


def test_agent_encoder_front_padding_keeps_the_present(rng):
    """Padding zero steps in front of an odd-length history changes nothing but the (unused) length."""
    params = init_agent_encoder(rng, 4, (3, 4), 4, 1)
    features = rng.standard_normal((3, 7, 4))
    padded = np.concatenate([np.zeros((3, 1, 4)), features], axis=1)
    assert_close(agent_encoder_forward(features, params)[0], agent_encoder_forward(padded, params)[0])


def test_agent_encoder_rejects_bad_shapes(rng):
    params = init_agent_encoder(rng, 4, (3, 4), 4, 1)
    with pytest.raises(ValueError, match="features must be"):
        agent_encoder_forward(rng.standard_normal((3, 4)), params)
    with pytest.raises(ValueError, match="groups"):
        agent_encoder_forward(rng.standard_normal((3, 6, 4)), {})
