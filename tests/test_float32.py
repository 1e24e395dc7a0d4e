"""float32 training: stage 1 (and the op library under it) in float32 follows float64.

The op library keeps its inputs' dtype (``goirl_ref.nn.dtypes``); ``Stage1Config.dtype = "float32"``
casts parameters and features once at the start of ``stage1_forward``, every op then stays float32 and
the gradients come back float32 (the MaxEnt planner runs in float64 on the 25 x 25 grid either way;
``AdamW`` keeps float64 master weights and casts each gradient up). Tolerances, stated once: the loss
to rtol 1e-3, the gradients as one vector to relative L2 error < 1e-3 (float32 carries about 7
significant digits; a whole stage loses two or three of them), a five-step AdamW loss curve to rtol 1e-3.
"""
from dataclasses import replace

import numpy as np
import pytest

from goirl_ref.encoder import collate, init_stage1
from goirl_ref.model import stage1_loss
from goirl_ref.nn import AdamW
from stage1_scenes import tiny_scenes, tiny_stage1_config

LOSS_RTOL, GRAD_REL_L2 = 1e-3, 1e-3


def stage1_step(params, batch, config):
    """Forward + MaxEnt NLL + backward at the stage level (``model.stage1_loss``): (loss, grads, outputs)."""
    return stage1_loss(params, batch, config)


def rel_l2(a, b):
    keys = sorted(b)
    x = np.concatenate([np.ravel(a[k]).astype(np.float64) for k in keys])
    y = np.concatenate([np.ravel(b[k]) for k in keys])
    return np.linalg.norm(x - y) / np.linalg.norm(y)


@pytest.fixture
def setup(rng):
    config = tiny_stage1_config()
    batch = collate(tiny_scenes(rng, 3))
    return config, batch, init_stage1(rng, config)


def test_stage1_config_dtype_is_checked():
    assert tiny_stage1_config().dtype == "float64"
    assert tiny_stage1_config(dtype=np.float32).dtype == "float32"
    with pytest.raises(ValueError, match="Stage1Config.dtype must be 'float32' or 'float64'"):
        tiny_stage1_config(dtype="float16")


def test_stage1_float32_forward_backward_match_float64(setup):
    config, batch, params = setup
    loss64, grads64, out64 = stage1_step(params, batch, config)
    loss32, grads32, out32 = stage1_step(params, batch, replace(config, dtype="float32"))
    for k in ("C_A", "C_L", "C_D", "C_fine", "C_coarse", "reward", "goal_reward"):
        assert getattr(out32, k).dtype == np.float32, k                # no silent upcast anywhere in the stage
        assert getattr(out64, k).dtype == np.float64, k
    assert all(g.dtype == np.float32 for g in grads32.values())
    assert set(grads32) == set(grads64)
    assert abs(loss32 - loss64) <= LOSS_RTOL * abs(loss64)
    err = rel_l2(grads32, grads64)
    assert err < GRAD_REL_L2, err
    assert err > 0.0                                          # it really ran in float32


def test_stage1_five_float32_adamw_steps_follow_float64(setup):
    config, batch, params = setup
    curves = {}
    for dtype in ("float64", "float32"):
        p = {k: v.copy() for k, v in params.items()}
        opt = AdamW(p, lr=3e-3, weight_decay=1e-2)
        curve = []
        for _ in range(5):
            loss, grads, _ = stage1_step(p, batch, replace(config, dtype=dtype))
            opt.step(grads)
            curve.append(loss)
        curves[dtype] = np.array(curve)
    np.testing.assert_allclose(curves["float32"], curves["float64"], rtol=LOSS_RTOL)
    assert curves["float64"][-1] < curves["float64"][0]


# ----------------------------------------------------------------------------------------- stage 2
# ``Stage2Config.dtype = "float32"`` casts the decoder's parameters and float inputs once at the top of
# ``stage2_forward``; the same tolerances as stage 1 (the K-means choice is shared: ``assignments``).

def _stage2_setup(rng, **kw):
    import twin_stage2 as twin
    from goirl_ref.decoder import init_stage2
    config = twin.tiny_config(**kw)
    inputs = twin.random_inputs(rng, config)
    params = init_stage2(rng, config, inputs.agent_feature.shape[1], inputs.coarse_features.shape[1],
                         inputs.fine_features.shape[1])
    params = {k: (0.3 * rng.normal(size=v.shape) if not v.any() else v) for k, v in params.items()}  # zero-init layers
    return config, inputs, params, twin.random_gt(rng, inputs.agent_feature.shape[0], config.t_f)


def _stage2_step(params, inputs, gt, config, assignments=None):
    from goirl_ref.decoder import stage2_backward, stage2_forward, stage2_loss_from_outputs
    outputs, cache = stage2_forward(params, inputs, config, assignments=assignments, training=True)
    loss, _, d_outputs = stage2_loss_from_outputs(outputs, gt, config)
    grads, d_inputs = stage2_backward(d_outputs, cache)
    return loss, grads, d_inputs, outputs


def test_stage2_config_dtype_is_checked():
    from goirl_ref.decoder import Stage2Config
    assert Stage2Config().dtype == "float64" and Stage2Config(dtype=np.float32).dtype == "float32"
    with pytest.raises(ValueError, match="Stage2Config.dtype must be 'float32' or 'float64'"):
        Stage2Config(dtype="int8")


@pytest.mark.parametrize("switches", [{}, {"plan_anchor": False}, {"bezier": False, "recurrent": False}],
                         ids=["miniature", "paper", "one_shot_points"])
def test_stage2_float32_forward_backward_match_float64(rng, switches):
    config, inputs, params, gt = _stage2_setup(rng, **switches)
    loss64, grads64, din64, out64 = _stage2_step(params, inputs, gt, config)
    loss32, grads32, din32, out32 = _stage2_step(params, inputs, gt, replace(config, dtype="float32"),
                                                 assignments=out64.assignments)
    for k in ("proposals", "points", "modes", "p_mcmc", "offsets", "trajectories", "p_cls", "p"):
        assert getattr(out32, k).dtype == np.float32, k               # no silent upcast in the decoder
        assert getattr(out64, k).dtype == np.float64, k
    assert all(g.dtype == np.float32 for g in grads32.values()) and set(grads32) == set(grads64)
    assert all(din32[k].dtype == np.float32 for k in din32)
    assert abs(loss32 - loss64) <= LOSS_RTOL * abs(loss64)
    err = rel_l2(grads32, grads64)
    assert 0.0 < err < GRAD_REL_L2, err
    err_in = rel_l2(din32, din64)
    assert 0.0 < err_in < GRAD_REL_L2, err_in
    np.testing.assert_allclose(out32.trajectories, out64.trajectories, rtol=1e-3, atol=1e-3)


def test_stage2_five_float32_adamw_steps_follow_float64(rng):
    config, inputs, params, gt = _stage2_setup(rng)
    curves, assignments = {}, []
    for dtype in ("float64", "float32"):
        p = {k: v.copy() for k, v in params.items()}
        opt = AdamW(p, lr=3e-3, weight_decay=1e-2)
        curve = []
        for step in range(5):
            shared = assignments[step] if dtype == "float32" else None     # the float64 run's K-means
            loss, grads, _, out = _stage2_step(p, inputs, gt, replace(config, dtype=dtype), shared)
            if dtype == "float64":
                assignments.append(out.assignments)
            opt.step(grads)
            curve.append(loss)
        curves[dtype] = np.array(curve)
    np.testing.assert_allclose(curves["float32"], curves["float64"], rtol=LOSS_RTOL)
    assert curves["float64"][-1] < curves["float64"][0]
