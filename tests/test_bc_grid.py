"""Grid BC (``bc.py``: a head on the frozen stage-1 ``C_coarse`` + ``target_feature``) == its torch twin:
forward, backward of a random upstream gradient, every parameter gradient of the WTA loss, centred
finite differences, a 5-step AdamW loss curve; clear errors on bad input; and the barricade path, where
the grid BC reads stage-1 outputs recomputed on the blocked scenes.

The stage-1 outputs are random arrays here (the head never looks behind them); the twin uses
``torch.nn.functional.conv2d`` / ``linear`` and ``twin_stage2.residual_block`` / ``wta_no_proposal``.
"""
from dataclasses import replace

import numpy as np
import pytest

import twin_stage2
from goirl_ref import experiments as ex, model, nn
from goirl_ref.barricade_experiment import barricade_experiment
from goirl_ref.bc import bc_grid_backward, bc_grid_forward, bc_grid_loss_and_grads, bc_grid_predict, init_bc_grid
from goirl_ref.decoder import Stage2Config
from goirl_ref.model import GoIRLConfig
from goirl_ref.nn import AdamW
from goirl_ref.scene.preprocess import PreprocessConfig
from gradcheck import assert_close, numerical_grad, readonly, rel_error
from stage1_scenes import tiny_stage1_config

# C_coarse 10 x 10 -> 5 -> 3 -> 2 through the three strided convs
CONFIG = GoIRLConfig(stage1=tiny_stage1_config(fine_size=40, coarse_size=10, horizon=10, n_iters=10),
                     stage2=replace(Stage2Config(), n_modes=3, t_f=6), bc_hidden=8)
B = 3


@pytest.fixture
def inputs(rng):
    """Random stage-1 outputs (C_coarse >= 0, as after ReLU) and a ground truth with steps on both
    sides of the Huber kink."""
    s1 = CONFIG.stage1
    s1out = {"C_coarse": np.abs(rng.normal(size=(B, s1.reward_channels, s1.coarse_size, s1.coarse_size))),
             "target_feature": rng.normal(size=(B, s1.feature))}
    gt = np.cumsum(rng.normal(0.3, 0.4, size=(B, CONFIG.stage2.t_f, 2)), axis=1)
    return s1out, gt


def twin_forward(P, s1out, config, torch):
    """(trajectories (B, K, t_f, 2), p_cls (B, K)) in torch from the same flat parameter dict."""
    F = torch.nn.functional
    x = torch.as_tensor(s1out["C_coarse"])
    s = 0
    while f"down.{s}.weight" in P:
        x = torch.relu(F.conv2d(x, P[f"down.{s}.weight"], P[f"down.{s}.bias"], stride=2, padding=1))
        s += 1
    g = torch.relu(F.linear(x.flatten(1), P["grid.weight"], P["grid.bias"]))
    h = twin_stage2.residual_block(torch.cat([g, torch.as_tensor(s1out["target_feature"])], 1),
                                   twin_stage2.sub(P, "block"), torch)
    flat = F.linear(h, P["reg.weight"], P["reg.bias"])
    p_cls = torch.softmax(F.linear(h, P["cls.weight"], P["cls.bias"]), dim=-1)
    return flat.reshape(len(g), config.stage2.n_modes, config.stage2.t_f, 2), p_cls


def test_forward_and_backward_of_a_random_upstream_gradient_equal_the_twin(torch, rng, inputs):
    s1out, _ = inputs
    params = init_bc_grid(rng, CONFIG)
    P = twin_stage2.leaves(params, torch)
    (traj, p_cls), cache = bc_grid_forward(params, {k: readonly(v) for k, v in s1out.items()}, CONFIG)
    traj_t, p_t = twin_forward(P, s1out, CONFIG, torch)
    assert_close(traj, traj_t.detach().numpy(), rtol=1e-10, name="trajectories")
    assert_close(p_cls, p_t.detach().numpy(), rtol=1e-10, name="p_cls")
    d_traj, d_p = readonly(rng.normal(size=traj.shape), rng.normal(size=p_cls.shape))
    grads = bc_grid_backward(d_traj, d_p, cache)
    ((traj_t * torch.tensor(d_traj)).sum() + (p_t * torch.tensor(d_p)).sum()).backward()
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], P[k].grad.numpy(), rtol=1e-10, name=k)
        assert np.count_nonzero(grads[k]) > 0, k                          # every parameter is reached


def test_wta_loss_and_every_gradient_equal_the_twin(torch, rng, inputs):
    s1out, gt = inputs
    params = init_bc_grid(rng, CONFIG)
    loss, parts, grads = bc_grid_loss_and_grads(params, s1out, gt, CONFIG)
    P = twin_stage2.leaves(params, torch)
    total, winner = twin_stage2.wta_no_proposal(*twin_forward(P, s1out, CONFIG, torch), gt, CONFIG.stage2, torch)
    total.backward()
    np.testing.assert_array_equal(parts["winner"], winner)
    assert_close(loss, total.item(), rtol=1e-10, name="loss")
    for k in params:
        assert_close(grads[k], P[k].grad.numpy(), rtol=1e-10, name=k)
    pred, prob = bc_grid_predict(params, s1out, CONFIG)
    (traj, p_cls), _ = bc_grid_forward(params, s1out, CONFIG)
    np.testing.assert_array_equal(pred, traj)
    np.testing.assert_array_equal(prob, p_cls)


def test_backward_by_centred_finite_differences(rng, inputs):
    """Independent of torch: ``sum(Y dY) + sum(P dP)`` for a random upstream gradient along a random
    direction of every parameter array, centred differences against ``bc_grid_backward``."""
    s1out, _ = inputs
    params = init_bc_grid(rng, CONFIG)
    (traj, p_cls), cache = bc_grid_forward(params, s1out, CONFIG)
    d_traj, d_p = rng.normal(size=traj.shape), rng.normal(size=p_cls.shape)
    grads = bc_grid_backward(d_traj, d_p, cache)
    for key in params:
        direction = rng.normal(size=np.shape(params[key]))

        def along(t, key=key, direction=direction):
            (y, p), _ = bc_grid_forward({**params, key: params[key] + t[0] * direction}, s1out, CONFIG)
            return np.array([np.sum(y * d_traj) + np.sum(p * d_p)])

        num = numerical_grad(along, np.zeros(1), np.ones(1), h=1e-6)[0]
        assert abs(num) > 1e-6, key                                            # the direction matters
        assert rel_error(np.sum(grads[key] * direction), num) < 1e-7, key


def test_five_adamw_steps_follow_the_twin_loss_curve_and_reduce_the_loss(torch, rng, inputs):
    s1out, gt = inputs
    params = init_bc_grid(rng, CONFIG)
    P = twin_stage2.leaves(params, torch)
    opt = AdamW(params, lr=3e-3, weight_decay=1e-2)
    t_opt = torch.optim.AdamW(list(P.values()), lr=3e-3, weight_decay=1e-2)
    ours, theirs = [], []
    for _ in range(5):
        loss, _, grads = bc_grid_loss_and_grads(params, s1out, gt, CONFIG)
        opt.step(grads)
        ours.append(loss)
        t_opt.zero_grad()
        total, _ = twin_stage2.wta_no_proposal(*twin_forward(P, s1out, CONFIG, torch), gt, CONFIG.stage2, torch)
        total.backward()
        t_opt.step()
        theirs.append(total.item())
    assert_close(np.array(ours), np.array(theirs), rtol=1e-10, name="loss curve")
    for k in params:
        assert_close(params[k], P[k].detach().numpy(), rtol=1e-10, name=k)
    assert ours[-1] < ours[0] - 1e-3 * abs(ours[0])


def test_bad_stage1_outputs_raise_a_clear_error(rng, inputs):
    s1out, _ = inputs
    params = init_bc_grid(rng, CONFIG)
    with pytest.raises(ValueError, match="C_coarse must be"):
        bc_grid_forward(params, {**s1out, "C_coarse": s1out["C_coarse"][:, :, :5]}, CONFIG)
    with pytest.raises(ValueError, match="target_feature must be"):
        bc_grid_forward(params, {**s1out, "target_feature": s1out["target_feature"][:2]}, CONFIG)
    with pytest.raises(ValueError, match="no 'C_coarse'"):
        bc_grid_forward(params, {"target_feature": s1out["target_feature"]}, CONFIG)
    bad = s1out["C_coarse"].copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="C_coarse"):
        bc_grid_forward(params, {**s1out, "C_coarse": bad}, CONFIG)


def test_the_barricade_scores_the_grid_bc_on_stage1_outputs_of_the_blocked_scenes(rng, tmp_path):
    """A run folder with a stage 1 and a grid BC (fresh weights: the path, not the training, is tested):
    the barricade experiment on two generated junction scenes reports the grid BC's row, and its
    predictions after blocking are the head applied to stage 1 re-run on the blocked scenes."""
    base = GoIRLConfig()
    config = replace(base, preprocess=PreprocessConfig(grid_size=40, horizon=10),
                     stage1=replace(base.stage1, fine_size=40, coarse_size=10, horizon=10, n_iters=10),
                     stage2=replace(base.stage2, n_plans_eval=20), bc_hidden=8)
    params1 = model.init_goirl(np.random.default_rng(1), config)[0]
    params_grid = init_bc_grid(np.random.default_rng(2), config)
    for folder, params in (("stage1", params1), ("bc_grid", params_grid)):
        (tmp_path / folder).mkdir()
        nn.save_npz(tmp_path / folder / "best.npz", params)
    summary, examples = barricade_experiment(tmp_path, config, [], [], ex.RunSettings(), limit=2)
    name = ex.BC_NAMES["bc_grid"]
    assert summary["n_scenes"] == 2 and set(summary) >= {name, "CV-6"} and "GoIRL" not in summary
    assert all(np.isfinite(v) and 0 <= v <= 1 for v in summary[name].values() if isinstance(v, float))
    pred_before, _, pred_after, prob_after = examples[name]
    expected = bc_grid_predict(params_grid, model.stage1_outputs(params1, examples["after"], config), config)
    assert_close(pred_after, expected[0], rtol=1e-10, name="blocked predictions")
    assert_close(prob_after, expected[1], rtol=1e-10, name="blocked p_cls")
    assert np.max(np.abs(pred_after - pred_before)) > 1e-6          # the block reaches the grid BC's input
    table = ex.barricade_table(summary)
    assert f"| {name} |" in table and "| CV-6 |" in table
