"""encoder.reward: strided CNN + 1x1 conv + logsigmoid vs torch and finite differences."""
import numpy as np
import pytest

import twin_stage1 as twin
from goirl_ref.encoder.reward import n_downsamples, init_reward_head, reward_head_forward, reward_head_backward
from gradcheck import assert_close, readonly, rel_error


def test_n_downsamples():
    assert n_downsamples(100, 25) == 2 and n_downsamples(16, 4) == 2 and n_downsamples(8, 8) == 0
    assert n_downsamples(7, 2) == 2                               # 7 -> 4 -> 2 (ceil halving)
    with pytest.raises(ValueError, match="cannot be halved"):
        n_downsamples(100, 30)


def torch_head(P, x, groups, torch):
    F = torch.nn.functional
    for s in range(twin.n_indexed(P, "down")):
        x = F.conv2d(x, P[f"down.{s}.weight"], P[f"down.{s}.bias"], stride=2, padding=1)
        if groups:
            x = F.group_norm(x, groups, P[f"down_norm.{s}.weight"], P[f"down_norm.{s}.bias"], eps=1e-5)
        x = F.relu(x)
    z = F.conv2d(x, P["head.weight"], P["head.bias"])
    return torch.cat([x.reshape(-1), F.logsigmoid(z[:, 0]).reshape(-1), F.logsigmoid(z[:, 1]).reshape(-1)])


@pytest.mark.parametrize("groups, size", [(2, 8), (0, 7)])
def test_reward_head_vs_torch(torch, rng, groups, size):
    params = init_reward_head(rng, 3, 4, 2, groups)
    assert ("down_norm.0.weight" in params) == bool(groups)
    x = rng.standard_normal((2, 3, size, size))
    (C_coarse, R, G), cache = reward_head_forward(readonly(x), params, groups)
    h = -(-(-(-size // 2)) // 2)
    assert C_coarse.shape == (2, 4, h, h) and R.shape == G.shape == (2, h, h)
    assert np.all(R < 0) and np.all(G < 0)
    dc, dr, dg = (rng.standard_normal(a.shape) for a in (C_coarse, R, G))
    dx, grads = reward_head_backward(readonly(dc), readonly(dr), readonly(dg), cache)
    dout = np.concatenate([dc.ravel(), dr.ravel(), dg.ravel()])
    t_out, t_grads, (t_dx,) = twin.torch_reference(lambda P, x: torch_head(P, x, groups, torch), params, [x],
                                                   dout, torch)
    assert_close(np.concatenate([C_coarse.ravel(), R.ravel(), G.ravel()]), t_out, name="head out")
    assert_close(dx, t_dx, name="dC_fine")
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)


def test_reward_head_finite_differences(rng):
    params = init_reward_head(rng, 2, 4, 1, 2)
    x = rng.standard_normal((1, 2, 4, 4))
    (C_coarse, R, G), cache = reward_head_forward(x, params, 2)
    dr, dg = rng.standard_normal(R.shape), rng.standard_normal(G.shape)
    dx, grads = reward_head_backward(None, dr, dg, cache)

    def objective(x=x, p=params):                      # sum(R * dr + G * dg) as one array against ones
        (_, r, g), _ = reward_head_forward(x, p, 2)
        return r * dr + g * dg

    ones = np.ones(R.shape)
    assert rel_error(dx, twin.numerical_grad4(lambda v: objective(x=v), x, ones)) < 1e-7
    for k in ("down.0.weight", "down_norm.0.bias", "head.weight", "head.bias"):
        assert rel_error(grads[k], twin.param_numerical_grad(lambda p: objective(p=p), params, k, ones)) < 1e-7, k


def test_reward_head_none_gradients(rng):
    params = init_reward_head(rng, 2, 4, 1, 0)
    (C_coarse, R, G), cache = reward_head_forward(rng.standard_normal((1, 2, 4, 4)), params, 0)
    dr = rng.standard_normal(R.shape)
    a = reward_head_backward(None, dr, None, cache)
    b = reward_head_backward(np.zeros_like(C_coarse), dr, np.zeros_like(G), cache)
    assert_close(a[0], b[0])
    for k in params:
        assert_close(a[1][k], b[1][k], name=k)
