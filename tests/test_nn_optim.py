"""goirl_ref.nn.optim.AdamW vs torch.optim.AdamW: 10 steps, save/restore mid-way, bad input."""
import numpy as np
import pytest

from goirl_ref.nn.optim import AdamW
from gradcheck import assert_close, readonly

HYPER = dict(lr=0.05, betas=(0.8, 0.95), eps=1e-6, weight_decay=0.1)   # non-defaults: each one matters


def make_params(rng):
    return {"lin.weight": rng.normal(size=(3, 4)), "lin.bias": rng.normal(size=3), "gain": rng.normal(size=())}


def grad_sequence(rng, params, n_steps=10):
    # gradients of varying scale per step, as training produces
    return [{k: rng.normal(size=p.shape) * 10.0 ** rng.uniform(-3, 1) for k, p in params.items()}
            for _ in range(n_steps)]


def torch_adamw(torch, params, grads_seq):
    """torch.optim.AdamW on the same starting values; returns the parameters after every step."""
    tensors = {k: torch.tensor(v, requires_grad=True) for k, v in params.items()}
    opt = torch.optim.AdamW(list(tensors.values()), **HYPER)
    history = []
    for grads in grads_seq:
        for k, t in tensors.items():
            t.grad = torch.tensor(grads[k])
        opt.step()
        history.append({k: t.detach().numpy().copy() for k, t in tensors.items()})
    state = {k: opt.state[t] for k, t in tensors.items()}
    return history, state


def test_adamw_matches_torch_for_10_steps(rng, torch):
    params = make_params(rng)
    grads_seq = grad_sequence(rng, params)
    history, t_state = torch_adamw(torch, params, grads_seq)
    ours = {k: v.copy() for k, v in params.items()}
    opt = AdamW(ours, **HYPER)
    for step, grads in enumerate(grads_seq):
        opt.step(grads)
        for k in ours:
            assert_close(ours[k], history[step][k], name=f"step {step + 1} {k}")
    state = opt.state_dict()
    assert int(state["step"]) == 10
    for k in ours:
        assert_close(state[f"exp_avg.{k}"], t_state[k]["exp_avg"].numpy(), name=f"exp_avg {k}")
        assert_close(state[f"exp_avg_sq.{k}"], t_state[k]["exp_avg_sq"].numpy(), name=f"exp_avg_sq {k}")
        assert not np.allclose(ours[k], params[k], rtol=1e-3)      # the parameters really moved


def test_adamw_state_dict_roundtrip_through_npz_continues_identically(rng, torch, tmp_path):
    params = make_params(rng)
    grads_seq = grad_sequence(rng, params)
    history, _ = torch_adamw(torch, params, grads_seq)
    ours = {k: v.copy() for k, v in params.items()}
    opt = AdamW(ours, **HYPER)
    for grads in grads_seq[:5]:
        opt.step(grads)
    np.savez(tmp_path / "adamw.npz", **opt.state_dict())
    with np.load(tmp_path / "adamw.npz", allow_pickle=False) as f:
        loaded = {k: f[k] for k in f.files}
    resumed_params = {k: v.copy() for k, v in ours.items()}
    resumed = AdamW(resumed_params, **HYPER)
    resumed.load_state_dict(loaded)
    for grads in grads_seq[5:]:
        opt.step(grads)
        resumed.step(grads)
    for k in ours:
        assert np.array_equal(resumed_params[k], ours[k]), k           # bit-identical continuation
        assert_close(resumed_params[k], history[-1][k], name=f"resumed vs torch {k}")


def test_adamw_first_step_by_hand(rng):
    # step 1: m_hat = g and sqrt(v_hat) = |g|, so p1 = p0 (1 - lr wd) - lr g / (|g| + eps)
    p0 = rng.normal(size=5)
    g = rng.normal(size=5)
    p = p0.copy()
    AdamW({"p": p}, **HYPER).step({"p": g})
    lr, wd, eps = HYPER["lr"], HYPER["weight_decay"], HYPER["eps"]
    assert_close(p, p0 * (1 - lr * wd) - lr * g / (np.abs(g) + eps))


def test_adamw_state_dict_is_a_copy_and_grads_are_not_written(rng):
    params = make_params(rng)
    opt = AdamW(params, **HYPER)
    grads = {k: readonly(rng.normal(size=p.shape)) for k, p in params.items()}
    opt.step(grads)                                                   # read-only grads: no write
    state = opt.state_dict()
    state["exp_avg.lin.bias"][:] = 123.0
    assert not np.any(opt.state_dict()["exp_avg.lin.bias"] == 123.0)
    assert set(state) == {"step", *(f"{s}.{k}" for s in ("exp_avg", "exp_avg_sq") for k in params)}


def test_adamw_rejects_bad_grads_without_updating(rng):
    params = make_params(rng)
    before = {k: v.copy() for k, v in params.items()}
    opt = AdamW(params, **HYPER)
    grads = {k: rng.normal(size=p.shape) for k, p in params.items()}
    bad = {**grads, "lin.bias": np.array([0.0, np.nan, 0.0])}
    with pytest.raises(ValueError, match=r"grads\['lin.bias'\] holds NaN or inf"):
        opt.step(bad)
    with pytest.raises(ValueError, match=r"missing \['gain'\]"):
        opt.step({k: v for k, v in grads.items() if k != "gain"})
    with pytest.raises(ValueError, match=r"grads\['lin.weight'\] has shape \(4, 3\)"):
        opt.step({**grads, "lin.weight": np.zeros((4, 3))})
    assert all(np.array_equal(params[k], before[k]) for k in params)
    assert int(opt.state_dict()["step"]) == 0


def test_adamw_rejects_bad_params_and_state(rng):
    with pytest.raises(ValueError, match=r"params\['w'\] must be a writeable float64"):
        AdamW({"w": np.zeros(3, dtype=np.float32)})
    with pytest.raises(ValueError, match="params is empty"):
        AdamW({})
    opt = AdamW(make_params(rng), **HYPER)
    state = opt.state_dict()
    with pytest.raises(ValueError, match=r"missing keys \['exp_avg.gain'\]"):
        opt.load_state_dict({k: v for k, v in state.items() if k != "exp_avg.gain"})
    with pytest.raises(ValueError, match="moments of 'lin.bias' have shapes"):
        opt.load_state_dict({**state, "exp_avg.lin.bias": np.zeros(4)})
    with pytest.raises(ValueError, match="'step' must be a non-negative int"):
        opt.load_state_dict({**state, "step": np.array(1.5)})
