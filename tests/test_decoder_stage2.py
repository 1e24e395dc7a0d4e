"""Whole stage 2 == the torch twin: outputs, every parameter gradient (through the cluster means to the
member proposals, Bezier control points and GRUs), input gradients, ablations, 5 AdamW steps,
degenerate scenes, validation."""
import numpy as np
import pytest

import twin_stage2 as twin
from gradcheck import assert_close, numerical_grad
from goirl_ref import nn
from goirl_ref.decoder import (Stage2Config, Stage2Inputs, init_stage2, predict, stage2_backward, stage2_forward,
                               stage2_loss, stage2_loss_from_outputs)

PAPER = {"plan_anchor": False}
ABLATIONS = {"miniature": {}, "paper": PAPER, "no_refine": {"refine": False}, "no_bezier": {"bezier": False},
             "no_recurrent": {"recurrent": False}, "no_p_mcmc": {"use_p_mcmc": False},
             "no_bezier_no_recurrent": {"bezier": False, "recurrent": False},
             "paper_no_refine": {**PAPER, "refine": False}, "paper_no_bezier_no_recurrent":
             {**PAPER, "bezier": False, "recurrent": False}, "no_plan_anchor": {"plan_anchor": False}}
ZERO_INIT = ("proposal.phi.1.", "proposal.oneshot.1.")   # zero-initialised output layers (the anchors' residuals)
FLOAT_INPUTS = ("coarse_features", "reward", "fine_features", "agent_feature", "history")


def setup(rng, config, **kw):
    inputs = twin.random_inputs(rng, config, **kw)
    params = init_stage2(rng, config, inputs.agent_feature.shape[1], inputs.coarse_features.shape[1],
                         inputs.fine_features.shape[1])
    # the miniature's zero-initialised output layers would hide the gradients behind them: random values
    params = {k: (0.3 * rng.normal(size=v.shape) if k.startswith(ZERO_INIT) and not v.any() else v)
              for k, v in params.items()}
    return inputs, params, twin.random_gt(rng, inputs.agent_feature.shape[0], config.t_f)


def compare_with_twin(torch, params, inputs, gt, config, rtol=1e-8):
    outputs, cache = stage2_forward(params, inputs, config)
    loss, parts, d_outputs = stage2_loss_from_outputs(outputs, gt, config)
    grads, d_inputs = stage2_backward(d_outputs, cache)
    assert set(grads) == set(params)

    tp = twin.leaves(params, torch)
    t_inputs = {k: torch.tensor(getattr(inputs, k), requires_grad=True) for k in FLOAT_INPUTS}
    out_t = twin.forward(tp, inputs, config, outputs.assignments, torch, t_inputs)
    total, parts_t, winner = twin.loss(out_t, gt, config, torch)
    if not np.array_equal(parts["winner"], winner):
        # only a tie may differ: modes that coincide (e.g. identical plans) end equally far from the
        # truth, and which one the arg-min picks is round-off (it differs between CPUs' BLAS kernels)
        fde = np.linalg.norm(outputs.trajectories[:, :, -1] - np.asarray(gt)[:, None, -1], axis=-1)
        rows = np.arange(len(fde))
        np.testing.assert_allclose(fde[rows, winner], fde[rows, parts["winner"]], rtol=0, atol=1e-9)
        total, parts_t, winner = twin.loss(out_t, gt, config, torch, winner=parts["winner"])
    total.backward()
    for name in ("proposals", "modes", "p_mcmc", "offsets", "trajectories", "p") + (("p_cls",) if config.refine else ()):
        assert_close(getattr(outputs, name), out_t[name].detach().numpy(), rtol=1e-10, name=name)
    for name in ("proposal", "trajectory", "goal", "cls"):
        assert_close(parts[name], parts_t[name].item(), rtol=1e-10, name=f"loss part {name}")
    assert_close(loss, total.item(), rtol=1e-10, name="loss")
    # gradients that vanish mathematically (refine.cls.bias always: softmax is shift invariant; all of
    # refine.cls.* when the K modes coincide) are round-off on both sides: both must be below 1e-13 of
    # the largest gradient entry; every other array must agree to rtol
    scale = max(float(np.max(np.abs(tp[k].grad.numpy()))) for k in params)
    for k in params:
        expected = tp[k].grad.numpy()
        if np.max(np.abs(expected)) < 1e-13 * scale:
            assert np.max(np.abs(grads[k])) < 1e-13 * scale, f"grad {k} should vanish"
            continue
        assert_close(grads[k], expected, rtol=rtol, name=f"grad {k}")
    for k in FLOAT_INPUTS:
        if k in d_inputs:
            assert_close(d_inputs[k], t_inputs[k].grad.numpy(), rtol=rtol, name=f"d input {k}")
    return outputs, loss


def check_valid_outputs(outputs, config, l_):
    b_ = outputs.p.shape[0]
    assert outputs.trajectories.shape == (b_, config.n_modes, config.t_f, 2)
    assert outputs.proposals.shape == (b_, l_, config.t_f, 2)
    assert np.all(np.isfinite(outputs.trajectories)) and np.all(np.isfinite(outputs.p))
    assert np.all(outputs.p_mcmc > 0) and np.all(outputs.p > 0)
    np.testing.assert_allclose(outputs.p.sum(1), 1.0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(outputs.p_mcmc.sum(1), 1.0, rtol=0, atol=1e-14)


@pytest.mark.parametrize("ablation", list(ABLATIONS))
def test_forward_and_all_gradients_match_twin(torch, rng, ablation):
    config = twin.tiny_config(**ABLATIONS[ablation])
    inputs, params, gt = setup(rng, config)
    outputs, loss = compare_with_twin(torch, params, inputs, gt, config)
    check_valid_outputs(outputs, config, 12)
    if not config.refine:
        assert outputs.p_cls is None and not any(k.startswith("refine.") for k in params)
        np.testing.assert_array_equal(outputs.p, outputs.p_mcmc)
        np.testing.assert_array_equal(outputs.trajectories, outputs.modes)
    elif config.use_p_mcmc:                                           # Eq. (11)
        q = outputs.p_cls * outputs.p_mcmc
        np.testing.assert_allclose(outputs.p, q / q.sum(1, keepdims=True), rtol=1e-14)
    else:
        np.testing.assert_array_equal(outputs.p, outputs.p_cls)


def test_gradient_by_finite_differences_through_the_clusters(rng):
    """Independent of torch: central differences of the loss along a random direction of each parameter
    group (one well-scaled number per group), with the K-means assignment held fixed (a discrete
    forward choice)."""
    config = twin.tiny_config()
    inputs, params, gt = setup(rng, config, l=6)
    assignments = stage2_forward(params, inputs, config)[0].assignments
    loss, _, grads = stage2_loss(params, inputs, gt, config, assignments=assignments)
    for key in ("plan_encoder.f_coarse.0.weight", "plan_encoder.f_reward.0.bias",
                "plan_encoder.bigru.weight_hh_l0_reverse", "proposal.h0.bias", "proposal.gru.weight_ih",
                "proposal.attention.v", "proposal.phi.1.weight", "refine.loc.0.weight",
                "refine.blocks.0.lin1.weight", "refine.blocks.1.norm2.weight", "refine.reg.bias", "refine.cls.weight"):
        direction = rng.normal(size=params[key].shape)

        def along(t, key=key, direction=direction):
            moved = {**params, key: params[key] + t[0] * direction}
            return np.array([stage2_loss(moved, inputs, gt, config, assignments=assignments)[0]])

        num = numerical_grad(along, np.zeros(1), np.ones(1), h=1e-5)[0]
        # relative error < 1e-7, above the differences' round-off floor (about eps |loss| / h: a
        # directional derivative of 3e-4 carries ~1e-10 of it, which moves with the CPU's BLAS kernels)
        floor = 10 * np.finfo(np.float64).eps * abs(loss) / 1e-5
        analytic = np.sum(grads[key] * direction)
        assert abs(analytic - num) <= 1e-7 * abs(num) + floor, (key, analytic, num, floor)


def test_five_adamw_steps_follow_the_twin_loss_curve(torch, rng):
    config = twin.tiny_config()
    inputs, params, gt = setup(rng, config)
    params = {k: v.copy() for k, v in params.items()}
    start = {k: v.copy() for k, v in params.items()}
    tp = twin.leaves(params, torch)
    opt = nn.AdamW(params, lr=3e-2, betas=(0.9, 0.999), eps=1e-8, weight_decay=1e-2)
    opt_t = torch.optim.AdamW(list(tp.values()), lr=3e-2, betas=(0.9, 0.999), eps=1e-8, weight_decay=1e-2)
    curve, curve_t = [], []
    for _ in range(5):
        outputs, cache = stage2_forward(params, inputs, config)
        loss, _, d_outputs = stage2_loss_from_outputs(outputs, gt, config)
        grads, _ = stage2_backward(d_outputs, cache)
        opt.step(grads)
        opt_t.zero_grad()
        total = twin.loss(twin.forward(tp, inputs, config, outputs.assignments, torch), gt, config, torch)[0]
        total.backward()
        opt_t.step()
        curve.append(loss)
        curve_t.append(total.item())
    assert_close(np.array(curve), np.array(curve_t), rtol=1e-8, name="loss curve")
    assert curve[-1] < curve[0]                                       # training does something
    for k in params:
        if k == "refine.cls.bias":
            # its exact gradient is 0 (the softmax over the modes is shift invariant); both sides get
            # round-off (~1e-15), which Adam divides by eps = 1e-8 into steps of up to ~lr * 1e-7 that
            # differ between the two: check it moved by weight decay alone, to that size, on both sides
            decayed = start[k] * (1 - 3e-2 * 1e-2) ** 5
            for name, value in (("numpy", params[k]), ("torch", tp[k].detach().numpy())):
                assert np.max(np.abs(value - decayed)) < 5 * 3e-2 * 1e-6, f"{k} ({name}) moved without a gradient"
            continue
        assert_close(params[k], tp[k].detach().numpy(), rtol=1e-8, name=f"param {k} after 5 steps")


@pytest.mark.parametrize("case", ["identical_plans", "two_distinct_plans", "one_state_plans"])
def test_degenerate_scenes_give_k_valid_modes(torch, rng, case):
    config = twin.tiny_config()
    inputs, params, gt = setup(rng, config)
    cells, lengths = inputs.plan_cells.copy(), inputs.plan_lengths.copy()
    if case == "identical_plans":
        cells[:], lengths[:] = cells[:, :1], lengths[:, :1]
    elif case == "two_distinct_plans":                               # fewer distinct plans than K = 3
        lengths[:, :2] = 5
        cells[:, 1, 1:] = cells[:, 0, 1:] + np.where(cells[:, 0, 1:] > 0, -1, 1)
        cells[:], lengths[:] = cells[:, np.arange(12) % 2], lengths[:, np.arange(12) % 2]
    else:
        lengths[:, :5] = 1                                            # five one-state plans per scene
    inputs = inputs._replace(plan_cells=cells, plan_lengths=lengths)
    outputs, _ = compare_with_twin(torch, params, inputs, gt, config)
    check_valid_outputs(outputs, config, 12)
    assert np.all(np.bincount(outputs.assignments[0], minlength=3) > 0)
    if case == "identical_plans":
        np.testing.assert_allclose(outputs.p_mcmc, [[10 / 12, 1 / 12, 1 / 12]] * 2, rtol=1e-14)


def test_predict_is_deterministic_and_rng_only_moves_kmeans_init(rng):
    config = twin.tiny_config()
    inputs, params, _ = setup(rng, config)
    a, b = predict(params, inputs, config), predict(params, inputs, config)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    c = stage2_forward(params, inputs, config, rng=np.random.default_rng(5))[0]
    np.testing.assert_array_equal(a.proposals, c.proposals)
    check_valid_outputs(c, config, 12)


def test_predict_cluster_on_changes_prediction_only(rng):
    """``predict_cluster_on="endpoint"``: the prediction's K-means sees endpoints; the training step
    (``stage2_loss``) clusters trajectories whatever the switch says."""
    from dataclasses import replace
    from goirl_ref.decoder.cluster import kmeans_assign
    from goirl_ref.decoder.stage2 import stage2_loss
    config = twin.tiny_config()
    inputs, params, gt = setup(rng, config)
    ends = replace(config, predict_cluster_on="endpoint")
    out = predict(params, inputs, ends)
    np.testing.assert_array_equal(out.assignments, kmeans_assign(out.proposals, config.n_modes, config.kmeans_seed,
                                                                 on="endpoint"))
    np.testing.assert_array_equal(predict(params, inputs, config).assignments,
                                  kmeans_assign(out.proposals, config.n_modes, config.kmeans_seed))
    a = stage2_loss(params, inputs, gt, config, rng=np.random.default_rng(3))
    b = stage2_loss(params, inputs, gt, ends, rng=np.random.default_rng(3))
    assert a[0] == b[0]
    for k in a[2]:
        np.testing.assert_array_equal(a[2][k], b[2][k])
    with pytest.raises(ValueError, match="predict_cluster_on"):
        Stage2Config(predict_cluster_on="goal")


def test_parameter_key_layout():
    config = Stage2Config()
    params = init_stage2(np.random.default_rng(0), config, 128, 32, 32)
    groups = {k.split(".")[0] + "." + k.split(".")[1] for k in params}
    assert groups == {"plan_encoder.f_coarse", "plan_encoder.f_reward", "plan_encoder.f_loc", "plan_encoder.bigru",
                      "proposal.h0", "proposal.attention", "proposal.gru", "proposal.phi", "refine.loc",
                      "refine.blocks", "refine.reg", "refine.cls"}
    assert params["proposal.gru.weight_ih"].shape == (3 * 128, 2 * 64 + 4)       # + the anchor of the point
    assert not params["proposal.phi.1.weight"].any() and params["refine.reg.weight"].any()   # anchor residual: 0
    paper = init_stage2(np.random.default_rng(0), Stage2Config(plan_anchor=False), 128, 32, 32)
    assert paper["proposal.gru.weight_ih"].shape == (3 * 128, 2 * 64 + 2)
    assert paper["proposal.phi.1.weight"].any() and paper["refine.reg.weight"].any()
    assert params["refine.reg.weight"].shape == (60, 128)
    oneshot = init_stage2(np.random.default_rng(0), Stage2Config(recurrent=False, refine=False), 128, 32, 32)
    assert not any(k.startswith(("refine.", "proposal.gru", "proposal.attention")) for k in oneshot)
    assert oneshot["proposal.oneshot.1.weight"].shape == (12, 64)


def test_config_and_input_validation(rng):
    with pytest.raises(ValueError, match="probability source"):
        Stage2Config(refine=False, use_p_mcmc=False)
    with pytest.raises(ValueError, match="n_modes"):
        Stage2Config(n_modes=1)
    config = twin.tiny_config()
    inputs, params, gt = setup(rng, config)
    with pytest.raises(ValueError, match="history"):
        stage2_forward(params, inputs._replace(history=inputs.history[:, :2]), config)
    with pytest.raises(ValueError, match="params"):
        stage2_forward({k: v for k, v in params.items() if k != "refine.cls.bias"}, inputs, config)
    with pytest.raises(ValueError, match="params"):
        stage2_forward(params, inputs._replace(agent_feature=inputs.agent_feature[:, :3]), config)
    bad = inputs.agent_feature.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="agent_feature"):
        stage2_forward(params, inputs._replace(agent_feature=bad), config)
    with pytest.raises(ValueError, match="L >= K"):
        stage2_forward(params, inputs._replace(plan_cells=inputs.plan_cells[:, :2],
                                               plan_lengths=inputs.plan_lengths[:, :2]), config)
    with pytest.raises(ValueError, match="gt"):
        stage2_loss(params, inputs, gt[:, :3], config)
    with pytest.raises(ValueError, match="Stage2Inputs"):
        stage2_forward(params, tuple(inputs), config)
    assert isinstance(inputs, Stage2Inputs)
