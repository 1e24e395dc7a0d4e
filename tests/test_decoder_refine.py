"""Refinement (Eq. 10) and probability fusion (Eq. 11) == torch twin; finite differences."""
import numpy as np
import pytest

from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads
from goirl_ref.decoder.refine import (fuse_probabilities_backward, fuse_probabilities_forward, init_refine,
                                      refine_backward, refine_forward)
from goirl_ref.irl.grid import Grid
from twin_stage2 import leaves, refine as twin_refine, tiny_config

FINE = Grid.centered(12, 1.0)


def setup(rng, config, b=2, f_d=3, f=5):
    params = init_refine(rng, f_d, f, config.t_obs + config.t_f, config.t_f, config.d_loc, config.d_refine,
                         config.n_res_blocks)
    modes = rng.uniform(-7, 7, size=(b, config.n_modes, config.t_f, 2))    # partly outside the 12 m grid
    history = rng.uniform(-5, 5, size=(b, config.t_obs, 2))
    return params, modes, history, rng.normal(size=(b, f_d, 12, 12)), rng.normal(size=(b, f))


def run(params, modes, history, fine, agent, config):
    return refine_forward(modes, history, fine, FINE, agent, params, n_blocks=config.n_res_blocks,
                          position_scale=config.position_scale)


def test_forward_backward_match_torch(torch, rng):
    config = tiny_config()
    params, modes, history, fine, agent = setup(rng, config)
    (traj, offsets, p_cls), cache = run(params, modes, history, fine, agent, config)
    np.testing.assert_allclose(traj, modes + offsets, rtol=1e-15)         # Eq. (10)
    np.testing.assert_allclose(p_cls.sum(1), 1.0, rtol=1e-14)
    dtraj, dp = rng.normal(size=traj.shape), rng.normal(size=p_cls.shape)
    dmodes, grads, dhistory, dfine, dagent = refine_backward(readonly(dtraj), readonly(dp), cache)
    assert set(grads) == set(params)

    tp = leaves(params, torch)
    t = {k: torch.tensor(v, requires_grad=True) for k, v in
         dict(modes=modes, history=history, fine=fine, agent=agent).items()}
    traj_t, _, p_t = twin_refine(tp, t["modes"], t["history"], t["fine"], FINE, t["agent"], config, torch)
    ((traj_t * torch.tensor(dtraj)).sum() + (p_t * torch.tensor(dp)).sum()).backward()
    assert_close(traj, traj_t.detach().numpy(), name="trajectories")
    assert_close(p_cls, p_t.detach().numpy(), name="p_cls")
    for k in params:
        if k == "cls.bias":       # softmax is shift invariant: the gradient is 0 up to round-off
            assert abs(grads[k][0]) < 1e-14 and abs(tp[k].grad.item()) < 1e-14
            continue
        assert_close(grads[k], tp[k].grad.numpy(), name=k)
    for name, mine in dict(modes=dmodes, history=dhistory, fine=dfine, agent=dagent).items():
        assert_close(mine, t[name].grad.numpy(), name=f"d{name}")


def test_modes_gradient_by_finite_differences(rng):
    """The gradient to the proposals runs through the bilinear weights, the location MLP and Eq. (10)."""
    config = tiny_config(n_modes=2, t_f=3, t_obs=2)
    params, modes, history, fine, agent = setup(rng, config, b=1)
    (traj, _, p_cls), cache = run(params, modes, history, fine, agent, config)
    dtraj, dp = rng.normal(size=traj.shape), rng.normal(size=p_cls.shape)
    dmodes = refine_backward(dtraj, dp, cache)[0]

    def f(m):
        (tr, _, pc), _ = run(params, m, history, fine, agent, config)
        return np.concatenate([tr.reshape(-1), pc.reshape(-1)])

    num = numerical_grad(f, modes, np.concatenate([dtraj.reshape(-1), dp.reshape(-1)]))
    assert rel_error(dmodes, num) < 1e-7


def test_fusion_matches_torch_and_sums_to_one(torch, rng):
    p_cls = rng.dirichlet(np.ones(4), size=3)
    p_mcmc = rng.dirichlet(np.ones(4), size=3)
    dp = rng.normal(size=(3, 4))
    p, cache = fuse_probabilities_forward(p_cls, p_mcmc)
    np.testing.assert_allclose(p.sum(1), 1.0, rtol=1e-14)
    np.testing.assert_allclose(p, p_cls * p_mcmc / (p_cls * p_mcmc).sum(1, keepdims=True), rtol=1e-14)
    d_cls, d_mcmc = fuse_probabilities_backward(readonly(dp), cache)
    out, grads = torch_grads(lambda a, b: a * b / (a * b).sum(1, keepdim=True), {"a": p_cls, "b": p_mcmc}, dp, torch)
    assert_close(p, out, name="p")
    assert_close(d_cls, grads["a"], name="dp_cls")
    assert_close(d_mcmc, grads["b"], name="dp_mcmc")
    assert rel_error(d_cls, numerical_grad(lambda a: fuse_probabilities_forward(a, p_mcmc)[0], p_cls, dp)) < 1e-7


def test_fusion_rejects_zero_mass_and_shape_mismatch():
    with pytest.raises(ValueError, match="is 0"):
        fuse_probabilities_forward(np.array([[0.5, 0.5]]), np.array([[0.0, 0.0]]))
    with pytest.raises(ValueError, match="p_cls"):
        fuse_probabilities_forward(np.ones((2, 3)) / 3, np.ones((2, 4)) / 4)


def test_refine_rejects_bad_history(rng):
    config = tiny_config()
    params, modes, history, fine, agent = setup(rng, config)
    with pytest.raises(ValueError, match="history"):
        run(params, modes, history[:1], fine, agent, config)
