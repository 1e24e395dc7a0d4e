"""encoder.adaptor: nearest-DA-node gather into the fine grid and its scatter-add backward."""
import numpy as np
import pytest

from goirl_ref.encoder.adaptor import adaptor_forward, adaptor_backward
from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads


def case(rng, B=2, H=4, W=5, n_d=7, f=3):
    nearest = rng.integers(-1, n_d, size=(B, H, W))
    nearest[0, 0, :3] = 2                                    # one node nearest to several cells
    return rng.standard_normal((n_d, f)), nearest


def test_adaptor_forward_by_hand(rng):
    C_D, nearest = case(rng)
    C_fine, _ = adaptor_forward(C_D, nearest)
    assert C_fine.shape == (2, 3, 4, 5)
    b, r, c = 1, 2, 3
    expect = C_D[nearest[b, r, c]] if nearest[b, r, c] >= 0 else np.zeros(3)
    assert np.array_equal(C_fine[b, :, r, c], expect)
    assert np.all(C_fine.transpose(0, 2, 3, 1)[nearest < 0] == 0)


def test_adaptor_vs_torch_and_fd(torch, rng):
    C_D, nearest = case(rng)
    C_fine, cache = adaptor_forward(readonly(C_D), readonly(nearest))
    d = rng.standard_normal(C_fine.shape)
    dC_D = adaptor_backward(readonly(d), cache)

    def torch_fn(C_D, nearest):
        valid = (nearest >= 0)[..., None]
        rows = C_D[nearest.clamp(min=0)] * valid                               # B, H, W, F
        return rows.permute(0, 3, 1, 2)

    t_out, t_grads = torch_grads(torch_fn, {"C_D": C_D, "nearest": nearest}, d, torch=torch)
    assert_close(C_fine, t_out, name="C_fine")
    assert_close(dC_D, t_grads["C_D"], name="dC_D")
    assert rel_error(dC_D, numerical_grad(lambda v: adaptor_forward(v, nearest)[0], C_D, d)) < 1e-7
    assert_close(dC_D[2], d.transpose(0, 2, 3, 1)[nearest == 2].sum(axis=0))   # cells (0, 0, 0..2) and more


def test_adaptor_all_undrivable_and_bad_input(rng):
    C_fine, cache = adaptor_forward(np.zeros((0, 3)), np.full((1, 2, 2), -1))
    assert C_fine.shape == (1, 3, 2, 2) and np.all(C_fine == 0)
    assert adaptor_backward(np.ones((1, 3, 2, 2)), cache).shape == (0, 3)
    with pytest.raises(ValueError, match=r"dC_fine must be \(1, 3, 2, 2\)"):
        adaptor_backward(np.ones((1, 4, 2, 2)), cache)
    with pytest.raises(ValueError, match=r"nearest values must lie in \[-1, 2\)"):
        adaptor_forward(np.zeros((2, 3)), np.full((1, 2, 2), 2))
    with pytest.raises(ValueError, match="int \\(B, H, W\\)"):
        adaptor_forward(np.zeros((2, 3)), np.zeros((2, 2)))

