"""Additive (Bahdanau) soft attention of the trajectory decoder (Sec. 3.5).

The decoder reads the plan features with ``Att(E(tau), h_i)`` inside Eq. (7),
``h_{i+1} = G(Att(E(tau), h_i), h_i)``: the GRU state ``h_i`` is the query, the BiGRU outputs
``E(tau)`` over the plan's states are the keys (and values). The alignment model of Bahdanau et al.
(2015), ``a(s, h) = v^T tanh(W s + U h)``, with a bias and a validity mask:

    score_t = v . tanh(W_q q + W_k k_t + b)
    alpha_t = exp(score_t) / sum_{t' valid} exp(score_t')       (masked softmax over t)
    context = sum_t alpha_t k_t
"""
from typing import NamedTuple

import numpy as np

from .activations import tanh
from .dtypes import DTYPE, as_float

ATTENTION_KEYS = ("w_query", "w_key", "bias", "v")


class AttentionCache(NamedTuple):
    query: np.ndarray   # (B, Hq)
    keys: np.ndarray    # (B, T, Hk), zero at masked steps
    w_query: np.ndarray  # (A, Hq)
    w_key: np.ndarray   # (A, Hk)
    v: np.ndarray       # (A,)
    u: np.ndarray       # (B, T, A) tanh(W_q q + W_k k_t + b) at valid steps, 0 at masked ones
    alpha: np.ndarray   # (B, T) attention weights, 0 at masked steps


def _check(query, keys, mask, params):
    query = as_float(query)
    keys = as_float(keys)
    if query.ndim != 2 or keys.ndim != 3 or keys.shape[0] != query.shape[0]:
        raise ValueError(f"additive_attention_forward: query must be (B, Hq) and keys (B, T, Hk), "
                         f"got {query.shape} and {keys.shape}")
    mask = np.ones(keys.shape[:2], dtype=bool) if mask is None else np.asarray(mask)
    if mask.shape != keys.shape[:2] or mask.dtype != np.bool_:
        raise ValueError(f"additive_attention_forward: mask must be a bool array of shape {keys.shape[:2]} "
                         f"(B, T), got {mask.dtype} {mask.shape}")
    missing = [k for k in ATTENTION_KEYS if k not in params]
    extra = [k for k in params if k not in ATTENTION_KEYS]
    if missing or extra:
        raise ValueError(f"additive_attention_forward: params must have keys {list(ATTENTION_KEYS)}; "
                         f"missing {missing}, unexpected {extra}")
    a = np.shape(params["v"])[0] if np.ndim(params["v"]) == 1 else -1
    expected = {"w_query": (a, query.shape[1]), "w_key": (a, keys.shape[2]), "bias": (a,), "v": (a,)}
    for k, shape in expected.items():
        if a < 1 or np.shape(params[k]) != shape:
            raise ValueError(f"additive_attention_forward: params['{k}'] has shape {np.shape(params[k])}, "
                             f"expected {shape} (A = len(v), Hq = {query.shape[1]}, Hk = {keys.shape[2]})")
    return query, keys, mask, {k: np.asarray(params[k], dtype=query.dtype) for k in ATTENTION_KEYS}


class ProjectedKeys(NamedTuple):
    keys: np.ndarray      # (B, T, Hk) the keys with masked steps zeroed
    key_part: np.ndarray  # (B, T, A) W_k k_t + b
    live: np.ndarray      # flat indices b T + t of the valid steps, or None when every step is valid
    dead: np.ndarray      # flat indices of the masked steps, or None


def project_keys(keys, mask, params):
    """The query-independent half of the scores, ``W_k k_t + b`` (B, T, A), for a decoder that attends
    to the same keys at every step (Eq. 7): compute once, pass as ``projected`` to every
    ``additive_attention_forward`` call. Same numbers as without it (no gradient path changes)."""
    keys = as_float(keys)
    query = np.zeros((keys.shape[0], np.shape(params["w_query"])[1]), dtype=keys.dtype)   # its dtype casts params
    _, keys, mask, p = _check(query, keys, mask, params)
    keys = np.where(mask[..., None], keys, 0.0)                          # B, T, Hk  padding never enters
    key_part = _rows_matmul(keys, p["w_key"].T) + p["bias"]
    flat = mask.ravel()
    live, dead = (None, None) if flat.all() else (np.flatnonzero(flat), np.flatnonzero(~flat))
    return ProjectedKeys(keys, key_part, live, dead)


def _rows_matmul(a, w):
    """(B, T, K) @ (K, N) as one (B T, K) x (K, N) GEMM (numpy's 3-D matmul runs B small ones)."""
    return (a.reshape(-1, a.shape[-1]) @ w).reshape(a.shape[:-1] + (w.shape[1],))


def masked_softmax(score, mask):
    """(B, T) scores -> (B, T) ``alpha = softmax_t`` over the steps where ``mask`` is True, 0 elsewhere (the
    scores there are never read); a row with every step masked gives zeros (never NaN)."""
    shift = np.max(np.where(mask, score, -np.inf), axis=1, keepdims=True)
    shift = np.where(np.isfinite(shift), shift, 0.0)                     # all-masked row: any shift works
    e = np.where(mask, np.exp(np.where(mask, score, 0.0) - shift), 0.0)
    total = e.sum(axis=1, keepdims=True)
    return e / np.where(total > 0, total, 1.0)                           # all-masked row -> zeros


def additive_attention_forward(query, keys, mask, params, projected=None):
    """Sec. 3.5 ``Att(E(tau), h_i)``: ``context = sum_t alpha_t k_t``,
    ``alpha = softmax_t(v . tanh(W_q q + W_k k_t + b))`` over the valid steps.

    Backward (``g = dcontext``, ``u_t = tanh(...)``):
        dalpha_t = g . k_t,   dk_t = alpha_t g  (value path)
        dscore_t = alpha_t (dalpha_t - sum_t' alpha_t' dalpha_t')
        dv = sum_{b,t} dscore_t u_t,   dpre_t = dscore_t v (1 - u_t^2)
        db = sum_{b,t} dpre_t,   dW_q = sum_b (sum_t dpre_t) q^T,   dq = (sum_t dpre_t) W_q
        dW_k = sum_{b,t} dpre_t k_t^T,   dk_t += dpre_t W_k   (key path)

    Masked steps get ``alpha = 0`` exactly, their keys are ignored (they may hold anything, even NaN) and
    receive zero gradient. A row with every step masked gives ``alpha = 0`` and ``context = 0`` (never
    NaN). NaN in the query or in a valid key propagates to that row's context.
    ``alpha`` is returned for inspection; the backward takes the gradient of ``context`` only.

    Inputs: query (B, Hq), keys (B, T, Hk), mask (B, T) bool (True = valid; None = all valid),
            params {"w_query": (A, Hq), "w_key": (A, Hk), "bias": (A,), "v": (A,)};
            projected: ``project_keys(keys, mask, params)`` of these same keys, mask and params, or None.
    Returns: (context (B, Hk), alpha (B, T)), cache.
    """
    query, keys, mask, p = _check(query, keys, mask, params)
    if projected is None:
        projected = project_keys(keys, mask, params)
    elif projected.key_part.shape != keys.shape[:2] + (p["v"].shape[0],) or projected.keys.shape != keys.shape:
        raise ValueError(f"additive_attention_forward: projected keys {projected.keys.shape} / "
                         f"{projected.key_part.shape} do not fit keys {keys.shape}")
    keys = projected.keys
    pre = (query @ p["w_query"].T)[:, None, :] + projected.key_part               # B, T, A
    if projected.live is None:
        u = tanh(pre, out=pre)                                           # float64: one expit pass
    else:                              # tanh at the valid steps only; masked steps get u = 0 (never read:
        u, rows = pre, pre.reshape(-1, pre.shape[-1])                   # their score is masked out)
        rows[projected.live] = tanh(np.take(rows, projected.live, axis=0))
        rows[projected.dead] = 0.0
    alpha = masked_softmax(u @ p["v"], mask)                             # B, T
    context = np.einsum("bt,bth->bh", alpha, keys)
    cache = AttentionCache(query, keys, p["w_query"], p["w_key"], p["v"], u, alpha)
    return (context, alpha), cache


def additive_attention_backward(dcontext, cache):
    """dcontext (B, Hk) -> (dquery (B, Hq), dkeys (B, T, Hk), grads {w_query, w_key, bias, v})."""
    c = cache
    dcontext = as_float(dcontext)
    dalpha = np.einsum("bth,bh->bt", c.keys, dcontext)                   # B, T
    dscore = c.alpha * (dalpha - np.sum(c.alpha * dalpha, axis=1, keepdims=True))
    dpre = dscore[..., None] * c.v * (1.0 - c.u * c.u)                   # B, T, A
    dpre_query = dpre.sum(axis=1)                                        # B, A
    grads = {"w_query": dpre_query.T @ c.query,
             # the same sum as einsum("bta,bth->ah"), as one GEMM (5x faster than einsum here)
             "w_key": dpre.reshape(-1, dpre.shape[-1]).T @ c.keys.reshape(-1, c.keys.shape[-1]),
             "bias": dpre.sum(axis=(0, 1)),
             "v": np.einsum("bt,bta->a", dscore, c.u)}
    dquery = dpre_query @ c.w_query
    dkeys = c.alpha[..., None] * dcontext[:, None, :] + _rows_matmul(dpre, c.w_key)
    return dquery, dkeys, grads


def init_attention(rng, hq, hk, a):
    """torch ``nn.Linear`` default init of the three layers ``Linear(Hq, A, bias=False)``,
    ``Linear(Hk, A)`` (holding ``bias``) and ``Linear(A, 1, bias=False)`` (holding ``v``):
    U(-1/sqrt(fan_in), 1/sqrt(fan_in)), so w_query ~ 1/sqrt(Hq), w_key and bias ~ 1/sqrt(Hk),
    v ~ 1/sqrt(A). Returns a fresh dict."""
    return {"w_query": rng.uniform(-1, 1, size=(a, hq)) / np.sqrt(hq),
            "w_key": rng.uniform(-1, 1, size=(a, hk)) / np.sqrt(hk),
            "bias": rng.uniform(-1, 1, size=a) / np.sqrt(hk),
            "v": rng.uniform(-1, 1, size=a) / np.sqrt(a)}
