"""Fully connected layer ``y = x W^T + b`` (torch.nn.Linear), the building block of every MLP in the model
(state embeddings ``f_j`` of Sec. 3.5, the encoders' MLPs of App. A.1, the refinement heads).

NaN / inf are not checked: a NaN in one row of ``x`` makes that output row NaN (and only that row);
model-level code calls ``params.check_finite``.
"""
from typing import NamedTuple

import numpy as np

from .dtypes import DTYPE, as_float
from .params import check_keys


class LinearCache(NamedTuple):
    x: np.ndarray          # (..., F_in)
    weight: np.ndarray     # (F_out, F_in)
    has_bias: bool


def linear_forward(x, params):
    """``y = x W^T + b`` over the last axis of ``x`` (torch.nn.functional.linear).

    Backward: ``dx = dy W``, ``dW = sum_rows dy^T x``, ``db = sum_rows dy`` (rows = every leading index).

    Inputs:  x (..., F_in); params {"weight": (F_out, F_in), ["bias": (F_out,)]} (no "bias": no offset)
    Returns: (y (..., F_out), LinearCache)
    """
    check_keys("linear_forward", params, ["weight"], ["bias"])
    x = as_float(x)
    weight = np.asarray(params["weight"], dtype=x.dtype)
    if weight.ndim != 2:
        raise ValueError(f"linear_forward: weight must be (F_out, F_in), got shape {weight.shape}")
    f_out, f_in = weight.shape
    if x.ndim < 1 or x.shape[-1] != f_in:
        raise ValueError(f"linear_forward: x of shape {x.shape} must end in F_in = {f_in} (weight {weight.shape})")
    out = (x.reshape(-1, f_in) @ weight.T).reshape(x.shape[:-1] + (f_out,))   # ..., F_out: one 2-D GEMM
    has_bias = "bias" in params
    if has_bias:
        bias = np.asarray(params["bias"], dtype=x.dtype)
        if bias.shape != (f_out,):
            raise ValueError(f"linear_forward: bias must have shape ({f_out},), got {bias.shape}")
        out = out + bias
    return out, LinearCache(x, weight, has_bias)


def linear_backward(dout, cache):
    """Returns ``(dx (..., F_in), {"weight": (F_out, F_in), ["bias": (F_out,)]})``; dout (..., F_out)."""
    x, weight = cache.x, cache.weight
    dout = as_float(dout)
    dout_rows = dout.reshape(-1, weight.shape[0])             # rows, F_out
    dx = (dout_rows @ weight).reshape(dout.shape[:-1] + (weight.shape[1],))   # ..., F_in
    grads = {"weight": dout_rows.T @ x.reshape(-1, weight.shape[1])}
    if cache.has_bias:
        grads["bias"] = dout_rows.sum(axis=0)
    return dx, grads


def init_linear(rng, f_in, f_out, bias=True):
    """torch.nn.Linear's default initialisation: ``W, b ~ U(-1/sqrt(f_in), 1/sqrt(f_in))``.

    (torch: ``kaiming_uniform_(W, a=sqrt(5))`` gives the bound ``gain * sqrt(3 / f_in)`` with
    ``gain = sqrt(2 / (1 + 5))``, i.e. ``1 / sqrt(f_in)``; the bias uses the same bound.)

    Inputs:  rng np.random.Generator; f_in, f_out ints; bias bool (False: no "bias" key)
    Returns: {"weight": (f_out, f_in), ["bias": (f_out,)]}, fresh float64 arrays
    """
    if int(f_in) < 1 or int(f_out) < 1:
        raise ValueError(f"init_linear: f_in and f_out must be positive, got {f_in}, {f_out}")
    bound = 1.0 / np.sqrt(f_in)
    params = {"weight": rng.uniform(-bound, bound, size=(int(f_out), int(f_in)))}
    if bias:
        params["bias"] = rng.uniform(-bound, bound, size=int(f_out))
    return params
