"""Agent-feature BC (``bc.py``: stage-1 encoder + LaneGCN-style regression head) == its torch twin:
forward, every parameter gradient, centred finite differences, and a 5-step AdamW loss curve.

The twin reuses ``twin_stage1.stage1_forward`` for the encoder and ``twin_stage2.residual_block`` /
``twin_stage2.wta_no_proposal`` for the head and the loss.
"""
from dataclasses import replace

import numpy as np
import pytest

import twin_stage1
import twin_stage2
from goirl_ref.bc import bc_forward, bc_loss_and_grads, bc_predict, init_bc
from goirl_ref.decoder import Stage2Config
from goirl_ref.encoder.stage1 import collate
from goirl_ref.model import GoIRLConfig, focal_future
from goirl_ref.nn import AdamW
from gradcheck import assert_close, numerical_grad, rel_error
from stage1_scenes import N_FUTURE, tiny_preprocess_config, tiny_scenes, tiny_stage1_config

RTOL = 1e-8


def bc_config(**stage2):
    s2 = replace(Stage2Config(), **{"n_modes": 3, "t_f": N_FUTURE, **stage2})
    return GoIRLConfig(preprocess=tiny_preprocess_config(), stage1=tiny_stage1_config(), stage2=s2, bc_hidden=8)


@pytest.fixture
def config():
    return bc_config()


@pytest.fixture
def scenes(rng):
    """Three tiny scenes; the last has no lanes."""
    return tiny_scenes(rng, 2) + tiny_scenes(rng, 1, with_lanes=False)


def twin_forward(P, scenes, config, torch):
    """(trajectories (B, K, t_f, 2), p_cls (B, K)) in torch from the same flat parameter dict."""
    F = torch.nn.functional
    s2 = config.stage2
    batch = collate(scenes)                   # the twin reads the same collated batch (data, not maths)
    out1 = twin_stage1.stage1_forward(twin_stage1.sub(P, "encoder"), batch, config.stage1, torch)
    h = twin_stage2.residual_block(out1["target_feature"], twin_stage2.sub(P, "head.block"), torch)
    flat = F.linear(h, P["head.reg.weight"], P["head.reg.bias"])
    p_cls = torch.softmax(F.linear(h, P["head.cls.weight"], P["head.cls.bias"]), dim=-1)
    return flat.reshape(len(scenes), s2.n_modes, s2.t_f, 2), p_cls


def twin_loss(P, scenes, config, torch):
    """``L_T + L_G + gamma L_cls`` of the WTA winner (min final displacement) -> (total, winner)."""
    traj, p_cls = twin_forward(P, scenes, config, torch)
    return twin_stage2.wta_no_proposal(traj, p_cls, focal_future(scenes, config.stage2.t_f)[0], config.stage2,
                                       torch)


def tgrad(P, k):
    g = P[k].grad
    return np.zeros(tuple(P[k].shape)) if g is None else g.numpy()


def test_bc_forward_loss_and_every_gradient_equal_the_twin(torch, rng, config, scenes):
    params = init_bc(rng, config)
    loss, parts, grads = bc_loss_and_grads(params, scenes, config)
    P = twin_stage1.to_torch(params, torch)
    traj_t, p_t = twin_forward(P, scenes, config, torch)
    (traj, p_cls), _ = bc_forward(params, scenes, config)
    assert_close(traj, traj_t.detach().numpy(), rtol=1e-10, name="trajectories")
    assert_close(p_cls, p_t.detach().numpy(), rtol=1e-10, name="p_cls")
    total, winner = twin_loss(P, scenes, config, torch)
    total.backward()
    np.testing.assert_array_equal(parts["winner"], winner)
    assert_close(loss, total.item(), rtol=1e-10, name="loss")
    assert_close(parts["total"], loss, rtol=0, name="parts total")
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], tgrad(P, k), rtol=RTOL, name=k)
    # the head and the encoder's agent side are reached; the reward head is not (zeros)
    assert np.count_nonzero(grads["head.reg.weight"]) > 0 and np.count_nonzero(grads["encoder.fusion.a2a.layers.0.query.weight"]) > 0
    assert np.all(grads["encoder.reward.head.weight"] == 0)
    pred, prob = bc_predict(params, scenes, config)
    np.testing.assert_array_equal(pred, traj)
    np.testing.assert_array_equal(prob, p_cls)


def test_bc_gradient_by_centred_finite_differences(rng, config, scenes):
    """Independent of torch: the loss along a random direction of a few parameter arrays (head and
    encoder), centred differences against the hand-written gradient. h = 1e-6: at 1e-5 the step along
    the agent CNN's and the lane MLP's directions crosses ReLU kinks of these scenes."""
    params = init_bc(rng, config)
    _, _, grads = bc_loss_and_grads(params, scenes, config)
    for key in ("head.cls.weight", "head.reg.bias", "head.block.lin1.weight", "encoder.fusion.a2a.layers.0.query.weight",
                "encoder.agent.output.conv1.weight", "encoder.lane.psi_v.0.weight"):
        direction = rng.normal(size=params[key].shape)

        def along(t, key=key, direction=direction):
            moved = {**params, key: params[key] + t[0] * direction}
            return np.array([bc_loss_and_grads(moved, scenes, config)[0]])

        num = numerical_grad(along, np.zeros(1), np.ones(1), h=1e-6)[0]
        assert abs(num) > 1e-6, key                                            # the direction matters
        assert rel_error(np.sum(grads[key] * direction), num) < 1e-7, key


def test_bc_five_adamw_steps_follow_the_twin_loss_curve(torch, rng, config, scenes):
    params = init_bc(rng, config)
    P = twin_stage1.to_torch(params, torch)
    opt = AdamW(params, lr=3e-3, weight_decay=1e-2)
    t_opt = torch.optim.AdamW(list(P.values()), lr=3e-3, weight_decay=1e-2)
    ours, theirs = [], []
    for _ in range(5):
        loss, _, grads = bc_loss_and_grads(params, scenes, config)
        opt.step(grads)
        ours.append(loss)
        t_opt.zero_grad()
        total, _ = twin_loss(P, scenes, config, torch)
        total.backward()
        for p in P.values():      # the reward head does not reach the BC loss: autograd leaves its grad
            if p.grad is None:    # None and torch's AdamW would skip it; ours receives zeros and decays it
                p.grad = torch.zeros_like(p)
        t_opt.step()
        theirs.append(total.item())
    assert_close(np.array(ours), np.array(theirs), rtol=RTOL, name="loss curve")
    for k in params:
        assert_close(params[k], P[k].detach().numpy(), rtol=RTOL, name=k)
    assert ours[-1] < ours[0]


def test_bc_needs_observed_futures(rng, scenes):
    longer = bc_config(t_f=N_FUTURE + 1)                 # the scenes hold N_FUTURE future steps
    with pytest.raises(ValueError, match="t_f=7"):
        bc_loss_and_grads(init_bc(rng, longer), scenes, longer)
