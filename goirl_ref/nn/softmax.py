"""Masked softmax, log-softmax and logsumexp along one axis (forward / backward pairs).

Where the project uses them: ``V(s) = log sum_a exp Q(s, a)`` in soft value iteration (Alg. 1, line 4)
with ``Q = -inf`` for moves that leave the grid; the attention weights ``alpha`` over the valid plan
steps (Sec. 3.5, soft attention); the classification head ``P_cls = softmax(logits)`` (Sec. 3.5).

Every op shifts by the slice maximum before exponentiating, so nothing overflows.

Masks and -inf. ``mask`` is a bool array broadcastable to ``x`` with True = keep. An entry takes part
when it is kept by the mask *and* is not ``-inf``; a ``-inf`` entry therefore behaves exactly like a
masked one (its probability is exactly 0 and it receives exactly 0 gradient). A slice in which no entry
takes part ("all-masked") gives

* ``softmax``: all zeros (not NaN), zero gradient;
* ``logsumexp``: ``-inf`` (the log of an empty sum), zero gradient;
* ``log_softmax``: a ValueError (no log-probability exists).

NaN / +inf. A NaN in a kept entry makes the whole slice NaN (softmax, log-softmax, logsumexp), as in
torch; NaN at masked positions is ignored. ``logsumexp`` of a slice holding ``+inf`` is ``+inf`` (as
torch.logsumexp) with a NaN gradient; softmax of such a slice is NaN.
"""
from typing import NamedTuple

import numpy as np

from .dtypes import DTYPE, as_float


def _kept(x, mask, op):
    """Bool array shaped like ``x``: True where the entry takes part (mask True and ``x != -inf``)."""
    keep = x != -np.inf                       # NaN != -inf: NaN entries are kept and propagate
    if mask is None:
        return keep
    mask = np.asarray(mask)
    if mask.dtype != np.bool_:
        raise ValueError(f"{op}: mask must be a bool array (True = keep), got dtype {mask.dtype}")
    try:
        mask = np.broadcast_to(mask, x.shape)
    except ValueError:
        raise ValueError(f"{op}: mask of shape {mask.shape} does not broadcast to x of shape {x.shape}") from None
    return keep & mask


def _check_axis(x, axis, op):
    if not isinstance(axis, (int, np.integer)) or not -x.ndim <= axis < x.ndim:
        raise ValueError(f"{op}: axis must be an int in [-{x.ndim}, {x.ndim}) for x of shape {x.shape}, got {axis!r}")
    return int(axis)


def _shifted_exp(x, keep, axis):
    """``e = exp(x - m)`` on kept entries and exactly 0 elsewhere, with ``m`` the slice maximum.

    Returns ``(e, m)``, ``m`` with keepdims; ``m`` is replaced by 0 where it is +-inf (all-masked
    slices, or a +inf entry), so that ``x - m`` is never ``-inf - -inf``.
    """
    x_kept = np.where(keep, x, -np.inf)
    shift = np.max(x_kept, axis=axis, keepdims=True, initial=-np.inf)
    shift = np.where(np.isinf(shift), 0.0, shift)
    return np.exp(x_kept - shift), shift


# ---------------------------------------------------------------- softmax

class SoftmaxCache(NamedTuple):
    p: np.ndarray        # the probabilities, shaped like x
    axis: int


def softmax_forward(x, axis=-1, mask=None):
    """Masked softmax ``p_i = m_i exp(x_i) / sum_j m_j exp(x_j)`` along ``axis`` (Sec. 3.5 alpha, P_cls).

    Backward (Jacobian ``diag(p) - p p^T``): ``dx = p * (dout - sum_j dout_j p_j)``; masked entries have
    ``p = 0`` and get exactly 0.

    Inputs:  x (...) float; axis int; mask None or bool broadcastable to x (True = keep)
    Returns: (p shaped like x, sums to 1 along axis; all-masked slices are all 0, SoftmaxCache)
    """
    x = as_float(x)
    axis = _check_axis(x, axis, "softmax_forward")
    e, _ = _shifted_exp(x, _kept(x, mask, "softmax_forward"), axis)
    total = np.sum(e, axis=axis, keepdims=True)
    p = e / np.where(total > 0, total, 1.0)       # all-masked slice: 0 / 1 = 0, never 0 / 0
    return p, SoftmaxCache(p, axis)


def softmax_backward(dout, cache):
    """``dx = p * (dout - sum(dout * p, axis))``."""
    p = cache.p
    return p * (dout - np.sum(dout * p, axis=cache.axis, keepdims=True))


# ---------------------------------------------------------------- log-softmax

class LogSoftmaxCache(NamedTuple):
    p: np.ndarray        # softmax probabilities (0 where not kept)
    keep: np.ndarray     # bool, the entries that take part
    axis: int


def log_softmax_forward(x, axis=-1, mask=None):
    """Masked log-softmax ``y_i = x_i - log sum_{j kept} exp(x_j)``; ``y_i = -inf`` where masked.

    Backward: ``dx_i = dout_i - p_i sum_{j kept} dout_j`` for kept entries and 0 for masked ones. A
    masked output is the constant ``-inf``, so its upstream gradient ``dout_j`` is ignored (torch's
    ``log_softmax(x.masked_fill(~mask, -inf))`` would still add it into the sum).

    Inputs:  x (...); axis int; mask None or bool broadcastable to x (True = keep)
    Returns: (y shaped like x, LogSoftmaxCache)
    Raises:  ValueError if a slice along ``axis`` has no kept, non-``-inf`` entry.
    """
    x = as_float(x)
    axis = _check_axis(x, axis, "log_softmax_forward")
    keep = _kept(x, mask, "log_softmax_forward")
    if not np.all(np.any(keep, axis=axis)):
        n_empty = int(np.sum(~np.any(keep, axis=axis)))
        raise ValueError(f"log_softmax_forward: {n_empty} slice(s) along axis {axis} of x {x.shape} have every "
                         "entry masked or -inf; their log-probabilities are undefined")
    e, shift = _shifted_exp(x, keep, axis)
    total = np.sum(e, axis=axis, keepdims=True)
    out = np.where(keep, x - shift - np.log(total), -np.inf)
    return out, LogSoftmaxCache(e / total, keep, axis)


def log_softmax_backward(dout, cache):
    """``dx = dout_kept - p * sum(dout_kept, axis)`` with ``dout_kept`` zero at masked entries."""
    dout_kept = np.where(cache.keep, dout, 0.0)
    return dout_kept - cache.p * np.sum(dout_kept, axis=cache.axis, keepdims=True)


# ---------------------------------------------------------------- logsumexp

class LogsumexpCache(NamedTuple):
    p: np.ndarray        # softmax weights exp(x - logsumexp), 0 where not kept or slice all-masked
    axis: int


def logsumexp_forward(x, axis=-1, mask=None):
    """``y = log sum_{i kept} exp(x_i)`` along ``axis``, computed as ``m + log sum exp(x - m)`` (Alg. 1, line 4).

    Backward: ``dx_i = dout * softmax(x)_i``; a slice with every entry masked or ``-inf`` gives
    ``y = -inf`` and zero gradient (so value iteration's ``V <- -inf`` start never produces NaN).

    Inputs:  x (...); axis int; mask None or bool broadcastable to x (True = keep)
    Returns: (y with ``axis`` removed, LogsumexpCache)
    """
    x = as_float(x)
    axis = _check_axis(x, axis, "logsumexp_forward")
    e, shift = _shifted_exp(x, _kept(x, mask, "logsumexp_forward"), axis)
    total = np.sum(e, axis=axis, keepdims=True)
    with np.errstate(divide="ignore"):            # log(0) = -inf for all-masked slices, by design
        out = np.squeeze(shift + np.log(total), axis=axis)
    p = e / np.where(total > 0, total, 1.0)
    return out, LogsumexpCache(p, axis)


def logsumexp_backward(dout, cache):
    """``dx = expand_dims(dout, axis) * p``; dout shaped like the output (axis removed)."""
    return np.expand_dims(dout, cache.axis) * cache.p
