"""LayerNorm and GroupNorm as torch.nn.LayerNorm / torch.nn.GroupNorm (biased variance, eps inside the sqrt).

LayerNorm follows every hidden Linear of the MLP blocks and LaneGCN's residual blocks (App. A.1, Sec. 3.5);
GroupNorm follows the convolutions of the agent 1-D CNN and of the strided reward CNN (Sec. 3.3).

Both normalise groups of entries with the same derivation (llm.c ``layernorm.py``): with
``xhat = (x - mu) * rstd``, ``rstd = 1 / sqrt(var + eps)`` over a group of ``M`` entries and
``g = dL/dxhat``,

    dL/dx = rstd * (g - mean(g) - xhat * mean(g * xhat)),

because ``d mu / dx_j = 1/M`` and ``d rstd / dx_j = -rstd^3 (x_j - mu) / M``. The cache keeps ``xhat`` and
``rstd`` (not ``x``), so backward needs no second pass over the statistics.

NaN / inf are not checked: a NaN entry makes its whole normalisation group NaN (its row for LayerNorm,
its (sample, group) for GroupNorm) and nothing else.
"""
from typing import NamedTuple

import numpy as np

from .dtypes import DTYPE, as_float
from .params import check_keys


def _normalize(x, eps):
    """``xhat = (x - mean) / sqrt(var + eps)`` over the last axis; returns (xhat, rstd with keepdims)."""
    mean = x.mean(axis=-1, keepdims=True)
    centred = x - mean
    var = np.mean(centred * centred, axis=-1, keepdims=True)      # biased, as torch
    rstd = 1.0 / np.sqrt(var + eps)
    return centred * rstd, rstd


def _normalize_backward(dxhat, xhat, rstd):
    """``dx = rstd * (g - mean(g) - xhat * mean(g * xhat))`` over the last axis, ``g = dxhat``."""
    return rstd * (dxhat - dxhat.mean(axis=-1, keepdims=True)
                   - xhat * np.mean(dxhat * xhat, axis=-1, keepdims=True))


def _affine_params(op, params, n, dtype=DTYPE):
    check_keys(op, params, ["weight", "bias"])
    weight = np.asarray(params["weight"], dtype=dtype)
    bias = np.asarray(params["bias"], dtype=dtype)
    if weight.shape != (n,) or bias.shape != (n,):
        raise ValueError(f"{op}: weight and bias must have shape ({n},), got {weight.shape} and {bias.shape}")
    return weight, bias


# ---------------------------------------------------------------- LayerNorm

class LayerNormCache(NamedTuple):
    xhat: np.ndarray       # (..., F) normalised input
    rstd: np.ndarray       # (..., 1)  1 / sqrt(var + eps)
    weight: np.ndarray     # (F,)


def layer_norm_forward(x, params, eps=1e-5):
    """``y = (x - mu) / sqrt(sigma^2 + eps) * gamma + beta``, mu and sigma^2 over the last axis
    (torch.nn.LayerNorm(F)).

    Backward: ``dgamma = sum_rows dy * xhat``, ``dbeta = sum_rows dy``,
    ``dx = rstd * (g - mean(g) - xhat mean(g xhat))`` with ``g = dy * gamma`` (module docstring).

    Inputs:  x (..., F); params {"weight": (F,), "bias": (F,)}; eps float
    Returns: (y (..., F), LayerNormCache)
    """
    x = as_float(x)
    if x.ndim < 1:
        raise ValueError("layer_norm_forward: x must have at least one axis (the features)")
    weight, bias = _affine_params("layer_norm_forward", params, x.shape[-1], x.dtype)
    xhat, rstd = _normalize(x, eps)
    return xhat * weight + bias, LayerNormCache(xhat, rstd, weight)


def layer_norm_backward(dout, cache):
    """Returns ``(dx (..., F), {"weight": (F,), "bias": (F,)})``; dout (..., F)."""
    dout = as_float(dout)
    n = cache.weight.shape[0]
    dx = _normalize_backward(dout * cache.weight, cache.xhat, cache.rstd)
    grads = {"weight": (dout * cache.xhat).reshape(-1, n).sum(axis=0),
             "bias": dout.reshape(-1, n).sum(axis=0)}
    return dx, grads


def init_layer_norm(f):
    """torch's LayerNorm init: ``{"weight": ones (f,), "bias": zeros (f,)}``."""
    return {"weight": np.ones(int(f), dtype=DTYPE), "bias": np.zeros(int(f), dtype=DTYPE)}


# ---------------------------------------------------------------- GroupNorm

class GroupNormCache(NamedTuple):
    xhat: np.ndarray       # (B, C, *spatial) normalised input
    rstd: np.ndarray       # (B, G, 1)
    weight: np.ndarray     # (C,)
    num_groups: int


def group_norm_forward(x, params, num_groups, eps=1e-5):
    """torch.nn.GroupNorm(num_groups, C): the C channels are split into G consecutive groups and each
    (sample, group) is normalised over its C/G channels and all spatial positions, then
    ``y = xhat * gamma_c + beta_c`` per channel.

    Backward: as LayerNorm with one row per (sample, group); ``dgamma_c = sum_{b, spatial} dy xhat``,
    ``dbeta_c = sum_{b, spatial} dy``.

    Inputs:  x (B, C, *spatial) (e.g. (B, C) or (B, C, T) or (B, C, H, W)); params {"weight": (C,),
             "bias": (C,)}; num_groups int dividing C; eps float
    Returns: (y shaped like x, GroupNormCache)
    """
    x = as_float(x)
    if x.ndim < 2:
        raise ValueError(f"group_norm_forward: x must be (B, C, *spatial), got shape {x.shape}")
    n_batch, n_channels = x.shape[:2]
    num_groups = int(num_groups)
    if num_groups < 1 or n_channels % num_groups:
        raise ValueError(f"group_norm_forward: num_groups = {num_groups} must divide the C = {n_channels} channels")
    weight, bias = _affine_params("group_norm_forward", params, n_channels, x.dtype)
    xhat, rstd = _normalize(x.reshape(n_batch, num_groups, -1), eps)   # B, G, C/G * spatial
    xhat = xhat.reshape(x.shape)
    per_channel = (1, n_channels) + (1,) * (x.ndim - 2)
    out = xhat * weight.reshape(per_channel) + bias.reshape(per_channel)
    return out, GroupNormCache(xhat, rstd, weight, num_groups)


def group_norm_backward(dout, cache):
    """Returns ``(dx (B, C, *spatial), {"weight": (C,), "bias": (C,)})``; dout shaped like x."""
    dout = as_float(dout)
    xhat = cache.xhat
    n_batch, n_channels = xhat.shape[:2]
    per_channel = (1, n_channels) + (1,) * (xhat.ndim - 2)
    dxhat = (dout * cache.weight.reshape(per_channel)).reshape(n_batch, cache.num_groups, -1)
    dx = _normalize_backward(dxhat, xhat.reshape(dxhat.shape), cache.rstd).reshape(xhat.shape)
    not_channel = (0,) + tuple(range(2, xhat.ndim))
    grads = {"weight": np.sum(dout * xhat, axis=not_channel), "bias": np.sum(dout, axis=not_channel)}
    return dx, grads


def init_group_norm(c):
    """torch's GroupNorm init: ``{"weight": ones (c,), "bias": zeros (c,)}``."""
    return {"weight": np.ones(int(c), dtype=DTYPE), "bias": np.zeros(int(c), dtype=DTYPE)}
