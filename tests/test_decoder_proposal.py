"""Proposal decoder (Eq. 6-9): GRU cell + attention -> control points -> Bezier == torch twin, all variants."""
import numpy as np
import pytest

from gradcheck import assert_close, numerical_grad, readonly, rel_error
from goirl_ref.decoder.proposal import init_proposal, n_points_of, proposal_backward, proposal_forward
from twin_stage2 import leaves, proposal as twin_proposal, tiny_config

VARIANTS = {"paper": {}, "no_bezier": {"bezier": False}, "no_recurrent": {"recurrent": False},
            "neither": {"bezier": False, "recurrent": False}}
ANCHORED = {"anchored": {}, "anchored_no_bezier": {"bezier": False}, "anchored_no_recurrent": {"recurrent": False}}


def setup(rng, config, b=2, l=4, h=5, d=6, f=7, anchored=False):
    n_points = n_points_of(config.n_bezier, config.t_f, config.bezier)
    params = init_proposal(rng, f, d, 8, 8, 8, n_points, recurrent=config.recurrent, anchored=anchored)
    if anchored:     # the zero-initialised residual layer would hide errors in the phi / oneshot gradients
        params = {k: (rng.normal(size=v.shape) * 0.3 if (".1." in k and not k.startswith("attention")) else v)
                  for k, v in params.items()}
    lengths = rng.integers(1, h + 1, size=b * l)
    lengths[0] = 1                                              # a one-state plan
    mask = np.arange(h) < lengths[:, None]
    E = rng.normal(size=(b * l, h, d)) * mask[..., None]
    return params, E, mask, rng.normal(size=(b, f)), n_points


def run(params, E, mask, agent, config, n_points):
    return proposal_forward(E, mask, agent, params, n_points=n_points, t_f=config.t_f, bezier=config.bezier,
                            recurrent=config.recurrent, position_scale=config.position_scale)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_forward_backward_match_torch(torch, rng, variant):
    config = tiny_config(**VARIANTS[variant])
    params, E, mask, agent, n_points = setup(rng, config)
    (proposals, points), cache = run(params, E, mask, agent, config, n_points)
    assert proposals.shape == (2, 4, config.t_f, 2) and points.shape == (2, 4, n_points, 2)
    dprop = rng.normal(size=proposals.shape)
    dE, dagent, grads = proposal_backward(readonly(dprop), cache)
    assert set(grads) == set(params)
    compare_with_twin(torch, params, E, mask, agent, config, dprop, proposals, dE, dagent, grads)


def compare_with_twin(torch, params, E, mask, agent, config, dprop, proposals, dE, dagent, grads, anchors=None):
    """The torch twin's proposals and every gradient (parameters, E, agent) equal ours."""
    tp = leaves(params, torch)
    E_t = torch.tensor(E, requires_grad=True)
    agent_t = torch.tensor(agent, requires_grad=True)
    out = twin_proposal(tp, E_t, torch.tensor(mask), agent_t, config, torch,
                        anchors=None if anchors is None else torch.tensor(anchors))
    out.backward(torch.tensor(dprop))
    assert_close(proposals, out.detach().numpy(), name="proposals")
    for k in params:
        assert_close(grads[k], tp[k].grad.numpy(), name=k)
    assert_close(dE, E_t.grad.numpy(), name="dE")
    assert_close(dagent, agent_t.grad.numpy(), name="dagent")


def test_finite_differences_through_time(rng):
    config = tiny_config()
    params, E, mask, agent, n_points = setup(rng, config, b=1, l=2, h=3, d=4, f=3)
    (proposals, _), cache = run(params, E, mask, agent, config, n_points)
    dprop = rng.normal(size=proposals.shape)
    dE, dagent, grads = proposal_backward(dprop, cache)
    num = numerical_grad(lambda a: run(params, E, mask, a, config, n_points)[0][0], agent, dprop)
    assert rel_error(dagent, num) < 1e-7

    # parameters through time: directional derivatives along random directions (single, well-scaled
    # numbers; entrywise differences of these small gradients are round-off limited)
    for key in ("gru.weight_hh", "gru.weight_ih", "attention.w_key", "attention.w_query", "phi.0.weight", "h0.weight"):
        direction = rng.normal(size=params[key].shape)

        def along(t, key=key, direction=direction):
            return run({**params, key: params[key] + t[0] * direction}, E, mask, agent, config, n_points)[0][0]

        num = numerical_grad(along, np.zeros(1), dprop, h=1e-5)[0]
        assert rel_error(np.sum(grads[key] * direction), num) < 1e-7, key


def test_bezier_proposals_are_curves_of_the_points(rng):
    from goirl_ref.decoder.bezier import bezier_forward
    config = tiny_config()
    params, E, mask, agent, n_points = setup(rng, config)
    (proposals, points), _ = run(params, E, mask, agent, config, n_points)
    np.testing.assert_allclose(proposals, bezier_forward(points, config.t_f)[0], rtol=1e-14)
    # the L plans of a scene share h_0 but not their proposals
    assert not np.allclose(proposals[0, 0], proposals[0, 1])


def test_rejects_batch_mismatch(rng):
    config = tiny_config()
    params, E, mask, agent, n_points = setup(rng, config)
    with pytest.raises(ValueError, match="agent_feature"):
        run(params, E[:7], mask[:7], agent, config, n_points)


@pytest.mark.parametrize("variant", list(ANCHORED))
def test_anchored_forward_backward_match_torch(torch, rng, variant):
    """p_i = a_i + phi(h_{i+1}) with the anchor also fed to the GRU: gradients equal the twin's."""
    config = tiny_config(**ANCHORED[variant])
    params, E, mask, agent, n_points = setup(rng, config, anchored=True)
    anchors = rng.normal(size=(8, n_points, 2)) * 5.0
    (proposals, points), cache = proposal_forward(
        E, mask, agent, params, n_points=n_points, t_f=config.t_f, bezier=config.bezier,
        recurrent=config.recurrent, position_scale=config.position_scale, anchors=readonly(anchors))
    dprop = rng.normal(size=proposals.shape)
    dE, dagent, grads = proposal_backward(readonly(dprop), cache)
    compare_with_twin(torch, params, E, mask, agent, config, dprop, proposals, dE, dagent, grads, anchors)
    # finite differences along a random direction of the agent feature (through time and the anchored
    # outputs; a single well-scaled number, as in test_finite_differences_through_time)
    direction = rng.normal(size=agent.shape)
    num = numerical_grad(lambda t: proposal_forward(
        E, mask, agent + t[0] * direction, params, n_points=n_points, t_f=config.t_f, bezier=config.bezier,
        recurrent=config.recurrent, position_scale=config.position_scale, anchors=anchors)[0][0],
        np.zeros(1), dprop)[0]
    assert rel_error(np.sum(dagent * direction), num) < 1e-7
