"""goirl_ref.nn.losses: Huber on the per-step distance and the hinge loss (App. A.2)."""
import numpy as np
import pytest

from goirl_ref.nn.losses import huber_distance_forward, huber_distance_backward, hinge_forward, hinge_backward
from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads

FD_STEP = 1e-5   # centred-difference step: round-off ~eps |f| / h stays < 1e-7 relative on small entries


def huber_inputs(rng, shape=(2, 3, 5, 2)):
    """pred, target whose per-step distances lie in both branches and away from the kink d = 1."""
    target = rng.normal(size=shape)
    direction = rng.normal(size=shape)
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    d = rng.choice([0.2, 0.5, 0.8, 1.5, 2.5], size=shape[:-1]) + rng.uniform(-0.05, 0.05, size=shape[:-1])
    return target + d[..., None] * direction, target


def torch_huber(torch, pred, target, mask):
    d = torch.linalg.vector_norm(pred - target, dim=-1)
    per_step = torch.nn.functional.huber_loss(d, torch.zeros_like(d), reduction="none", delta=1.0)
    return (per_step * mask).sum(-1) / mask.sum(-1)


# --------------------------------------------------------------------------------------------- Huber

@pytest.mark.parametrize("masked", [False, True], ids=["mean", "masked mean"])
def test_huber_vs_torch_and_finite_differences(rng, torch, masked):
    pred, target = huber_inputs(rng)
    mask = rng.random(pred.shape[:-1]) < 0.7 if masked else np.ones(pred.shape[:-1], dtype=bool)
    mask[..., 0] = True                                  # every row keeps a step
    loss, cache = huber_distance_forward(pred, target, mask if masked else None)
    dloss = rng.normal(size=loss.shape)
    t_loss, t_grads = torch_grads(lambda pred, target, mask: torch_huber(torch, pred, target, mask),
                                  {"pred": pred, "target": target, "mask": mask}, dloss, torch=torch)
    dpred = huber_distance_backward(dloss, cache)
    assert_close(loss, t_loss, name="huber loss")
    assert_close(dpred, t_grads["pred"], name="huber dpred")
    num = numerical_grad(lambda v: huber_distance_forward(v, target, mask if masked else None)[0], pred, dloss,
                         h=FD_STEP)
    assert rel_error(dpred, num) < 1e-7


def test_huber_hand_computed_both_branches():
    target = np.zeros((1, 3, 2))
    pred = np.array([[[0.3, 0.4], [3.0, 4.0], [0.6, 0.8]]])      # d = 0.5, 5, 1 (exactly: linear branch)
    loss, cache = huber_distance_forward(pred, target)
    assert_close(loss, np.array([(0.125 + 4.5 + 0.5) / 3]))
    dpred = huber_distance_backward(np.array([3.0]), cache)
    # quadratic: diff; linear: diff / d (unit vector)
    assert_close(dpred, np.array([[[0.3, 0.4], [0.6, 0.8], [0.6, 0.8]]]))


def test_huber_zero_distance_has_zero_gradient():
    pred = np.array([[[1.0, 2.0], [1.0, 2.0]]])
    target = np.array([[[1.0, 2.0], [0.0, 2.0]]])                 # d = 0 at step 0, d = 1 at step 1
    loss, cache = huber_distance_forward(pred, target)
    dpred = huber_distance_backward(np.ones(1), cache)
    assert np.all(np.isfinite(dpred))
    assert np.array_equal(dpred[0, 0], [0.0, 0.0])
    assert_close(loss, np.array([0.25]))


def test_huber_masked_steps_ignored_empty_row_zero_and_nan(rng):
    pred, target = huber_inputs(rng, (3, 4, 2))
    mask = np.array([[True, True, False, False], [False] * 4, [True] * 4])
    pred_nan = np.where(mask[..., None], pred, np.nan)
    loss, cache = huber_distance_forward(pred_nan, target, mask)
    ref, _ = huber_distance_forward(pred[:, :2], target[:, :2])
    assert_close(loss[0], ref[0], name="masked mean == mean over the valid steps")
    assert loss[1] == 0.0
    dpred = huber_distance_backward(np.ones(3), cache)
    assert np.all(np.isfinite(dpred)) and np.all(dpred[~mask] == 0.0)
    pred_bad = pred.copy()
    pred_bad[2, 1, 0] = np.nan                                    # NaN at a valid step: reaches the loss
    loss, cache = huber_distance_forward(pred_bad, target, mask)
    assert np.isnan(loss[2]) and np.all(np.isfinite(loss[:2]))
    assert np.all(np.isnan(huber_distance_backward(np.ones(3), cache)[2, 1]))


def test_huber_readonly_inputs(rng):
    pred, target = huber_inputs(rng, (2, 3, 2))
    mask = np.array([[True, False, True], [True, True, True]])
    dloss = rng.normal(size=2)
    p_ro, t_ro, m_ro, d_ro = readonly(pred, target, mask, dloss)
    _, cache = huber_distance_forward(p_ro, t_ro, m_ro)
    first = huber_distance_backward(d_ro, cache)
    assert np.array_equal(first, huber_distance_backward(d_ro, cache))
    assert np.array_equal(p_ro, pred) and np.array_equal(d_ro, dloss)


def test_huber_bad_input_raises_value_error():
    with pytest.raises(ValueError, match="pred and target must both be"):
        huber_distance_forward(np.zeros((2, 3, 2)), np.zeros((2, 4, 2)))
    with pytest.raises(ValueError, match=r"mask must be a bool array of shape \(2, 3\)"):
        huber_distance_forward(np.zeros((2, 3, 2)), np.zeros((2, 3, 2)), np.ones((2, 3)))


# --------------------------------------------------------------------------------------------- hinge

def hinge_inputs(rng, n_rows=6, n_modes=4):
    """Random probabilities whose margin violations stay away from the kink at 0."""
    while True:
        logits = 2.0 * rng.normal(size=(n_rows, n_modes))
        p_cls = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
        winner = rng.integers(0, n_modes, size=n_rows)
        violation = p_cls - p_cls[np.arange(n_rows), winner][:, None] + 0.2
        if np.min(np.abs(violation)) > 1e-3:
            return p_cls, winner


def test_hinge_vs_torch_multi_margin_and_finite_differences(rng, torch):
    p_cls, winner = hinge_inputs(rng)
    loss, cache = hinge_forward(p_cls, winner)
    dloss = rng.normal(size=loss.shape)
    K = p_cls.shape[1]
    # torch's multi_margin_loss divides by K; the paper's hinge by K - 1
    t_loss, t_grads = torch_grads(
        lambda p_cls, winner: torch.nn.functional.multi_margin_loss(p_cls, winner, margin=0.2,
                                                                    reduction="none") * K / (K - 1),
        {"p_cls": p_cls, "winner": winner}, dloss, torch=torch)
    dp = hinge_backward(dloss, cache)
    assert_close(loss, t_loss, name="hinge loss")
    assert_close(dp, t_grads["p_cls"], name="hinge dp")
    rival = np.arange(K)[None, :] != winner[:, None]
    active = p_cls - p_cls[np.arange(len(winner)), winner][:, None] + 0.2 > 0
    assert np.any(rival & active) and np.any(rival & ~active)    # both branches of max(., 0) are exercised
    num = numerical_grad(lambda v: hinge_forward(v, winner)[0], p_cls, dloss, h=FD_STEP)
    assert rel_error(dp, num) < 1e-7


def test_hinge_hand_computed():
    p_cls = np.array([[0.5, 0.4, 0.1]] * 3)
    loss, cache = hinge_forward(p_cls, np.array([0, 1, 2]))
    # winner 0: max(0.1, 0) + max(-0.2, 0) = 0.1; winner 1: 0.3 + 0; winner 2: 0.6 + 0.5; all / (K-1) = 2
    assert_close(loss, np.array([0.05, 0.15, 0.55]))
    dp = hinge_backward(np.array([1.0, 2.0, 4.0]), cache)
    assert_close(dp, np.array([[-0.5, 0.5, 0.0], [1.0, -1.0, 0.0], [2.0, 2.0, -4.0]]))


def test_hinge_single_mode_is_zero():
    # K = 1: no rival, the sum over k != k* is empty -> loss 0 and gradient 0 (documented choice)
    loss, cache = hinge_forward(np.array([[1.0], [0.3]]), np.array([0, 0]))
    assert np.array_equal(loss, [0.0, 0.0])
    assert np.array_equal(hinge_backward(np.array([1.0, 1.0]), cache), np.zeros((2, 1)))


def test_hinge_nan_row_and_readonly(rng):
    p_cls, winner = hinge_inputs(rng, n_rows=3)
    p_cls[1, 2] = np.nan
    dloss = rng.normal(size=3)
    p_ro, w_ro, d_ro = readonly(p_cls, winner, dloss)
    loss, cache = hinge_forward(p_ro, w_ro)
    dp = hinge_backward(d_ro, cache)
    assert np.isnan(loss[1]) and np.all(np.isfinite(loss[[0, 2]]))
    assert np.all(np.isnan(dp[1])) and np.all(np.isfinite(dp[[0, 2]]))
    assert np.array_equal(dp, hinge_backward(d_ro, cache), equal_nan=True)


def test_hinge_bad_winner_raises_value_error():
    with pytest.raises(ValueError, match=r"winner values must lie in \[0, 3\)"):
        hinge_forward(np.full((2, 3), 1 / 3), np.array([0, 3]))
    with pytest.raises(ValueError, match=r"winner must be an int array of shape \(2,\)"):
        hinge_forward(np.full((2, 3), 1 / 3), np.array([0.0, 1.0]))
