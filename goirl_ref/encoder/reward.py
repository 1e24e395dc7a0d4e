"""Reward head (Sec. 3.3, "CNNs with strides ... 1x1 CNNs to yield the reward distribution").

    x_0 = C_fine                                                          (B, F_d, H, W)
    x_s = relu(GN(conv3x3_stride2(x_{s-1})))     s = 1..S, pad 1: H -> ceil(H/2) per step
    C_coarse = x_S                                                        (B, F_c, H / 2^S, W / 2^S)
    [z_R, z_G] = conv1x1(C_coarse)                                        (B, 2, h, w)
    R = logsigmoid(z_R),  R_goal = logsigmoid(z_G)                        (B, h, w), both <= 0

The paper's 100 -> 50 -> 25 is S = 2. ``logsigmoid`` keeps every reward <= 0 so value iteration stays
finite (docs/design.md "The MaxEnt IRL core", as P2T). GroupNorm (``num_groups`` groups, torch.nn.GroupNorm) after each
strided conv is a choice the paper leaves open: the adaptor writes exact zeros into undrivable cells,
so the per-map statistics differ a lot between scenes; normalising keeps the head's input scale
stable. ``num_groups = 0`` drops the norm (conv + ReLU only).

Backward: ``dz_R = dR * sigmoid(-z_R)`` (logsigmoid'), same for the goal channel, then the 1x1 conv,
and each stage's ReLU, GroupNorm and strided-conv backward in reverse; ``dC_coarse`` from outside
(stage 2 reads the coarse features) is added to the 1x1 conv's input gradient.

Parameter keys: ``down.{s}.weight``, ``down.{s}.bias``, ``down_norm.{s}.{weight,bias}``,
``head.weight`` (2, F_c, 1, 1), ``head.bias`` (2,).
"""
from typing import NamedTuple

import numpy as np

from goirl_ref.nn import (
    as_float, conv2d_forward, conv2d_backward, conv1x1_forward, conv1x1_backward, group_norm_forward,
    group_norm_backward, relu_forward, relu_backward, logsigmoid_forward, logsigmoid_backward,
    init_conv, init_group_norm, subparams, accumulate,
)


def n_downsamples(fine_size, coarse_size):
    """S with ``ceil``-halving ``fine_size`` S times == ``coarse_size``; ValueError if none exists."""
    size, s = int(fine_size), 0
    while size > coarse_size:
        size, s = -(-size // 2), s + 1
    if size != coarse_size:
        raise ValueError(f"reward head: a fine grid of {fine_size} cells cannot be halved (3x3 conv, "
                         f"stride 2, padding 1) down to {coarse_size}")
    return s


class RewardHeadCache(NamedTuple):
    stages: list          # per stage (conv cache, norm cache or None, relu cache)
    head: tuple
    reward: tuple         # logsigmoid caches
    goal: tuple
    map_shape: tuple      # (B, h, w)


def init_reward_head(rng, f_in, f_c, n_down, num_groups):
    params = {}
    c_prev = f_in
    for s in range(n_down):
        accumulate(params, init_conv(rng, c_prev, f_c, 3, dims=2), f"down.{s}")
        if num_groups:
            accumulate(params, init_group_norm(f_c), f"down_norm.{s}")
        c_prev = f_c
    accumulate(params, init_conv(rng, c_prev, 2, 1, dims=2), "head")
    return params


def reward_head_forward(C_fine, params, num_groups):
    """C_fine -> (C_coarse, R, R_goal) (module docstring). Backward: ``reward_head_backward``.

    Inputs: C_fine (B, F_d, H, W); params (``init_reward_head`` keys); num_groups (0 = no GroupNorm).
    Returns: ((C_coarse (B, F_c, h, w), reward (B, h, w), goal_reward (B, h, w)), RewardHeadCache).
    """
    x = as_float(C_fine)
    n_down = len({k.split(".")[1] for k in params if k.startswith("down.")})
    stages = []
    for s in range(n_down):
        x, conv = conv2d_forward(x, subparams(params, f"down.{s}"), stride=2, padding=1)
        norm = None
        if num_groups:
            x, norm = group_norm_forward(x, subparams(params, f"down_norm.{s}"), num_groups)
        x, relu = relu_forward(x)
        stages.append((conv, norm, relu))
    z, head = conv1x1_forward(x, subparams(params, "head"))                 # B, 2, h, w
    reward, reward_cache = logsigmoid_forward(z[:, 0])
    goal, goal_cache = logsigmoid_forward(z[:, 1])
    return (x, reward, goal), RewardHeadCache(stages, head, reward_cache, goal_cache, reward.shape)


def reward_head_backward(d_coarse, d_reward, d_goal, cache):
    """Gradients of (C_coarse, R, R_goal) (any may be None = 0) -> (dC_fine, grads)."""
    grads = {}
    dz = np.stack([np.zeros(cache.map_shape, c.sigmoid_neg.dtype) if d is None
                   else logsigmoid_backward(np.asarray(d, c.sigmoid_neg.dtype), c)
                   for d, c in ((d_reward, cache.reward), (d_goal, cache.goal))], axis=1)     # B, 2, h, w
    dx, g = conv1x1_backward(dz, cache.head)
    accumulate(grads, g, "head")
    if d_coarse is not None:
        dx = dx + d_coarse
    for s in range(len(cache.stages) - 1, -1, -1):
        conv, norm, relu = cache.stages[s]
        dx = relu_backward(dx, relu)
        if norm is not None:
            dx, g = group_norm_backward(dx, norm)
            accumulate(grads, g, f"down_norm.{s}")
        dx, g = conv2d_backward(dx, conv)
        accumulate(grads, g, f"down.{s}")
    return dx, grads
