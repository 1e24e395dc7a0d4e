"""Convolutions in torch layout (NCL / NCHW, weight (C_out, C_in, *kernel)) and 1-D upsampling.

Where the project uses them: the agent encoder's 1-D CNN + FPN over the observed history (App. A.1,
``conv1d`` and ``upsample1d`` linear x2 as LaneGCN), the strided CNN that turns the fine context grid
``C_fine`` (100 x 100) into ``C_coarse`` (25 x 25), and the 1x1 convolutions that map ``C_coarse`` to the
reward maps ``R`` and ``R_goal`` (Sec. 3.3, ``conv2d`` / ``conv1x1``).

im2col with stride tricks. A convolution (a cross-correlation, as in torch) is

    y[b, o, t] = bias[o] + sum_{c, j} W[o, c, j] * x_pad[b, c, s*t + j],

so with the windows ``X[b, c, t, j] = x_pad[b, c, s*t + j]`` (a zero-copy ``sliding_window_view`` of the
zero-padded input, every s-th window kept) it is one tensor contraction ``y = X . W`` over (c, j); the
same holds in 2-D with (j, i) kernel offsets. Backward:

    dW[o, c, j]  = sum_{b, t} dy[b, o, t] X[b, c, t, j]       (contraction again)
    dX[b, c, t, j] = sum_o dy[b, o, t] W[o, c, j]
    dx_pad[b, c, s*t + j] += dX[b, c, t, j]                     (col2im)

col2im is one strided slice-add per kernel offset j (k or kH * kW additions of whole (B, C, T_out) blocks;
no loop over batch items or positions). The cache keeps the padded input and rebuilds the windows view.

NaN / inf are not checked: a NaN input entry makes NaN every output whose window covers it (all output
channels of that sample) and nothing else.
"""
from typing import NamedTuple

import numpy as np

from .dtypes import as_float
from numpy.lib.stride_tricks import sliding_window_view

from .params import DTYPE, check_keys


def _as_tuple(value, n, name, op, minimum):
    """An int or a length-n sequence of ints >= minimum, as a tuple of n ints."""
    values = (value,) * n if np.ndim(value) == 0 else tuple(value)
    if len(values) != n or any(int(v) != v or v < minimum for v in values):
        raise ValueError(f"{op}: {name} must be an int >= {minimum} or {n} of them, got {value!r}")
    return tuple(int(v) for v in values)


def _windows(x_padded, kernel, strides):
    """Zero-copy view ``X[b, c, *t, *j] = x_pad[b, c, *(s*t + j)]``: (B, C, *out_size, *kernel)."""
    n = len(kernel)
    view = sliding_window_view(x_padded, kernel, axis=tuple(range(2, 2 + n)))
    return view[(slice(None), slice(None)) + tuple(slice(None, None, s) for s in strides)]


# ---------------------------------------------------------------- N-d convolution (shared by 1-D and 2-D)

class ConvCache(NamedTuple):
    x_padded: np.ndarray   # (B, C_in, *padded spatial)
    weight: np.ndarray     # (C_out, C_in, *kernel)
    strides: tuple
    padding: tuple
    has_bias: bool


def _conv_forward(op, layout, x, params, stride, padding, n):
    check_keys(op, params, ["weight"], ["bias"])
    x = as_float(x)
    weight = np.asarray(params["weight"], dtype=x.dtype)
    if x.ndim != 2 + n:
        raise ValueError(f"{op}: x must be {layout}, got shape {x.shape}")
    if weight.ndim != 2 + n:
        raise ValueError(f"{op}: weight must be (C_out, C_in, {'kH, kW' if n == 2 else 'k'}), got shape {weight.shape}")
    if x.shape[1] != weight.shape[1]:
        raise ValueError(f"{op}: x has C_in = {x.shape[1]} channels, weight {weight.shape} expects {weight.shape[1]}")
    strides = _as_tuple(stride, n, "stride", op, 1)
    pads = _as_tuple(padding, n, "padding", op, 0)
    kernel = weight.shape[2:]
    padded = tuple(size + 2 * p for size, p in zip(x.shape[2:], pads))
    if any(k > size for k, size in zip(kernel, padded)):
        raise ValueError(f"{op}: kernel {kernel} is larger than the padded input {padded} "
                         f"(x {x.shape}, padding {pads})")
    x_padded = np.pad(x, [(0, 0), (0, 0)] + [(p, p) for p in pads])
    windows = _windows(x_padded, kernel, strides)                     # B, C_in, *out, *kernel
    contract = ([1] + list(range(2 + n, 2 + 2 * n)), list(range(1, 2 + n)))
    out = np.moveaxis(np.tensordot(windows, weight, axes=contract), -1, 1)   # B, C_out, *out
    has_bias = "bias" in params
    if has_bias:
        bias = np.asarray(params["bias"], dtype=x.dtype)
        if bias.shape != (weight.shape[0],):
            raise ValueError(f"{op}: bias must have shape ({weight.shape[0]},), got {bias.shape}")
        out = out + bias.reshape((1, -1) + (1,) * n)
    return out, ConvCache(x_padded, weight, strides, pads, has_bias)


def _conv_backward(dout, cache):
    x_padded, weight, strides = cache.x_padded, cache.weight, cache.strides
    dout = as_float(dout)
    kernel = weight.shape[2:]
    n = len(kernel)
    out_size = dout.shape[2:]
    spatial = list(range(2, 2 + n))
    windows = _windows(x_padded, kernel, strides)                     # B, C_in, *out, *kernel
    grads = {"weight": np.tensordot(dout, windows, axes=([0] + spatial, [0] + spatial))}   # C_out, C_in, *kernel
    if cache.has_bias:
        grads["bias"] = dout.sum(axis=tuple([0] + spatial))
    dwindows = np.tensordot(dout, weight, axes=([1], [0]))            # B, *out, C_in, *kernel
    dx_padded = np.zeros(x_padded.shape, dtype=dout.dtype)
    for offset in np.ndindex(*kernel):                                # col2im: one slice-add per kernel tap
        target = tuple(slice(j, j + s * (m - 1) + 1, s) for j, s, m in zip(offset, strides, out_size))
        dx_padded[(slice(None), slice(None)) + target] += np.moveaxis(dwindows[(Ellipsis,) + offset], -1, 1)
    crop = tuple(slice(p, size - p) for p, size in zip(cache.padding, x_padded.shape[2:]))
    return dx_padded[(slice(None), slice(None)) + crop], grads


def conv1d_forward(x, params, stride=1, padding=0):
    """torch.nn.functional.conv1d: ``y[b, o, t] = bias_o + sum_{c, j} W[o, c, j] x_pad[b, c, s t + j]``.

    Backward: ``dW = sum_{b,t} dy X``, ``db = sum_{b,t} dy``, ``dx`` by col2im of ``dy . W`` (module docstring).

    Inputs:  x (B, C_in, T); params {"weight": (C_out, C_in, k), ["bias": (C_out,)]}; stride int >= 1;
             padding int >= 0 (zeros on both ends)
    Returns: (y (B, C_out, T_out), ConvCache), ``T_out = (T + 2 padding - k) // stride + 1``
    """
    return _conv_forward("conv1d_forward", "(B, C_in, T)", x, params, stride, padding, 1)


def conv1d_backward(dout, cache):
    """Returns ``(dx (B, C_in, T), {"weight": (C_out, C_in, k), ["bias": (C_out,)]})``."""
    return _conv_backward(dout, cache)


def conv2d_forward(x, params, stride=1, padding=0):
    """torch.nn.functional.conv2d:
    ``y[b, o, r, q] = bias_o + sum_{c, j, i} W[o, c, j, i] x_pad[b, c, s_h r + j, s_w q + i]``.

    Backward: as ``conv1d_forward`` with (j, i) kernel offsets.

    Inputs:  x (B, C_in, H, W); params {"weight": (C_out, C_in, kH, kW), ["bias": (C_out,)]};
             stride, padding: int or (height, width) pair
    Returns: (y (B, C_out, H_out, W_out), ConvCache), ``H_out = (H + 2 p_h - kH) // s_h + 1`` (same for W)
    """
    return _conv_forward("conv2d_forward", "(B, C_in, H, W)", x, params, stride, padding, 2)


def conv2d_backward(dout, cache):
    """Returns ``(dx (B, C_in, H, W), {"weight": (C_out, C_in, kH, kW), ["bias": (C_out,)]})``."""
    return _conv_backward(dout, cache)


# ---------------------------------------------------------------- 1x1 convolution

class Conv1x1Cache(NamedTuple):
    x: np.ndarray          # (B, C_in, H, W)
    weight: np.ndarray     # (C_out, C_in, 1, 1)
    has_bias: bool


def conv1x1_forward(x, params):
    """1x1 convolution, a per-cell linear map of the channels (Sec. 3.3, reward head):
    ``y[b, o, h, w] = bias_o + sum_c W[o, c] x[b, c, h, w]``.

    Backward: ``dx[b, c] = sum_o W[o, c] dy[b, o]``, ``dW[o, c] = sum_{b,h,w} dy[b, o] x[b, c]``,
    ``db = sum_{b,h,w} dy``.

    Inputs:  x (B, C_in, H, W); params {"weight": (C_out, C_in, 1, 1), ["bias": (C_out,)]}
    Returns: (y (B, C_out, H, W), Conv1x1Cache)
    """
    check_keys("conv1x1_forward", params, ["weight"], ["bias"])
    x = as_float(x)
    weight = np.asarray(params["weight"], dtype=x.dtype)
    if x.ndim != 4:
        raise ValueError(f"conv1x1_forward: x must be (B, C_in, H, W), got shape {x.shape}")
    if weight.ndim != 4 or weight.shape[2:] != (1, 1) or weight.shape[1] != x.shape[1]:
        raise ValueError(f"conv1x1_forward: weight must be (C_out, {x.shape[1]}, 1, 1), got shape {weight.shape}")
    out = np.moveaxis(np.tensordot(x, weight[:, :, 0, 0], axes=([1], [1])), -1, 1)   # B, C_out, H, W
    has_bias = "bias" in params
    if has_bias:
        bias = np.asarray(params["bias"], dtype=x.dtype)
        if bias.shape != (weight.shape[0],):
            raise ValueError(f"conv1x1_forward: bias must have shape ({weight.shape[0]},), got {bias.shape}")
        out = out + bias[:, None, None]
    return out, Conv1x1Cache(x, weight, has_bias)


def conv1x1_backward(dout, cache):
    """Returns ``(dx (B, C_in, H, W), {"weight": (C_out, C_in, 1, 1), ["bias": (C_out,)]})``."""
    dout = as_float(dout)
    w2 = cache.weight[:, :, 0, 0]                                           # C_out, C_in
    dx = np.moveaxis(np.tensordot(dout, w2, axes=([1], [0])), -1, 1)       # B, C_in, H, W
    grads = {"weight": np.tensordot(dout, cache.x, axes=([0, 2, 3], [0, 2, 3]))[:, :, None, None]}
    if cache.has_bias:
        grads["bias"] = dout.sum(axis=(0, 2, 3))
    return dx, grads


# ---------------------------------------------------------------- upsampling (FPN)

class UpsampleCache(NamedTuple):
    mode: str
    scale: int
    t_in: int
    left: np.ndarray       # (T_out,) int, linear mode: the left source index i0 (None for nearest)
    right: np.ndarray      # (T_out,) int, i1 = min(i0 + 1, T - 1)
    frac: np.ndarray       # (T_out,) float, the weight lambda of x[i1]


def upsample1d_forward(x, scale_factor, mode="nearest"):
    """torch.nn.functional.interpolate(x, scale_factor=s, mode=mode) on (B, C, T), integer s >= 1.

    nearest: ``y[t] = x[t // s]``.
    linear (align_corners=False): source coordinate ``u = max((t + 1/2) / s - 1/2, 0)``,
    ``i0 = floor(u)``, ``i1 = min(i0 + 1, T - 1)``, ``lambda = u - i0``,
    ``y[t] = (1 - lambda) x[i0] + lambda x[i1]`` (so the ends replicate the edge values).

    Backward: the transpose of that gather: nearest ``dx[i] = sum_{t // s = i} dy[t]``; linear
    ``dx[i0] += (1 - lambda) dy``, ``dx[i1] += lambda dy`` (``np.add.at``).

    Only integer scale factors are supported (the FPN doubles the time axis): for fractional factors
    torch switches to float32 index arithmetic and special cases, which a reference should not copy.

    Inputs:  x (B, C, T); scale_factor int >= 1 (or an integral float); mode "nearest" | "linear"
    Returns: (y (B, C, T * s), UpsampleCache)
    """
    x = as_float(x)
    if x.ndim != 3:
        raise ValueError(f"upsample1d_forward: x must be (B, C, T), got shape {x.shape}")
    if np.ndim(scale_factor) != 0 or scale_factor != int(scale_factor) or scale_factor < 1:
        raise ValueError(f"upsample1d_forward: scale_factor must be an integer >= 1, got {scale_factor!r}")
    scale, t_in = int(scale_factor), x.shape[-1]
    if mode == "nearest":
        return np.repeat(x, scale, axis=-1), UpsampleCache(mode, scale, t_in, None, None, None)
    if mode != "linear":
        raise ValueError(f"upsample1d_forward: mode must be 'nearest' or 'linear', got {mode!r}")
    source = np.maximum((np.arange(t_in * scale) + 0.5) / scale - 0.5, 0.0)   # T_out
    left = np.floor(source).astype(np.int64)
    right = np.minimum(left + 1, t_in - 1)
    frac = (source - left).astype(x.dtype)
    out = x[..., left] * (1.0 - frac) + x[..., right] * frac
    return out, UpsampleCache(mode, scale, t_in, left, right, frac)


def upsample1d_backward(dout, cache):
    """Returns ``dx (B, C, T)``; dout (B, C, T * s)."""
    dout = as_float(dout)
    n_batch, n_channels = dout.shape[:2]
    if cache.mode == "nearest":
        return dout.reshape(n_batch, n_channels, cache.t_in, cache.scale).sum(axis=-1)
    dx = np.zeros((n_batch, n_channels, cache.t_in), dtype=dout.dtype)
    frac = cache.frac.astype(dout.dtype)
    np.add.at(dx, (slice(None), slice(None), cache.left), dout * (1.0 - frac))
    np.add.at(dx, (slice(None), slice(None), cache.right), dout * frac)
    return dx


# ---------------------------------------------------------------- init

def init_conv(rng, c_in, c_out, kernel_size, dims=1, bias=True):
    """torch.nn.Conv1d / Conv2d default initialisation: ``W, b ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in))`` with
    ``fan_in = c_in * prod(kernel)`` (kaiming-uniform with ``a = sqrt(5)``, as ``init_linear``).

    Inputs:  rng np.random.Generator; c_in, c_out ints; kernel_size int or a dims-tuple; dims 1 | 2;
             bias bool (False: no "bias" key)
    Returns: {"weight": (c_out, c_in, *kernel), ["bias": (c_out,)]}
    """
    if dims not in (1, 2):
        raise ValueError(f"init_conv: dims must be 1 or 2, got {dims!r}")
    kernel = _as_tuple(kernel_size, dims, "kernel_size", "init_conv", 1)
    if int(c_in) < 1 or int(c_out) < 1:
        raise ValueError(f"init_conv: c_in and c_out must be positive, got {c_in}, {c_out}")
    bound = 1.0 / np.sqrt(int(c_in) * int(np.prod(kernel)))
    params = {"weight": rng.uniform(-bound, bound, size=(int(c_out), int(c_in)) + kernel)}
    if bias:
        params["bias"] = rng.uniform(-bound, bound, size=int(c_out))
    return params
