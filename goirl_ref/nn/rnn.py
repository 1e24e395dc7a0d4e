"""GRU cell, masked GRU over a sequence, and the bidirectional GRU of the plan encoder (Sec. 3.5).

The decoder runs a GRU cell ``G`` recurrently, Eq. (7) ``h_{i+1} = G(Att(E(tau), h_i), h_i)``, and the
plan encoder aggregates the state embeddings ``e(s_i)`` of a plan with a BiGRU into ``E(tau)``. All
equations, the gate order (r, z, n), the weight shapes and the parameter names are those of
``torch.nn.GRUCell`` / ``torch.nn.GRU``, so a ``state_dict`` copies over unchanged:

    r  = sigma(W_ir x + b_ir + W_hr h + b_hr)
    z  = sigma(W_iz x + b_iz + W_hz h + b_hz)
    n  = tanh(W_in x + b_in + r * (W_hn h + b_hn))
    h' = (1 - z) * n + z * h

with ``weight_ih = [W_ir; W_iz; W_in]`` (3H, F_in), ``weight_hh = [W_hr; W_hz; W_hn]`` (3H, H) and the
biases split the same way. The sequence ops loop over time steps only (never over batch rows).
"""
from typing import NamedTuple

import numpy as np
from scipy.special import expit

from .activations import tanh
from .params import DTYPE

GRU_KEYS = ("weight_ih", "weight_hh", "bias_ih", "bias_hh")


def _sigmoid(a, out=None):
    """Logistic function without overflow warnings for large |a|: float64 ``scipy.special.expit`` (one
    C pass), float32 ``1 / (1 + exp(-a))`` with numpy's ``exp`` (faster than expit in float32; ``exp``
    reaching inf gives exactly 0). ``out`` may be ``a`` itself."""
    if a.dtype == np.float32:
        with np.errstate(over="ignore"):
            y = np.negative(a, out=out)
            np.exp(y, out=y)
        y += 1.0
        return np.reciprocal(y, out=y)
    return expit(a, out=out)


def _check_gru_params(params, f_in, op):
    """Keys exactly GRU_KEYS, shapes (3H, F_in), (3H, H), (3H,), (3H,); returns H."""
    missing = [k for k in GRU_KEYS if k not in params]
    extra = [k for k in params if k not in GRU_KEYS]
    if missing or extra:
        raise ValueError(f"{op}: params must have keys {list(GRU_KEYS)}; missing {missing}, unexpected {extra}")
    hidden = np.shape(params["weight_hh"])[-1] if np.ndim(params["weight_hh"]) == 2 else -1
    expected = {"weight_ih": (3 * hidden, f_in), "weight_hh": (3 * hidden, hidden),
                "bias_ih": (3 * hidden,), "bias_hh": (3 * hidden,)}
    for k, shape in expected.items():
        if hidden < 1 or np.shape(params[k]) != shape:
            raise ValueError(f"{op}: params['{k}'] has shape {np.shape(params[k])}, expected {shape} "
                             f"(3 * hidden, ...) with hidden = weight_hh.shape[1] and F_in = {f_in}")
    return hidden


# ---------------------------------------------------------------------------------------------------
# one GRU cell
# ---------------------------------------------------------------------------------------------------

class GRUCellCache(NamedTuple):
    x: np.ndarray          # (B, F_in)
    h: np.ndarray          # (B, H)
    weight_ih: np.ndarray  # (3H, F_in)
    weight_hh: np.ndarray  # (3H, H)
    r: np.ndarray          # (B, H) reset gate
    z: np.ndarray          # (B, H) update gate
    n: np.ndarray          # (B, H) candidate state
    hn: np.ndarray         # (B, H) W_hn h + b_hn, the part the reset gate multiplies


def gru_cell_forward(x, h, params):
    """Eq. (7)'s ``G``: ``h' = (1 - z) * n + z * h`` with the torch.nn.GRUCell gates (module docstring).

    Backward (``a_r, a_z`` the gate pre-activations, ``a_n`` the argument of tanh, ``hn = W_hn h + b_hn``):
        dn = dh' (1 - z),   dz = dh' (h - n),   dh_direct = dh' z
        da_n = dn (1 - n^2),   da_z = dz z (1 - z),   da_r = (da_n hn) r (1 - r)
        d(x W_ih^T + b_ih) = [da_r, da_z, da_n]          -> dW_ih, db_ih, dx
        d(h W_hh^T + b_hh) = [da_r, da_z, da_n * r]      -> dW_hh, db_hh, dh = ... W_hh + dh_direct

    Inputs: x (B, F_in), h (B, H), params {"weight_ih": (3H, F_in), "weight_hh": (3H, H),
            "bias_ih": (3H,), "bias_hh": (3H,)} (torch.nn.GRUCell state_dict).
    Returns: h_new (B, H), cache. NaN/inf in any input propagate into h_new.
    """
    x = np.asarray(x)
    x = x if x.dtype in (np.float32, np.float64) else x.astype(DTYPE)
    h = np.asarray(h, dtype=x.dtype)
    if x.ndim != 2 or h.ndim != 2 or x.shape[0] != h.shape[0]:
        raise ValueError(f"gru_cell_forward: x must be (B, F_in) and h (B, H), got {x.shape} and {h.shape}")
    hidden = _check_gru_params(params, x.shape[1], "gru_cell_forward")
    if h.shape[1] != hidden:
        raise ValueError(f"gru_cell_forward: h has {h.shape[1]} features, params have hidden = {hidden}")
    w_ih, w_hh, b_ih, b_hh = (np.asarray(params[k], dtype=x.dtype) for k in GRU_KEYS)
    gi = x @ w_ih.T + _input_bias(b_ih, b_hh)            # B, 3H   input part of the gates
    h_new, (r, z, n, hn) = _recurrent_step(gi, h, w_hh, b_hh[2 * hidden:])
    return h_new, GRUCellCache(x, h, w_ih, w_hh, r, z, n, hn)


def _input_bias(b_ih, b_hh):
    """The bias folded into the input half of the gates: ``b_ih + [b_hr, b_hz, 0]`` (3H,). ``b_hn``
    stays on the hidden side, inside ``r * (W_hn h + b_hn)``."""
    H = b_hh.shape[0] // 3
    return b_ih + np.concatenate([b_hh[:2 * H], np.zeros(H, dtype=b_hh.dtype)])


def _recurrent_step(gi, h, w_hh, b_hn, out=None, h_new=None, rows=None):
    """The gates from the input part ``gi = x W_ih^T + _input_bias(b_ih, b_hh)`` (B, 3H) and the state
    h (B, H); ``b_hn = b_hh[2H:]``.

    ``out``: four arrays to write (r, z, n, hn) into (the sequence op's per-step storage), or None;
    ``h_new``: an array for the new state, or None. ``h' = n + z (h - n)``, the same number as
    ``(1 - z) n + z h`` in three passes instead of four (torch's CPU cell writes it so too).

    ``rows``: None (every row) or the indices of the rows that take this step (a masked sequence: the
    rows still running, like ``pack_padded_sequence``'s batch at step t). Then ``gi`` holds those rows
    only, the gates and ``h'`` are computed for them alone (``out`` / ``h_new`` shaped (len(rows), H)),
    and only the product ``h W_hh^T`` runs on every row: a GEMM on fewer rows can differ from the
    full one in the last bit, and with the full product the result is the same number, bit for bit, as
    computing every row and selecting."""
    H = h.shape[1]
    gh = h @ w_hh.T                                      # B, 3H   hidden part of the gates
    if rows is not None:
        gh, h = gh[rows], h[rows]
    r, z, n, hn = out if out is not None else tuple(np.empty_like(h) for _ in range(4))
    _sigmoid(np.add(gi[:, :H], gh[:, :H], out=r), out=r)
    _sigmoid(np.add(gi[:, H:2 * H], gh[:, H:2 * H], out=z), out=z)
    np.add(gh[:, 2 * H:], b_hn, out=hn)
    tanh(np.add(gi[:, 2 * H:], np.multiply(r, hn, out=n), out=n), out=n)        # activations.tanh
    h_new = np.subtract(h, n, out=h_new)
    h_new *= z
    h_new += n
    return h_new, (r, z, n, hn)


def _gate_grads(dh_new, h, r, z, n, hn):
    """Cell backward without the products: (dgi (B, 3H), dgh (B, 3H)), see ``gru_cell_forward``."""
    dn = dh_new * (1.0 - z)
    dz = dh_new * (h - n)
    da_n = dn * (1.0 - n * n)
    da_z = dz * z * (1.0 - z)
    da_r = da_n * hn * r * (1.0 - r)
    return np.concatenate([da_r, da_z, da_n], axis=1), np.concatenate([da_r, da_z, da_n * r], axis=1)


def gru_cell_backward(dh_new, cache):
    """dh_new (B, H) -> (dx (B, F_in), dh (B, H), grads {weight_ih, weight_hh, bias_ih, bias_hh})."""
    c = cache
    dh_new = np.asarray(dh_new, dtype=c.h.dtype)
    dgi, dgh = _gate_grads(dh_new, c.h, c.r, c.z, c.n, c.hn)      # B, 3H each
    grads = {"weight_ih": dgi.T @ c.x, "weight_hh": dgh.T @ c.h,
             "bias_ih": dgi.sum(axis=0), "bias_hh": dgh.sum(axis=0)}
    dx = dgi @ c.weight_ih
    dh = dgh @ c.weight_hh + dh_new * c.z
    return dx, dh, grads


def init_gru_cell(rng, f_in, hidden):
    """torch's GRUCell init: every weight and bias ~ U(-1/sqrt(H), 1/sqrt(H)). Returns a fresh dict."""
    bound = 1.0 / np.sqrt(hidden)
    shapes = {"weight_ih": (3 * hidden, f_in), "weight_hh": (3 * hidden, hidden),
              "bias_ih": (3 * hidden,), "bias_hh": (3 * hidden,)}
    return {k: rng.uniform(-bound, bound, size=s).astype(DTYPE) for k, s in shapes.items()}


# ---------------------------------------------------------------------------------------------------
# masked GRU over a sequence
# ---------------------------------------------------------------------------------------------------

class GRUCache(NamedTuple):
    x: np.ndarray          # (T, B, F_in) input, time first, with the masked steps zeroed
    h_prev: np.ndarray     # (T, B, H) state entering each step
    gates: tuple           # (r, z, n, hn), each (T, B, H)
    weight_ih: np.ndarray  # (3H, F_in)
    weight_hh: np.ndarray  # (3H, H)
    mask: np.ndarray       # (B, T) bool
    x_shape: tuple         # (B, T, F_in)


def _check_sequence(x, mask, op):
    x = np.asarray(x)
    x = x if x.dtype in (np.float32, np.float64) else x.astype(DTYPE)
    if x.ndim != 3 or x.shape[1] == 0:
        raise ValueError(f"{op}: x must be (B, T, F_in) with T >= 1, got shape {x.shape}")
    mask = np.asarray(mask)
    if mask.shape != x.shape[:2] or mask.dtype != np.bool_:
        raise ValueError(f"{op}: mask must be a bool array of shape {x.shape[:2]} (B, T), "
                         f"got {mask.dtype} {mask.shape}")
    return x, mask


def gru_forward(x, mask, h0, params):
    """Run ``h_t = G(x_t, h_{t-1})`` for t = 0..T-1 where ``mask[:, t]``; elsewhere ``h_t = h_{t-1}``.

    ``outputs[:, t] = h_t`` at valid steps and 0 at masked ones; ``h_last = h_{T-1}``, i.e. the state
    after the last valid step. With a prefix mask (valid steps first) this is ``torch.nn.GRU`` on a
    ``pack_padded_sequence``. Values of ``x`` at masked steps are ignored (they may even be NaN).
    The input half of every gate, ``x_t W_ih^T + b_ih``, does not depend on the state: it is one
    (B T, F_in) x (F_in, 3H) product before the time loop (as cuDNN does); the loop runs only
    ``h W_hh^T`` and the gates, and at a step where some rows are masked the gates run on the rows that
    take the step alone (with the plans' lengths from 1 to the horizon, about half the work).

    Backward (through time): ``g_t`` = gradient reaching ``h_t`` = ``dh_last`` at t = T-1, then
        valid step:  (dgi_t, dgh_t) = gate gradients of g_t + doutputs_t,  g_{t-1} = dgh_t W_hh + g z_t
        masked step: dgi_t = dgh_t = 0, g_{t-1} = g_t
    and, after the loop, one product each: ``dx = dgi W_ih``, ``dW_ih = sum_{b,t} dgi^T x``,
    ``dW_hh = sum_{b,t} dgh^T h_{t-1}``, ``db_ih = sum dgi``, ``db_hh = sum dgh`` (weights shared over time).

    Inputs: x (B, T, F_in), mask (B, T) bool (True = valid), h0 (B, H), params as gru_cell_forward.
    Returns: outputs (B, T, H), h_last (B, H), cache.
    """
    x, mask = _check_sequence(x, mask, "gru_forward")
    hidden = _check_gru_params(params, x.shape[2], "gru_forward")
    h = np.asarray(h0, dtype=x.dtype)
    if h.shape != (x.shape[0], hidden):
        raise ValueError(f"gru_forward: h0 must be (B, H) = {(x.shape[0], hidden)}, got {h.shape}")
    w_ih, w_hh, b_ih, b_hh = (np.asarray(params[k], dtype=x.dtype) for k in GRU_KEYS)
    x_shape = x.shape
    x = np.where(mask.T[..., None], x.transpose(1, 0, 2), 0.0).astype(x.dtype, copy=False)   # T, B, F_in
    n_steps = x_shape[1]                                                # (padded input never enters)
    gi = (x.reshape(-1, x_shape[2]) @ w_ih.T + _input_bias(b_ih, b_hh)).reshape(n_steps, x_shape[0], -1)  # one GEMM
    b_hn = b_hh[2 * hidden:]
    outputs = np.zeros((n_steps,) + h.shape, dtype=x.dtype)             # T, B, H
    h_prev, gates = np.empty_like(outputs), [np.empty_like(outputs) for _ in range(4)]   # gates: valid rows
    all_valid = mask.all(axis=0)                                        # T: no row masked at step t
    for t in range(n_steps):
        h_prev[t] = h
        if all_valid[t]:                                                # the common case: no select
            h = _recurrent_step(gi[t], h, w_hh, b_hn, out=tuple(g[t] for g in gates), h_new=outputs[t])[0]
            continue
        rows = np.flatnonzero(mask[:, t])                               # the rows that take step t
        if rows.size:                                                   # the others keep h, output 0
            h_rows, gates_rows = _recurrent_step(gi[t, rows], h, w_hh, b_hn, rows=rows)
            h = h.copy()                                                # h_prev[t] keeps the old state
            h[rows] = h_rows
            outputs[t, rows] = h_rows
            for g, g_rows in zip(gates, gates_rows):                    # masked rows: never read
                g[t, rows] = g_rows
    cache = GRUCache(x, h_prev, tuple(gates), w_ih, w_hh, mask, x_shape)
    return outputs.transpose(1, 0, 2), h.copy(), cache                 # h may be a view of outputs


def gru_backward(doutputs, dh_last, cache):
    """doutputs (B, T, H), dh_last (B, H) -> (dx (B, T, F_in), dh0 (B, H), grads)."""
    c = cache
    dtype = c.x.dtype
    doutputs = np.asarray(doutputs, dtype=dtype)
    dh = np.asarray(dh_last, dtype=dtype)                               # gradient reaching h_t
    n_steps, three_h = c.x_shape[1], c.weight_hh.shape[0]
    dgi = np.zeros((n_steps, c.x_shape[0], three_h), dtype=dtype)       # T, B, 3H
    dgh = np.zeros_like(dgi)
    r, z, n, hn = c.gates
    all_valid = c.mask.all(axis=0)
    for t in reversed(range(n_steps)):
        if all_valid[t]:
            d_step = dh + doutputs[:, t]
            dgi[t], dgh[t] = _gate_grads(d_step, c.h_prev[t], r[t], z[t], n[t], hn[t])
            dh = dgh[t] @ c.weight_hh + d_step * z[t]
            continue
        rows = np.flatnonzero(c.mask[:, t])                             # masked rows: dgi = dgh = 0,
        if rows.size == 0:                                              # h_t = h_{t-1}, dh passes on
            continue
        d_step = dh[rows] + doutputs[rows, t]
        dgi[t, rows], dgh[t, rows] = _gate_grads(d_step, c.h_prev[t, rows], r[t, rows], z[t, rows], n[t, rows],
                                                 hn[t, rows])
        dh_prev = dgh[t] @ c.weight_hh                                  # on every row, as in the forward
        dh = dh.copy()
        dh[rows] = dh_prev[rows] + d_step * z[t, rows]
    rows_i, rows_h = dgi.reshape(-1, three_h), dgh.reshape(-1, three_h)   # (T B, 3H), time-major
    dx = (rows_i @ c.weight_ih).reshape(n_steps, c.x_shape[0], -1).transpose(1, 0, 2)   # 0 at masked steps
    grads = {"weight_ih": rows_i.T @ c.x.reshape(-1, c.x_shape[2]),
             "weight_hh": rows_h.T @ c.h_prev.reshape(-1, c.weight_hh.shape[1]),
             "bias_ih": rows_i.sum(axis=0), "bias_hh": rows_h.sum(axis=0)}
    return dx, dh, grads


# ---------------------------------------------------------------------------------------------------
# bidirectional GRU (torch.nn.GRU(bidirectional=True, batch_first=True, num_layers=1))
# ---------------------------------------------------------------------------------------------------

def _direction_keys(suffix):
    return {k: f"{k}_l0{suffix}" for k in GRU_KEYS}


BIGRU_KEYS = tuple(v for s in ("", "_reverse") for v in _direction_keys(s).values())


class BiGRUCache(NamedTuple):
    forward: GRUCache
    backward: GRUCache     # run on the time-reversed sequence
    hidden: int


def bigru_forward(x, mask, params):
    """Plan encoder BiGRU (Sec. 3.5): a forward GRU over t = 0..T-1 and a reverse GRU over
    t = T-1..0, both from h0 = 0, concatenated: ``outputs_t = [h_t^fwd || h_t^bwd]``.

    With a prefix mask (valid steps first) this equals ``torch.nn.GRU(bidirectional=True,
    batch_first=True)`` on ``pack_padded_sequence(x, lengths)``: the reverse direction starts at each
    row's last valid step, outputs at padded steps are 0. A row with no valid step gives zeros
    (torch rejects length 0). Backward: the two directions' ``gru_backward`` (the reverse one on
    time-reversed gradients), ``dx`` summed.

    Inputs: x (B, T, F_in), mask (B, T) bool, params with torch's keys weight_ih_l0, weight_hh_l0,
            bias_ih_l0, bias_hh_l0 and the same + "_reverse".
    Returns: outputs (B, T, 2H), h_last (B, 2H) = [forward final || reverse final (after step 0)], cache.
    """
    x, mask = _check_sequence(x, mask, "bigru_forward")
    missing = [k for k in BIGRU_KEYS if k not in params]
    extra = [k for k in params if k not in BIGRU_KEYS]
    if missing or extra:
        raise ValueError(f"bigru_forward: params must have keys {list(BIGRU_KEYS)}; "
                         f"missing {missing}, unexpected {extra}")
    p_fwd = {k: params[v] for k, v in _direction_keys("").items()}
    p_bwd = {k: params[v] for k, v in _direction_keys("_reverse").items()}
    hidden = _check_gru_params(p_fwd, x.shape[2], "bigru_forward (forward direction)")
    h0 = np.zeros((x.shape[0], hidden), dtype=x.dtype)
    out_fwd, h_fwd, cache_fwd = gru_forward(x, mask, h0, p_fwd)
    out_bwd, h_bwd, cache_bwd = gru_forward(x[:, ::-1], mask[:, ::-1], h0, p_bwd)
    outputs = np.concatenate([out_fwd, out_bwd[:, ::-1]], axis=2)       # B, T, 2H
    h_last = np.concatenate([h_fwd, h_bwd], axis=1)                     # B, 2H
    return outputs, h_last, BiGRUCache(cache_fwd, cache_bwd, hidden)


def bigru_backward(doutputs, dh_last, cache):
    """doutputs (B, T, 2H), dh_last (B, 2H) -> (dx (B, T, F_in), grads with the 8 torch keys)."""
    dtype = cache.forward.x.dtype
    doutputs = np.asarray(doutputs, dtype=dtype)
    dh_last = np.asarray(dh_last, dtype=dtype)
    H = cache.hidden
    dx_fwd, _, g_fwd = gru_backward(doutputs[..., :H], dh_last[:, :H], cache.forward)
    dx_bwd, _, g_bwd = gru_backward(doutputs[:, ::-1, H:], dh_last[:, H:], cache.backward)
    grads = {v: g_fwd[k] for k, v in _direction_keys("").items()}
    grads.update({v: g_bwd[k] for k, v in _direction_keys("_reverse").items()})
    return dx_fwd + dx_bwd[:, ::-1], grads


def init_bigru(rng, f_in, hidden):
    """torch's nn.GRU init for both directions: every tensor ~ U(-1/sqrt(H), 1/sqrt(H))."""
    params = {}
    for suffix in ("", "_reverse"):
        cell = init_gru_cell(rng, f_in, hidden)
        params.update({v: cell[k] for k, v in _direction_keys(suffix).items()})
    return params
