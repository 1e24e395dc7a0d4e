"""Agent feature encoder (App. A.1): a 1-D CNN with a feature pyramid network, LaneGCN's ``ActorNet``.

Each agent's history ``A_n in R^{t_p x F'_a}`` (here ``F'_a = 4``: displacement dx, dy, validity flag,
time relative to the present, ``scene.preprocess.SceneInputs.agent_features``) is read as a 1-D signal
with ``F'_a`` channels. The network, as LaneGCN's ``ActorNet`` in miniature:

    scale 0:  x_0 = Res1d(A)            (stride 1)           channels c_0, length T
    scale s:  x_s = Res1d(x_{s-1})      (first block stride 2) channels c_s, length T / 2^s
    FPN:      p_{S-1} = Lat_{S-1}(x_{S-1});  p_s = up2(p_{s+1}) + Lat_s(x_s)     (Lat: 1x1 conv + GN)
    output:   C_A = Res1d(p_0)[:, :, -1]     (the feature at the present step)     (N_a, F)

    Res1d(x) = relu( GN(conv3(relu(GN(conv3(x))))) + shortcut(x) ),
    shortcut = identity, or GN(conv1(x)) when the stride or the channel count changes.

``up2`` is ``F.interpolate(scale_factor=2, mode="linear", align_corners=False)``; all convs have no
bias and every GroupNorm has one group (LaneGCN's ``ng = 1``: normalise over channels and time).
Histories whose length is not a multiple of ``2^(S-1)`` are padded with zero steps *before* the first
step (zero displacement, validity 0), so the last column stays the present.

Backward: every piece is an ``nn`` op with its own backward; the FPN sum sends its gradient to both
branches, the upsample's adjoint sums neighbouring steps back, and the gradient of the read-out
``[:, :, -1]`` is ``dC_A`` placed in the last column.

Parameter keys (torch ``state_dict`` names of the LaneGCN modules): ``groups.{s}.{j}.conv1.weight``,
``groups.{s}.{j}.bn1.{weight,bias}``, ``conv2``, ``bn2``, ``downsample.0.weight``,
``downsample.1.{weight,bias}``; ``lateral.{s}.conv.weight``, ``lateral.{s}.norm.{weight,bias}``;
``output.*`` (a Res1d).
"""
from typing import NamedTuple, Optional

import numpy as np

from goirl_ref.nn import (
    as_float, conv1d_forward, conv1d_backward, group_norm_forward, group_norm_backward, relu_forward,
    relu_backward, upsample1d_forward, upsample1d_backward, init_conv, init_group_norm, subparams,
    accumulate,
)


# ------------------------------------------------------------------------------------------ Res1d

class Res1dCache(NamedTuple):
    conv1: tuple
    norm1: tuple
    relu1: tuple
    conv2: tuple
    norm2: tuple
    down_conv: Optional[tuple]
    down_norm: Optional[tuple]
    relu_out: tuple


def init_res1d(rng, c_in, c_out, stride=1):
    """LaneGCN ``Res1d(c_in, c_out, kernel_size=3, stride, norm="GN", ng=1)`` parameters."""
    params = {}
    accumulate(params, init_conv(rng, c_in, c_out, 3, dims=1, bias=False), "conv1")
    accumulate(params, init_group_norm(c_out), "bn1")
    accumulate(params, init_conv(rng, c_out, c_out, 3, dims=1, bias=False), "conv2")
    accumulate(params, init_group_norm(c_out), "bn2")
    if stride != 1 or c_in != c_out:
        accumulate(params, init_conv(rng, c_in, c_out, 1, dims=1, bias=False), "downsample.0")
        accumulate(params, init_group_norm(c_out), "downsample.1")
    return params


def res1d_forward(x, params, stride=1):
    """``y = relu(GN(conv3(relu(GN(conv3_stride(x))))) + shortcut(x))`` (LaneGCN Res1d).

    Backward: ``d = dy * [y > 0]`` goes to both the main branch (GN, conv, ReLU, GN, conv backwards
    in turn) and the shortcut (identity, or GN and 1x1-conv backward); ``dx`` is their sum.

    Inputs: x (N, C_in, T); params (``init_res1d`` keys); stride 1 or 2.
    Returns: y (N, C_out, ceil(T / stride)), Res1dCache.
    """
    h, conv1 = conv1d_forward(x, subparams(params, "conv1"), stride=stride, padding=1)
    h, norm1 = group_norm_forward(h, subparams(params, "bn1"), 1)
    h, relu1 = relu_forward(h)
    h, conv2 = conv1d_forward(h, subparams(params, "conv2"), stride=1, padding=1)
    h, norm2 = group_norm_forward(h, subparams(params, "bn2"), 1)
    down_conv = down_norm = None
    shortcut = x
    if "downsample.0.weight" in params:
        shortcut, down_conv = conv1d_forward(x, subparams(params, "downsample.0"), stride=stride, padding=0)
        shortcut, down_norm = group_norm_forward(shortcut, subparams(params, "downsample.1"), 1)
    y, relu_out = relu_forward(h + shortcut)
    return y, Res1dCache(conv1, norm1, relu1, conv2, norm2, down_conv, down_norm, relu_out)


def res1d_backward(dy, cache):
    """dy (N, C_out, T') -> (dx (N, C_in, T), grads with the keys of ``params``)."""
    grads = {}
    d = relu_backward(dy, cache.relu_out)
    dh, g = group_norm_backward(d, cache.norm2)
    accumulate(grads, g, "bn2")
    dh, g = conv1d_backward(dh, cache.conv2)
    accumulate(grads, g, "conv2")
    dh = relu_backward(dh, cache.relu1)
    dh, g = group_norm_backward(dh, cache.norm1)
    accumulate(grads, g, "bn1")
    dx, g = conv1d_backward(dh, cache.conv1)
    accumulate(grads, g, "conv1")
    if cache.down_conv is None:
        return dx + d, grads
    ds, g = group_norm_backward(d, cache.down_norm)
    accumulate(grads, g, "downsample.1")
    ds, g = conv1d_backward(ds, cache.down_conv)
    accumulate(grads, g, "downsample.0")
    return dx + ds, grads


# ---------------------------------------------------------------------------------------- ActorNet

class AgentEncoderCache(NamedTuple):
    blocks: list        # [(scale, block, Res1dCache)] in forward order
    laterals: list      # per scale: (conv cache, norm cache)
    upsamples: list     # per scale s < S-1: upsample cache of up2(p_{s+1})
    output: Res1dCache
    n_pad: int          # zero steps padded in front
    n_steps: int        # T after padding
    n_in: tuple         # shape of the agent features (N_a, T, F'_a)


def init_agent_encoder(rng, f_in, channels, f_out, n_blocks=1):
    """Parameters of the ActorNet FPN: ``len(channels)`` scales, ``n_blocks`` Res1d per scale."""
    params = {}
    c_prev = f_in
    for s, c in enumerate(channels):
        for j in range(n_blocks):
            stride = 2 if (s > 0 and j == 0) else 1
            accumulate(params, init_res1d(rng, c_prev if j == 0 else c, c, stride), f"groups.{s}.{j}")
        c_prev = c
    for s, c in enumerate(channels):
        accumulate(params, init_conv(rng, c, f_out, 1, dims=1, bias=False), f"lateral.{s}.conv")
        accumulate(params, init_group_norm(f_out), f"lateral.{s}.norm")
    accumulate(params, init_res1d(rng, f_out, f_out), "output")
    return params


def _scales_blocks(params):
    """(S, n_blocks) read from the ``groups.{s}.{j}`` keys."""
    pairs = {tuple(int(t) for t in k.split(".")[1:3]) for k in params if k.startswith("groups.")}
    if not pairs:
        raise ValueError("agent_encoder_forward: params hold no 'groups.{s}.{j}' keys")
    return max(s for s, _ in pairs) + 1, max(j for _, j in pairs) + 1


def agent_encoder_forward(features, params):
    """Agent histories -> C_A, the feature of every agent at the present step (App. A.1).

    ``C_A = Res1d_out(p_0)[:, :, -1]`` with the FPN ``p_s = up2(p_{s+1}) + Lat_s(x_s)`` above.

    Backward: see ``agent_encoder_backward``.

    Inputs: features (N_a, T, F'_a) float (time second, as ``SceneInputs.agent_features``); params.
    Returns: C_A (N_a, F), AgentEncoderCache.
    """
    features = as_float(features)
    if features.ndim != 3:
        raise ValueError(f"agent_encoder_forward: features must be (N_a, T, F'_a), got {features.shape}")
    n_scales, n_blocks = _scales_blocks(params)
    x = features.transpose(0, 2, 1)                                   # N, F'_a, T
    factor = 2 ** (n_scales - 1)
    n_pad = (-x.shape[2]) % factor
    if n_pad:
        x = np.concatenate([np.zeros(x.shape[:2] + (n_pad,), dtype=x.dtype), x], axis=2)
    n_steps = x.shape[2]
    blocks, scale_out = [], []
    for s in range(n_scales):
        for j in range(n_blocks):
            x, c = res1d_forward(x, subparams(params, f"groups.{s}.{j}"), stride=2 if (s > 0 and j == 0) else 1)
            blocks.append((s, j, c))
        scale_out.append(x)                                           # N, c_s, T / 2^s
    laterals, lateral_out = [], []
    for s in range(n_scales):
        h, conv = conv1d_forward(scale_out[s], subparams(params, f"lateral.{s}.conv"))
        h, norm = group_norm_forward(h, subparams(params, f"lateral.{s}.norm"), 1)
        laterals.append((conv, norm))
        lateral_out.append(h)                                         # N, F, T / 2^s
    p = lateral_out[-1]
    upsamples = [None] * (n_scales - 1)
    for s in range(n_scales - 2, -1, -1):
        up, upsamples[s] = upsample1d_forward(p, 2, mode="linear")
        p = up + lateral_out[s]
    y, output = res1d_forward(p, subparams(params, "output"))
    return y[:, :, -1].copy(), AgentEncoderCache(blocks, laterals, upsamples, output, n_pad, n_steps,
                                                 features.shape)


def agent_encoder_backward(dC_A, cache):
    """dC_A (N_a, F) -> (dfeatures (N_a, T, F'_a), grads).

    Read-out: ``dy[:, :, -1] = dC_A``, zero elsewhere. FPN: the gradient ``dp_s`` of each sum goes to
    ``Lat_s`` and, through the upsample's adjoint, to ``p_{s+1}``. The bottom-up path then runs the
    Res1d backwards from the last scale to the first, adding each scale's lateral gradient.
    """
    dC_A = as_float(dC_A)
    grads = {}
    n_agents, f_out = dC_A.shape
    dy = np.zeros((n_agents, f_out, cache.n_steps), dtype=dC_A.dtype)
    dy[:, :, -1] = dC_A
    dp, g = res1d_backward(dy, cache.output)
    accumulate(grads, g, "output")
    n_scales = len(cache.laterals)
    dlateral = [None] * n_scales
    for s in range(n_scales - 1):
        dlateral[s] = dp
        dp = upsample1d_backward(dp, cache.upsamples[s])
    dlateral[-1] = dp
    dscale = [None] * n_scales
    for s in range(n_scales):
        conv, norm = cache.laterals[s]
        dh, g = group_norm_backward(dlateral[s], norm)
        accumulate(grads, g, f"lateral.{s}.norm")
        dscale[s], g = conv1d_backward(dh, conv)
        accumulate(grads, g, f"lateral.{s}.conv")
    dx = None
    for s, j, c in reversed(cache.blocks):
        if j == _last_block(cache.blocks, s):              # the output of scale s: add its lateral grad
            dx = dscale[s] if dx is None else dx + dscale[s]
        dx, g = res1d_backward(dx, c)
        accumulate(grads, g, f"groups.{s}.{j}")
    dfeatures = dx[:, :, cache.n_pad:].transpose(0, 2, 1)             # N, T, F'_a
    return np.ascontiguousarray(dfeatures), grads


def _last_block(blocks, s):
    return max(j for t, j, _ in blocks if t == s)
