"""goirl_ref.nn.rnn: GRU cell, masked GRU and BiGRU vs torch.nn.GRUCell / nn.GRU and finite differences."""
import numpy as np
import pytest

from goirl_ref.nn.rnn import (
    gru_cell_forward, gru_cell_backward, gru_forward, gru_backward, bigru_forward, bigru_backward,
    init_gru_cell, init_bigru,
)
from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads

B, T, F_IN, H = 3, 4, 3, 2
FD_STEP = 1e-5   # sequence losses sum many terms: h = 1e-5 balances round-off (~eps/h) and truncation (~h^2)
LENGTHS = np.array([4, 2, 3])                       # row 0 full, rows 1 and 2 padded at the end


def prefix_mask(lengths, n_steps=T):
    return np.arange(n_steps)[None, :] < np.asarray(lengths)[:, None]


def to_np(state_dict):
    return {k: v.detach().numpy().astype(np.float64).copy() for k, v in state_dict.items()}


def flat(*arrays):
    return np.concatenate([np.asarray(a).ravel() for a in arrays])


# ------------------------------------------------------------------------------------------ GRU cell

def test_gru_cell_forward_equals_torch_grucell_state_dict(rng, torch):
    torch.manual_seed(0)
    cell = torch.nn.GRUCell(F_IN, H)
    params = to_np(cell.state_dict())
    assert set(params) == {"weight_ih", "weight_hh", "bias_ih", "bias_hh"}
    x, h = rng.normal(size=(B, F_IN)), rng.normal(size=(B, H))
    h_new, _ = gru_cell_forward(x, h, params)
    expected = cell(torch.tensor(x), torch.tensor(h)).detach().numpy()
    assert_close(h_new, expected, name="GRUCell forward")


def test_gru_cell_backward_vs_torch_autograd(rng, torch):
    params = init_gru_cell(rng, F_IN, H)
    x, h = rng.normal(size=(B, F_IN)), rng.normal(size=(B, H))
    h_new, cache = gru_cell_forward(x, h, params)
    dout = rng.normal(size=h_new.shape)
    cell = torch.nn.GRUCell(F_IN, H)
    t_out, t_grads = torch_grads(lambda x, h, **p: torch.func.functional_call(cell, p, (x, h)),
                                 {"x": x, "h": h, **params}, dout, torch=torch)
    dx, dh, grads = gru_cell_backward(dout, cache)
    assert_close(h_new, t_out, name="h_new")
    assert_close(dx, t_grads["x"], name="dx")
    assert_close(dh, t_grads["h"], name="dh")
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)


def test_gru_cell_finite_differences(rng):
    params = init_gru_cell(rng, F_IN, H)
    x, h = rng.normal(size=(B, F_IN)), rng.normal(size=(B, H))
    dout = rng.normal(size=(B, H))
    dx, dh, grads = gru_cell_backward(dout, gru_cell_forward(x, h, params)[1])
    assert rel_error(dx, numerical_grad(lambda v: gru_cell_forward(v, h, params)[0], x, dout)) < 1e-7
    assert rel_error(dh, numerical_grad(lambda v: gru_cell_forward(x, v, params)[0], h, dout)) < 1e-7
    for k in params:
        num = numerical_grad(lambda v: gru_cell_forward(x, h, {**params, k: v})[0], params[k], dout)
        assert rel_error(grads[k], num) < 1e-7, k


def test_gru_cell_readonly_inputs(rng):
    params = init_gru_cell(rng, F_IN, H)
    x, h, dout = rng.normal(size=(B, F_IN)), rng.normal(size=(B, H)), rng.normal(size=(B, H))
    x_ro, h_ro, dout_ro = readonly(x, h, dout)
    params_ro = {k: readonly(v) for k, v in params.items()}
    _, cache = gru_cell_forward(x_ro, h_ro, params_ro)
    first = gru_cell_backward(dout_ro, cache)
    second = gru_cell_backward(dout_ro, cache)
    assert np.array_equal(x_ro, x) and np.array_equal(h_ro, h) and np.array_equal(dout_ro, dout)
    assert all(np.array_equal(params_ro[k], params[k]) for k in params)
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    assert all(np.array_equal(first[2][k], second[2][k]) for k in params)


def test_gru_cell_saturated_gates_stay_finite():
    # |pre-activations| ~ 1e3: the sigmoid must not overflow, h' must be (1 - z) n + z h with z in {0, 1}
    params = {"weight_ih": np.full((3, 1), 1e3), "weight_hh": np.zeros((3, 1)),
              "bias_ih": np.zeros(3), "bias_hh": np.zeros(3)}
    with np.errstate(over="raise"):
        h_new, _ = gru_cell_forward(np.array([[1.0], [-1.0]]), np.array([[0.3], [0.3]]), params)
    assert_close(h_new, np.array([[0.3], [-1.0]]))


def test_gru_cell_bad_params_raise_value_error(rng):
    params = init_gru_cell(rng, F_IN, H)
    x, h = np.zeros((B, F_IN)), np.zeros((B, H))
    with pytest.raises(ValueError, match=r"missing \['bias_hh'\]"):
        gru_cell_forward(x, h, {k: v for k, v in params.items() if k != "bias_hh"})
    with pytest.raises(ValueError, match=r"params\['weight_ih'\] has shape \(6, 3\), expected \(6, 4\)"):
        gru_cell_forward(np.zeros((B, 4)), h, params)
    with pytest.raises(ValueError, match="h has 3 features"):
        gru_cell_forward(x, np.zeros((B, 3)), params)


def test_init_gru_cell_matches_torch_layout_and_bounds(rng, torch):
    params = init_gru_cell(rng, 5, 16)
    cell = torch.nn.GRUCell(5, 16)
    cell.load_state_dict({k: torch.tensor(v) for k, v in params.items()})   # strict: same keys and shapes
    values = np.concatenate([v.ravel() for v in params.values()])
    assert np.abs(values).max() <= 0.25 and np.abs(values).max() > 0.24    # U(-1/sqrt(16), 1/sqrt(16))
    assert abs(values.mean()) < 0.02


# ---------------------------------------------------------------------------------------- masked GRU

def torch_gru_packed(torch, x, lengths, h0, params):
    gru = torch.nn.GRU(F_IN, H, batch_first=True)
    packed = torch.nn.utils.rnn.pack_padded_sequence(x, torch.tensor(lengths), batch_first=True,
                                                     enforce_sorted=False)
    out, h_n = torch.func.functional_call(gru, params, (packed, h0[None]))
    out, _ = torch.nn.utils.rnn.pad_packed_sequence(out, batch_first=True, total_length=T)
    return torch.cat([out.reshape(-1), h_n[0].reshape(-1)])


def test_gru_prefix_mask_equals_torch_gru_packed(rng, torch):
    params = init_gru_cell(rng, F_IN, H)
    x, h0 = rng.normal(size=(B, T, F_IN)), rng.normal(size=(B, H))
    mask = prefix_mask(LENGTHS)
    outputs, h_last, cache = gru_forward(x, mask, h0, params)
    doutputs, dh_last = rng.normal(size=outputs.shape), rng.normal(size=h_last.shape)
    gru_params = {f"{k}_l0": v for k, v in params.items()}
    t_out, t_grads = torch_grads(lambda x, h0, **p: torch_gru_packed(torch, x, LENGTHS, h0, p),
                                 {"x": x, "h0": h0, **gru_params}, flat(doutputs, dh_last), torch=torch)
    assert_close(flat(outputs, h_last), t_out, name="outputs || h_last")
    assert np.all(outputs[~mask] == 0.0)
    dx, dh0, grads = gru_backward(doutputs, dh_last, cache)
    assert_close(dx, t_grads["x"], name="dx")
    assert np.all(dx[~mask] == 0.0)
    assert_close(dh0, t_grads["h0"], name="dh0")
    for k in params:
        assert_close(grads[k], t_grads[f"{k}_l0"], name=k)


def torch_gru_loop(torch, x, mask, h0, params):
    """A non-prefix mask in torch: nn.GRUCell per step, torch.where to carry the state."""
    cell = torch.nn.GRUCell(F_IN, H)
    h, outs = h0, []
    for t in range(x.shape[1]):
        h_step = torch.func.functional_call(cell, params, (x[:, t], h))
        valid = mask[:, t, None]
        h = torch.where(valid, h_step, h)
        outs.append(torch.where(valid, h_step, torch.zeros_like(h_step)))
    return torch.cat([torch.stack(outs, 1).reshape(-1), h.reshape(-1)])


def test_gru_arbitrary_mask_vs_torch_and_finite_differences(rng, torch):
    params = init_gru_cell(rng, F_IN, H)
    x, h0 = rng.normal(size=(B, T, F_IN)), rng.normal(size=(B, H))
    mask = np.array([[True, False, True, True], [False, True, True, False], [False, False, False, False]])
    outputs, h_last, cache = gru_forward(x, mask, h0, params)
    doutputs, dh_last = rng.normal(size=outputs.shape), rng.normal(size=h_last.shape)
    dout = flat(doutputs, dh_last)
    t_out, t_grads = torch_grads(lambda x, mask, h0, **p: torch_gru_loop(torch, x, mask, h0, p),
                                 {"x": x, "mask": mask, "h0": h0, **params}, dout, torch=torch)
    assert_close(flat(outputs, h_last), t_out, name="outputs || h_last")
    assert np.array_equal(h_last[2], h0[2])             # no valid step: the state is h0 unchanged
    dx, dh0, grads = gru_backward(doutputs, dh_last, cache)
    assert_close(dx, t_grads["x"], name="dx")
    assert_close(dh0, t_grads["h0"], name="dh0")
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)

    def run(x=x, h0=h0, **p):
        out, h, _ = gru_forward(x, mask, h0, {**params, **p})
        return flat(out, h)
    assert rel_error(dx, numerical_grad(lambda v: run(x=v), x, dout, h=FD_STEP)) < 1e-7
    assert rel_error(dh0, numerical_grad(lambda v: run(h0=v), h0, dout, h=FD_STEP)) < 1e-7
    for k in params:
        assert rel_error(grads[k], numerical_grad(lambda v: run(**{k: v}), params[k], dout, h=FD_STEP)) < 1e-7, k


def test_gru_readonly_and_masked_inputs_ignored(rng):
    params = init_gru_cell(rng, F_IN, H)
    x, h0 = rng.normal(size=(B, T, F_IN)), rng.normal(size=(B, H))
    mask = prefix_mask(LENGTHS)
    doutputs, dh_last = rng.normal(size=(B, T, H)), rng.normal(size=(B, H))
    x_nan = np.where(mask[..., None], x, np.nan)        # padding holds NaN: must be ignored
    ro = readonly(x_nan, mask, h0, doutputs, dh_last)
    outputs, h_last, cache = gru_forward(ro[0], ro[1], ro[2], {k: readonly(v) for k, v in params.items()})
    dx, dh0, grads = gru_backward(ro[3], ro[4], cache)
    ref_out, ref_h, ref_cache = gru_forward(np.where(mask[..., None], x, 0.0), mask, h0, params)
    assert np.array_equal(outputs, ref_out) and np.array_equal(h_last, ref_h)
    ref_dx, ref_dh0, ref_grads = gru_backward(doutputs, dh_last, ref_cache)
    assert np.array_equal(dx, ref_dx) and np.array_equal(dh0, ref_dh0)
    assert all(np.array_equal(grads[k], ref_grads[k]) for k in params)
    assert np.all(np.isfinite(dx)) and np.isnan(ro[0]).sum() == np.sum(~mask) * F_IN


def test_gru_nan_at_a_valid_step_propagates_to_its_row_only(rng):
    params = init_gru_cell(rng, F_IN, H)
    x = rng.normal(size=(B, T, F_IN))
    x[1, 1, 0] = np.nan
    outputs, h_last, _ = gru_forward(x, prefix_mask(LENGTHS), np.zeros((B, H)), params)
    assert np.all(np.isfinite(outputs[[0, 2]])) and np.all(np.isfinite(outputs[1, 0]))
    assert np.all(np.isnan(outputs[1, 1])) and np.all(np.isnan(h_last[1]))


def test_gru_bad_mask_raises_value_error(rng):
    params = init_gru_cell(rng, F_IN, H)
    with pytest.raises(ValueError, match=r"mask must be a bool array of shape \(3, 4\)"):
        gru_forward(np.zeros((B, T, F_IN)), np.ones((B, T)), np.zeros((B, H)), params)
    with pytest.raises(ValueError, match=r"h0 must be \(B, H\)"):
        gru_forward(np.zeros((B, T, F_IN)), prefix_mask(LENGTHS), np.zeros((B, H + 1)), params)


# --------------------------------------------------------------------------------------------- BiGRU

def torch_bigru_packed(torch, x, lengths, params):
    gru = torch.nn.GRU(F_IN, H, batch_first=True, bidirectional=True)
    packed = torch.nn.utils.rnn.pack_padded_sequence(x, torch.tensor(lengths), batch_first=True,
                                                     enforce_sorted=False)
    out, h_n = torch.func.functional_call(gru, params, (packed,))
    out, _ = torch.nn.utils.rnn.pad_packed_sequence(out, batch_first=True, total_length=T)
    return torch.cat([out.reshape(-1), torch.cat([h_n[0], h_n[1]], dim=1).reshape(-1)])


def test_bigru_equals_torch_bidirectional_packed(rng, torch):
    params = init_bigru(rng, F_IN, H)
    assert set(params) == set(torch.nn.GRU(F_IN, H, batch_first=True, bidirectional=True).state_dict())
    x, mask = rng.normal(size=(B, T, F_IN)), prefix_mask(LENGTHS)
    outputs, h_last, cache = bigru_forward(x, mask, params)
    doutputs, dh_last = rng.normal(size=outputs.shape), rng.normal(size=h_last.shape)
    t_out, t_grads = torch_grads(lambda x, **p: torch_bigru_packed(torch, x, LENGTHS, p),
                                 {"x": x, **params}, flat(doutputs, dh_last), torch=torch)
    assert_close(flat(outputs, h_last), t_out, name="outputs || h_last")
    assert outputs.shape == (B, T, 2 * H) and np.all(outputs[~mask] == 0.0)
    assert_close(h_last[:, H:], outputs[:, 0, H:], name="reverse final state = reverse output at step 0")
    dx, grads = bigru_backward(doutputs, dh_last, cache)
    assert_close(dx, t_grads["x"], name="dx")
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)


def test_bigru_finite_differences_and_readonly(rng):
    params = init_bigru(rng, F_IN, H)
    x, mask = rng.normal(size=(B, T, F_IN)), prefix_mask(LENGTHS)
    doutputs, dh_last = rng.normal(size=(B, T, 2 * H)), rng.normal(size=(B, 2 * H))
    dout = flat(doutputs, dh_last)
    ro = readonly(x, mask, doutputs, dh_last)
    _, _, cache = bigru_forward(ro[0], ro[1], {k: readonly(v) for k, v in params.items()})
    dx, grads = bigru_backward(ro[2], ro[3], cache)
    assert np.array_equal(ro[0], x) and np.array_equal(ro[2], doutputs)

    def run(x=x, **p):
        out, h, _ = bigru_forward(x, mask, {**params, **p})
        return flat(out, h)
    assert rel_error(dx, numerical_grad(lambda v: run(x=v), x, dout, h=FD_STEP)) < 1e-7
    for k in params:
        assert rel_error(grads[k], numerical_grad(lambda v: run(**{k: v}), params[k], dout, h=FD_STEP)) < 1e-7, k


def test_bigru_empty_row_gives_zeros_and_leaves_others_unchanged(rng):
    params = init_bigru(rng, F_IN, H)
    x = rng.normal(size=(B, T, F_IN))
    lengths = np.array([4, 0, 3])
    outputs, h_last, _ = bigru_forward(x, prefix_mask(lengths), params)
    assert np.all(outputs[1] == 0.0) and np.all(h_last[1] == 0.0)
    alone, h_alone, _ = bigru_forward(x[[0]], prefix_mask(lengths[[0]]), params)
    assert_close(outputs[0], alone[0], name="row 0 alone")    # equal up to BLAS summation order
    assert_close(h_last[0], h_alone[0], name="row 0 alone")


def test_bigru_bad_keys_raise_value_error(rng):
    params = init_bigru(rng, F_IN, H)
    params["weight_ih_l1"] = params.pop("weight_ih_l0")
    with pytest.raises(ValueError, match=r"missing \['weight_ih_l0'\], unexpected \['weight_ih_l1'\]"):
        bigru_forward(np.zeros((B, T, F_IN)), prefix_mask(LENGTHS), params)


def every_row_gru(x, mask, h0, params):
    """Reference: each step's gates on every row, then ``np.where`` keeps the valid rows' new state
    (the form before the live-rows shortcut). Returns (outputs (B, T, H), h_last)."""
    from goirl_ref.nn.rnn import _input_bias, _recurrent_step
    w_ih, w_hh, b_ih, b_hh = (params[k] for k in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"))
    hidden = w_hh.shape[1]
    xt = np.where(mask.T[..., None], x.transpose(1, 0, 2), 0.0)
    gi = (xt.reshape(-1, x.shape[2]) @ w_ih.T + _input_bias(b_ih, b_hh)).reshape(x.shape[1], x.shape[0], -1)
    h, outputs = h0, []
    for t in range(x.shape[1]):
        h_step = _recurrent_step(gi[t], h, w_hh, b_hh[2 * hidden:])[0]
        outputs.append(np.where(mask[:, t, None], h_step, 0.0))
        h = np.where(mask[:, t, None], h_step, h)
    return np.stack(outputs, axis=1), h


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_gates_on_live_rows_only_give_the_bits_of_every_row(rng, dtype):
    # gru_forward runs the gates of a partly masked step on the rows that take it (the product
    # h W_hh^T stays on every row): the same bits as computing every row and selecting, at B = 150
    # rows with random lengths, a random mask and empty rows.
    b_, t_, f_, h_ = 150, 7, 5, 16
    params = {k: v.astype(dtype) for k, v in init_gru_cell(rng, f_, h_).items()}
    x, h0 = rng.normal(size=(b_, t_, f_)).astype(dtype), rng.normal(size=(b_, h_)).astype(dtype)
    for mask in (prefix_mask(rng.integers(0, t_ + 1, size=b_), t_), rng.random((b_, t_)) < 0.5):
        out, h_last, _ = gru_forward(x, mask, h0, params)
        ref_out, ref_h = every_row_gru(x, mask, h0, params)
        assert out.dtype == dtype and np.array_equal(out, ref_out) and np.array_equal(h_last, ref_h)
