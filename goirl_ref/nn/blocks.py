"""Composite blocks built from the ops: the MLP and LaneGCN's residual ``LinearRes`` block.

The MLP ``Linear -> [LayerNorm] -> ReLU -> Linear`` is the "simple MLP block" of the paper: the state
embeddings ``f_1, f_2, f_3`` of Sec. 3.5, the control-point head ``varphi`` ("an MLP with a single hidden
layer"), the lane encoders ``psi_1, psi_2`` (App. A.1). The residual block is LaneGCN's ``LinearRes``,
used by the refinement heads ("MLP blocks with residual connections", Sec. 3.5) and the encoders.

Each backward runs the sub-ops' backwards in reverse order; gradients come back in one dict with the
block's keys (``accumulate`` puts each sub-op's gradients under its prefix).

NaN / inf are not checked here (the sub-ops propagate them; see ``linear``, ``norm``).
"""
from typing import NamedTuple, Optional

import numpy as np

from .dtypes import as_float

from .activations import ReluCache, relu_backward, relu_forward
from .linear import LinearCache, init_linear, linear_backward, linear_forward
from .norm import LayerNormCache, init_layer_norm, layer_norm_backward, layer_norm_forward
from .params import DTYPE, accumulate, check_keys, subparams


def _prefixed(prefix, params):
    return {f"{prefix}.{k}": v for k, v in params.items()}


# ---------------------------------------------------------------- MLP

class MlpCache(NamedTuple):
    linear0: LinearCache
    norm: Optional[LayerNormCache]     # None when norm=None
    relu: ReluCache
    linear1: LinearCache
    final_relu: Optional[ReluCache]    # None unless final_activation


def mlp_forward(x, params, norm="layer", final_activation=False):
    """``y = W_1 relu(LN(W_0 x + b_0)) + b_1`` (Sec. 3.5 ``f_j`` / ``varphi``; App. A.1 ``psi``), then
    ``relu(y)`` if ``final_activation``; without the LayerNorm when ``norm=None``.

    Backward: chain rule through the sub-ops in reverse: ``linear1 -> relu -> [layer_norm] -> linear0``.

    Inputs:  x (..., F_in); params {"0.weight": (H, F_in), "0.bias": (H,), ["norm.weight": (H,),
             "norm.bias": (H,)], "1.weight": (F_out, H), "1.bias": (F_out,)} (the norm keys exactly when
             norm == "layer"); norm "layer" | None; final_activation bool
    Returns: (y (..., F_out), MlpCache)
    """
    if norm not in ("layer", None):
        raise ValueError(f"mlp_forward: norm must be 'layer' or None, got {norm!r}")
    norm_keys = ["norm.weight", "norm.bias"] if norm == "layer" else []
    check_keys("mlp_forward", params, ["0.weight", "0.bias"] + norm_keys + ["1.weight", "1.bias"])
    hidden, linear0 = linear_forward(x, subparams(params, "0"))               # ..., H
    norm_cache = None
    if norm == "layer":
        hidden, norm_cache = layer_norm_forward(hidden, subparams(params, "norm"))
    hidden, relu = relu_forward(hidden)
    out, linear1 = linear_forward(hidden, subparams(params, "1"))             # ..., F_out
    final_relu = None
    if final_activation:
        out, final_relu = relu_forward(out)
    return out, MlpCache(linear0, norm_cache, relu, linear1, final_relu)


def mlp_backward(dout, cache):
    """Returns ``(dx (..., F_in), grads)`` with the keys of ``params``."""
    grads = {}
    if cache.final_relu is not None:
        dout = relu_backward(dout, cache.final_relu)
    dhidden, g = linear_backward(dout, cache.linear1)
    accumulate(grads, g, "1")
    dhidden = relu_backward(dhidden, cache.relu)
    if cache.norm is not None:
        dhidden, g = layer_norm_backward(dhidden, cache.norm)
        accumulate(grads, g, "norm")
    dx, g = linear_backward(dhidden, cache.linear0)
    accumulate(grads, g, "0")
    return dx, grads


def init_mlp(rng, f_in, hidden, f_out, norm="layer"):
    """Fresh MLP params: torch-default Linear inits (``init_linear``) and LayerNorm ones / zeros."""
    if norm not in ("layer", None):
        raise ValueError(f"init_mlp: norm must be 'layer' or None, got {norm!r}")
    params = _prefixed("0", init_linear(rng, f_in, hidden))
    if norm == "layer":
        params.update(_prefixed("norm", init_layer_norm(hidden)))
    params.update(_prefixed("1", init_linear(rng, hidden, f_out)))
    return params


# ---------------------------------------------------------------- LaneGCN LinearRes

class ResidualCache(NamedTuple):
    lin1: LinearCache
    norm1: LayerNormCache
    relu1: ReluCache
    lin2: LinearCache
    norm2: LayerNormCache
    shortcut: Optional[LinearCache]            # None: identity shortcut
    shortcut_norm: Optional[LayerNormCache]
    relu_out: ReluCache


_RESIDUAL_KEYS = ["lin1.weight", "norm1.weight", "norm1.bias", "lin2.weight", "norm2.weight", "norm2.bias"]
_SHORTCUT_KEYS = ["shortcut.weight", "shortcut_norm.weight", "shortcut_norm.bias"]


def residual_block_forward(x, params):
    """LaneGCN's ``LinearRes``: ``y = relu(LN_2(W_2 relu(LN_1(W_1 x))) + s(x))`` with the shortcut
    ``s(x) = x`` if F_in == F_out, else ``s(x) = LN_s(W_s x)``; the linears have no bias (as LaneGCN).

    LaneGCN normalises with ``GroupNorm(gcd(32, F_out), F_out)``; this project's API fixes LayerNorm
    over the features (the same as ``GroupNorm(1, F_out)`` on (N, F_out) rows).

    Backward: ``g = dy [pre > 0]`` flows into both branches; ``dx = (main branch backward of g) + ds``,
    ``ds = g`` (identity) or the backward of ``LN_s(W_s x)``.

    Inputs:  x (..., F_in); params {"lin1.weight": (F_out, F_in), "norm1.weight", "norm1.bias": (F_out,),
             "lin2.weight": (F_out, F_out), "norm2.weight", "norm2.bias": (F_out,)} plus, exactly when
             F_in != F_out, {"shortcut.weight": (F_out, F_in), "shortcut_norm.weight", "shortcut_norm.bias"}
    Returns: (y (..., F_out), ResidualCache)
    """
    check_keys("residual_block_forward", params, _RESIDUAL_KEYS, _SHORTCUT_KEYS)
    x = as_float(x)
    f_in, f_out = x.shape[-1], np.shape(params["lin1.weight"])[0]
    has_shortcut = [k in params for k in _SHORTCUT_KEYS]
    if any(has_shortcut) != (f_in != f_out) or any(has_shortcut) != all(has_shortcut):
        given = [k for k in _SHORTCUT_KEYS if k in params]
        raise ValueError(f"residual_block_forward: F_in = {f_in}, F_out = {f_out}: the keys {_SHORTCUT_KEYS} "
                         f"must be given exactly when F_in != F_out (given: {given})")
    hidden, lin1 = linear_forward(x, subparams(params, "lin1"))
    hidden, norm1 = layer_norm_forward(hidden, subparams(params, "norm1"))
    hidden, relu1 = relu_forward(hidden)
    hidden, lin2 = linear_forward(hidden, subparams(params, "lin2"))
    hidden, norm2 = layer_norm_forward(hidden, subparams(params, "norm2"))
    shortcut = shortcut_norm = None
    skip = x
    if f_in != f_out:
        skip, shortcut = linear_forward(x, subparams(params, "shortcut"))
        skip, shortcut_norm = layer_norm_forward(skip, subparams(params, "shortcut_norm"))
    out, relu_out = relu_forward(hidden + skip)
    return out, ResidualCache(lin1, norm1, relu1, lin2, norm2, shortcut, shortcut_norm, relu_out)


def residual_block_backward(dout, cache):
    """Returns ``(dx (..., F_in), grads)`` with the keys of ``params``."""
    grads = {}
    dsum = relu_backward(dout, cache.relu_out)                # into both branches
    dhidden, g = layer_norm_backward(dsum, cache.norm2)
    accumulate(grads, g, "norm2")
    dhidden, g = linear_backward(dhidden, cache.lin2)
    accumulate(grads, g, "lin2")
    dhidden = relu_backward(dhidden, cache.relu1)
    dhidden, g = layer_norm_backward(dhidden, cache.norm1)
    accumulate(grads, g, "norm1")
    dx, g = linear_backward(dhidden, cache.lin1)
    accumulate(grads, g, "lin1")
    if cache.shortcut is None:
        return dx + dsum, grads
    dskip, g = layer_norm_backward(dsum, cache.shortcut_norm)
    accumulate(grads, g, "shortcut_norm")
    dskip, g = linear_backward(dskip, cache.shortcut)
    accumulate(grads, g, "shortcut")
    return dx + dskip, grads


def init_residual_block(rng, f_in, f_out):
    """Fresh ``LinearRes`` params (bias-free torch-default linears, LayerNorm ones / zeros); the
    shortcut keys only when F_in != F_out."""
    params = _prefixed("lin1", init_linear(rng, f_in, f_out, bias=False))
    params.update(_prefixed("norm1", init_layer_norm(f_out)))
    params.update(_prefixed("lin2", init_linear(rng, f_out, f_out, bias=False)))
    params.update(_prefixed("norm2", init_layer_norm(f_out)))
    if f_in != f_out:
        params.update(_prefixed("shortcut", init_linear(rng, f_in, f_out, bias=False)))
        params.update(_prefixed("shortcut_norm", init_layer_norm(f_out)))
    return params
