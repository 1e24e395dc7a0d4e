"""L2A + A2A trained in stage 2 (encoder.agent_context, Stage2Config.train_agent_fusion) == torch twin.

The whole stage-2 step with the agent fusion: every parameter gradient (decoder and ``agent_fusion.*``)
equals the torch twin built from twin_stage1's attention layers and twin_stage2's decoder (rtol 1e-8);
finite differences along a direction of an agent-fusion weight; with the stage-1 weights the stage-2
agent feature is stage 1's ``target_feature``; nothing reaches the frozen stage-1 features.
"""
import numpy as np
import pytest

import twin_stage1
import twin_stage2
from gradcheck import assert_close, numerical_grad, rel_error
from goirl_ref import model
from goirl_ref.decoder.loss import stage2_loss_from_outputs
from goirl_ref.decoder.stage2 import stage2_forward
from goirl_ref.encoder import collate, init_stage1, stage1_forward
from goirl_ref.encoder.agent_context import agent_contexts, agent_feature_backward, agent_feature_forward
from stage1_scenes import N_FUTURE, N_OBSERVED, tiny_preprocess_config, tiny_scenes, tiny_stage1_config


@pytest.fixture
def world(rng):
    s1 = tiny_stage1_config()
    config = model.GoIRLConfig(preprocess=tiny_preprocess_config(), stage1=s1,
                               stage2=twin_stage2.tiny_config(t_f=N_FUTURE, t_obs=N_OBSERVED))
    scenes = tiny_scenes(rng, 3)
    params1 = init_stage1(rng, s1)
    params2 = model.init_stage2_for(rng, config, params1)
    params2 = {k: (0.3 * rng.normal(size=v.shape) if not v.any() else v) for k, v in params2.items()}
    s1out = model.stage1_outputs(params1, scenes, config)
    return config, scenes, params1, params2, s1out


def twin_agent_feature(tp, contexts, s1, torch):
    """A2A(L2A(A, L))[target] in torch, edges by brute-force cdist (twin_stage1)."""
    cat = lambda name: np.concatenate([getattr(c, name) for c in contexts])   # noqa: E731
    a_batch = np.repeat(np.arange(len(contexts)), [len(c.agents) for c in contexts])
    l_batch = np.repeat(np.arange(len(contexts)), [len(c.lanes) for c in contexts])
    a_pos, l_pos = cat("agent_positions"), cat("lane_positions")
    A = torch.tensor(cat("agents"))
    L = torch.tensor(cat("lanes"))
    e_l2a = twin_stage1.cdist_edges(a_pos, a_batch, l_pos, l_batch, s1.radius_l2a, torch)
    e_a2a = twin_stage1.cdist_edges(a_pos, a_batch, a_pos, a_batch, s1.radius_a2a, torch)
    A = twin_stage1.attention_stack(A, torch.tensor(a_pos), L, torch.tensor(l_pos), e_l2a,
                                    twin_stage1.sub(tp, "agent_fusion.l2a"), torch)
    A = twin_stage1.attention_stack(A, torch.tensor(a_pos), A, torch.tensor(a_pos), e_a2a,
                                    twin_stage1.sub(tp, "agent_fusion.a2a"), torch, self_attention=True)
    offsets = np.concatenate([[0], np.cumsum([len(c.agents) for c in contexts])[:-1]])
    return A[torch.tensor(offsets + np.array([c.target for c in contexts]))]


def test_stage1_weights_reproduce_stage1_target_feature(world):
    config, scenes, params1, _, s1out = world
    fresh = model.init_stage2_for(np.random.default_rng(0), config, params1)
    feature, _ = model.agent_feature(fresh, s1out, config)
    np.testing.assert_allclose(feature, s1out["target_feature"], rtol=0, atol=1e-12)
    # the contexts hold what L2A reads: the agent-encoder output and the fused lanes of each scene
    batch = collate(scenes)
    outputs, _ = stage1_forward(params1, batch, config.stage1)
    contexts = agent_contexts(params1, batch, outputs)
    assert sum(len(c.lanes) for c in contexts) == len(outputs.C_L)
    assert [c.target for c in contexts] == [0, 0, 0]                         # the focal is row 0 of a scene


def test_stage2_step_with_agent_fusion_matches_twin(torch, world, rng):
    config, scenes, _, params2, s1out = world
    gt, _ = model.focal_future(scenes, config.stage2.t_f)
    grids = (scenes[0].coarse_grid, scenes[0].fine_grid)
    loss, parts, grads = model.stage2_loss_and_grads(params2, s1out, gt, grids, config, np.random.default_rng(3))
    assert set(grads) == set(params2) and any(k.startswith("agent_fusion.l2a") for k in grads)
    # replay the same plans and K-means assignment in torch
    replay = np.random.default_rng(3)                      # plans first, then the K-means seeds
    _, cells, lengths = model.sample_from_policy(s1out, config, replay, config.stage2.n_plans_train)
    feature, _ = model.agent_feature(params2, s1out, config)
    inputs = model.stage2_inputs(s1out, cells, lengths, grids, feature, demo=True)
    outputs, _ = stage2_forward(model.decoder_params(params2), inputs, config.stage2, replay)
    assert_close(loss, stage2_loss_from_outputs(outputs, gt, config.stage2)[0], rtol=1e-12, name="replayed loss")

    tp = twin_stage2.leaves(params2, torch)
    t_feature = twin_agent_feature(tp, s1out["agent_context"], config.stage1, torch)
    assert_close(feature, t_feature.detach().numpy(), rtol=1e-10, name="agent feature")
    out_t = twin_stage2.forward(tp, inputs, config.stage2, outputs.assignments, torch,
                                {"agent_feature": t_feature})
    total, _, _ = twin_stage2.loss(out_t, gt, config.stage2, torch)
    total.backward()
    assert_close(loss, total.item(), rtol=1e-10, name="loss")
    scale = max(float(np.max(np.abs(tp[k].grad.numpy()))) for k in params2)
    for k in params2:
        if k == "refine.cls.bias":     # vanishes mathematically (softmax is shift invariant): round-off both sides
            assert max(np.max(np.abs(grads[k])), np.max(np.abs(tp[k].grad.numpy()))) < 1e-13 * scale
            continue
        assert_close(grads[k], tp[k].grad.numpy(), rtol=1e-8, name=f"grad {k}")


def test_agent_fusion_finite_differences(world, rng):
    config, _, _, params2, s1out = world
    s1 = config.stage1
    agent_params = {k[len("agent_fusion."):]: v for k, v in params2.items() if k.startswith("agent_fusion.")}
    contexts = s1out["agent_context"]
    feature, cache = agent_feature_forward(agent_params, contexts, s1.radius_l2a, s1.radius_a2a)
    dout = rng.normal(size=feature.shape)
    grads = agent_feature_backward(dout, cache)
    assert set(grads) == set(agent_params)
    for key in ("l2a.layers.0.query.weight", "l2a.layers.0.dist.0.weight", "a2a.layers.0.value.weight",
                "a2a.layers.0.linear.weight"):
        direction = rng.normal(size=agent_params[key].shape)

        def along(t, key=key, direction=direction):
            moved = {**agent_params, key: agent_params[key] + t[0] * direction}
            return agent_feature_forward(moved, contexts, s1.radius_l2a, s1.radius_a2a)[0]

        num = numerical_grad(along, np.zeros(1), dout, h=1e-6)[0]
        assert rel_error(np.sum(grads[key] * direction), num) < 1e-7, key


def test_frozen_agent_fusion_uses_stage1_feature(world):
    config, scenes, _, params2, s1out = world
    frozen = config.with_ablation("frozen_agent_fusion")
    feature, cache = model.agent_feature(params2, s1out, frozen)
    assert cache is None and feature is s1out["target_feature"]
    with pytest.raises(ValueError, match="no scenes"):
        agent_feature_forward({}, [], 6.0, 100.0)
    with pytest.raises(ValueError, match="no agent_fusion"):
        model.agent_feature(model.decoder_params(params2), s1out, config)
