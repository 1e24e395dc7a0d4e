"""decoder.inference: the prediction forward against the readable one (``stage2_forward``).

float64: the same bits, for every switch of the ablation table, with and without the teacher-forcing plan,
with padded and with all-valid plans. The live-rows algorithm (float32's) run in float64 against the readable
plan encoder and decoder to 1e-11: the order of its sums differs, nothing else. float32: float32 outputs
within float32's rounding of the readable float32 forward.
"""
from dataclasses import replace

import numpy as np
import pytest

import twin_stage2 as twin
from goirl_ref import nn
from goirl_ref.decoder import (Stage2Config, init_stage2, plan_encoder_forward, predict, proposal_forward,
                               stage2_forward)
from goirl_ref.decoder.inference import _plan_features, _proposals, live_rows_of, stage2_predict
from goirl_ref.decoder.proposal import n_points_of
from goirl_ref.decoder.stage2 import _anchor_plans

PAPER = {"plan_anchor": False}
SWITCHES = {"miniature": {}, "paper": PAPER, "no_refine": {"refine": False}, "no_bezier": {"bezier": False},
            "no_recurrent": {"recurrent": False}, "no_p_mcmc": {"use_p_mcmc": False},
            "paper_no_bezier": {**PAPER, "bezier": False}, "endpoint": {"predict_cluster_on": "endpoint"}}
FIELDS = ("proposals", "points", "assignments", "modes", "p_mcmc", "offsets", "trajectories", "p_cls", "p")


def setup(rng, config, l=40, horizon=7, full_length=False):
    inputs = twin.random_inputs(rng, config, b=2, l=l, horizon=horizon)
    if full_length:                                   # every plan valid at every step: the dense branches
        inputs = inputs._replace(plan_lengths=np.full_like(inputs.plan_lengths, horizon))
    params = init_stage2(rng, config, inputs.agent_feature.shape[1], inputs.coarse_features.shape[1],
                         inputs.fine_features.shape[1])
    params = {k: v + 0.2 * rng.normal(size=v.shape) for k, v in params.items()}   # no zero-initialised layer
    return inputs, params


def assert_same_bits(a, b):
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), name


@pytest.mark.parametrize("name", list(SWITCHES))
def test_float64_prediction_is_the_readable_forward_bit_for_bit(rng, name):
    config = twin.tiny_config(**SWITCHES[name])
    inputs, params = setup(rng, config)
    readable = stage2_forward(params, inputs, config)[0]
    assert_same_bits(readable, stage2_predict(params, inputs, config))
    assert_same_bits(readable, predict(params, inputs, config))


@pytest.mark.parametrize("full_length", [False, True], ids=["padded", "all_valid"])
def test_float64_prediction_bits_at_paper_widths(rng, full_length):
    # the decoder at its paper widths (GRU 128, attention 64, BiGRU 2 x 64), L = 61 plans of up to 25 states
    config = replace(Stage2Config(n_plans_eval=61, t_obs=4), **PAPER)
    inputs, params = setup(rng, config, l=61, horizon=25, full_length=full_length)
    assignments = rng.integers(0, config.n_modes, size=inputs.plan_lengths.shape)
    assert_same_bits(stage2_forward(params, inputs, config, assignments=assignments)[0],
                     stage2_predict(params, inputs, config, assignments=assignments))


def readable_plan_features(inputs, params, config):
    (features, _, mask), _ = plan_encoder_forward(inputs.plan_cells, inputs.plan_lengths, inputs.coarse_features,
                                                  inputs.reward, inputs.coarse_grid,
                                                  nn.subparams(params, "plan_encoder"), config.position_scale)
    return features, mask


def test_live_rows_plan_features_equal_the_readable_encoder(rng):
    # float32's algorithm (MLPs and input projections per visited cell, GRU products on the running rows,
    # the reverse direction from each plan's end) in float64: the readable BiGRU's numbers to 1e-11
    config = twin.tiny_config()
    inputs, params = setup(rng, config, l=50, horizon=9)
    expected, mask = readable_plan_features(inputs, params, config)
    features, live_mask = _plan_features(inputs.plan_cells, inputs.plan_lengths, inputs,
                                         nn.subparams(params, "plan_encoder"), config, live=True)
    assert np.array_equal(live_mask, mask) and features.dtype == np.float64
    assert np.all(features[~mask] == 0.0) and np.abs(expected[mask]).min() > 0
    np.testing.assert_allclose(features, expected, rtol=1e-11, atol=1e-13)
    exact, _ = _plan_features(inputs.plan_cells, inputs.plan_lengths, inputs, nn.subparams(params, "plan_encoder"),
                              config, live=False)
    assert np.array_equal(exact, expected)


@pytest.mark.parametrize("anchored", [False, True])
def test_live_rows_attention_decoder_equals_the_readable_proposals(rng, anchored):
    config = twin.tiny_config(plan_anchor=anchored)
    inputs, params = setup(rng, config, l=30, horizon=8)
    features, mask = readable_plan_features(inputs, params, config)
    n_points = n_points_of(config.n_bezier, config.t_f, config.bezier)
    anchors = _anchor_plans(inputs.plan_cells, inputs.plan_lengths, inputs.coarse_grid, n_points, config)
    (expected, expected_points), _ = proposal_forward(
        features, mask, inputs.agent_feature, nn.subparams(params, "proposal"), n_points=n_points, t_f=config.t_f,
        bezier=True, recurrent=True, position_scale=config.position_scale, anchors=anchors)
    for live in (True, False):
        proposals, points = _proposals(features, mask, inputs.agent_feature, nn.subparams(params, "proposal"), config,
                                       n_points, anchors, live)
        if live:
            np.testing.assert_allclose(proposals, expected, rtol=1e-11, atol=1e-12)
            np.testing.assert_allclose(points, expected_points, rtol=1e-11, atol=1e-12)
        else:
            assert np.array_equal(proposals, expected) and np.array_equal(points, expected_points)


@pytest.mark.parametrize("name", ["miniature", "paper", "no_bezier", "no_recurrent"])
def test_float32_prediction_stays_float32_and_follows_the_readable_forward(rng, name):
    config = twin.tiny_config(**SWITCHES[name], dtype="float32")
    inputs, params = setup(rng, config)
    inputs = inputs._replace(**{k: getattr(inputs, k).astype(np.float32) for k in
                                ("coarse_features", "reward", "fine_features", "agent_feature", "history")})
    readable = stage2_forward(params, inputs, config)[0]
    fast = stage2_predict(params, inputs, config, assignments=readable.assignments)
    reference64 = stage2_forward(params, inputs, replace(config, dtype="float64"), assignments=readable.assignments)[0]
    for field in ("proposals", "points", "modes", "p_mcmc", "offsets", "trajectories", "p_cls", "p"):
        x, y, z = getattr(readable, field), getattr(fast, field), getattr(reference64, field)
        assert x.dtype == y.dtype == np.float32, field                     # no silent upcast
        np.testing.assert_allclose(y, x, rtol=1e-4, atol=1e-4, err_msg=field)
        np.testing.assert_allclose(y, z, rtol=1e-4, atol=1e-4, err_msg=field)


def test_live_rows_follow_the_dtype():
    assert live_rows_of("float32") and live_rows_of(np.float32)
    assert not live_rows_of("float64")


def test_bad_input_raises_the_readable_forwards_value_error(rng):
    config = twin.tiny_config()
    inputs, params = setup(rng, config)
    with pytest.raises(ValueError, match=r"inputs.history must be \(B, t_obs=4, 2\)"):
        stage2_predict(params, inputs._replace(history=inputs.history[:, :2]), config)
    with pytest.raises(ValueError, match="plan_lengths must lie in"):
        stage2_predict(params, inputs._replace(plan_lengths=np.zeros_like(inputs.plan_lengths)), config)
    with pytest.raises(ValueError, match="params do not fit"):
        stage2_predict({k: v for k, v in params.items() if not k.startswith("refine.")}, inputs, config)
