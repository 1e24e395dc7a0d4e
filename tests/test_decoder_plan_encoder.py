"""Plan encoder (Eq. 5 + masked BiGRU) == the torch twin (nn.GRU with pack_padded_sequence)."""
import numpy as np
import pytest

from gradcheck import assert_close, numerical_grad, readonly, rel_error
from goirl_ref.decoder.plan_encoder import init_plan_encoder, plan_encoder_backward, plan_encoder_forward
from twin_stage2 import leaves, plan_encoder as twin_plan_encoder, random_inputs, tiny_config

SCALE = 12.0


def setup(rng, **kw):
    config = tiny_config()
    inputs = random_inputs(rng, config, **kw)
    params = init_plan_encoder(rng, inputs.coarse_features.shape[1], 4, 3, 3, 8)
    return inputs, params


def run(inputs, params, coarse=None, reward=None):
    return plan_encoder_forward(inputs.plan_cells, inputs.plan_lengths,
                                inputs.coarse_features if coarse is None else coarse,
                                inputs.reward if reward is None else reward, inputs.coarse_grid, params, SCALE)


def test_forward_backward_match_torch(torch, rng):
    inputs, params = setup(rng)
    inputs.plan_lengths[0, :3] = [1, 5, 2]                  # a one-state plan, a full one, a short one
    (E, final, mask), cache = run(inputs, params)
    assert E.shape == (24, 5, 16) and final.shape == (24, 16)
    np.testing.assert_array_equal(E[~mask], 0.0)          # padded steps give zero rows
    dE = rng.normal(size=E.shape)
    grads, dcoarse, dreward = plan_encoder_backward(readonly(dE), np.zeros_like(final), cache)
    assert set(grads) == set(params)

    tp = leaves(params, torch)
    coarse = torch.tensor(inputs.coarse_features, requires_grad=True)
    reward = torch.tensor(inputs.reward, requires_grad=True)
    E_t, mask_t = twin_plan_encoder(tp, inputs.plan_cells, inputs.plan_lengths, coarse, reward,
                                    inputs.coarse_grid, SCALE, torch)
    E_t.backward(torch.tensor(dE))
    np.testing.assert_array_equal(mask, mask_t.numpy())
    assert_close(E, E_t.detach().numpy(), name="E(tau)")
    for k in params:
        assert_close(grads[k], tp[k].grad.numpy(), name=k)
    assert_close(dcoarse, coarse.grad.numpy(), name="dC_coarse")
    assert_close(dreward, reward.grad.numpy(), name="dR")


def test_final_states_gradient_and_finite_differences(rng):
    inputs, params = setup(rng, b=1, l=3, horizon=4)
    (E, final, _), cache = run(inputs, params)
    dE, dfinal = rng.normal(size=E.shape), rng.normal(size=final.shape)
    _, _, dreward = plan_encoder_backward(dE, dfinal, cache)

    def f(reward):
        (E2, final2, _), _ = run(inputs, params, reward=reward)
        return np.concatenate([E2.reshape(-1), final2.reshape(-1)])

    # h = 1e-5: the sum over ~100 outputs makes h = 1e-6 round-off limited (~1e-7 relative)
    num = numerical_grad(f, inputs.reward, np.concatenate([dE.reshape(-1), dfinal.reshape(-1)]), h=1e-5)
    assert rel_error(dreward, num) < 1e-7


def test_state_embedding_reads_the_plan_cells(rng):
    """A plan state's coarse feature / reward are those of its cell: changing another cell changes nothing."""
    inputs, params = setup(rng, b=1, l=2, horizon=3)
    visited = np.zeros(inputs.reward.shape[1:], dtype=bool)
    visited[inputs.plan_cells[0, ..., 0], inputs.plan_cells[0, ..., 1]] = True
    coarse = inputs.coarse_features.copy()
    coarse[0][:, ~visited] += 5.0
    np.testing.assert_array_equal(run(inputs, params)[0][0], run(inputs, params, coarse=coarse)[0][0])


def test_rejects_cells_outside_grid_and_bad_lengths(rng):
    inputs, params = setup(rng, b=1, l=2, horizon=3)
    cells = inputs.plan_cells.copy()
    cells[0, 1, 2] = [6, 0]
    with pytest.raises(ValueError, match="outside"):
        plan_encoder_forward(cells, inputs.plan_lengths, inputs.coarse_features, inputs.reward,
                             inputs.coarse_grid, params, SCALE)
    with pytest.raises(ValueError, match="plan_lengths"):
        plan_encoder_forward(inputs.plan_cells, np.zeros((1, 2), dtype=np.int64), inputs.coarse_features,
                             inputs.reward, inputs.coarse_grid, params, SCALE)
