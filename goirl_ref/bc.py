"""Behaviour cloning (BC): the paper's supervised counterpart of GoIRL (Sec. 4, "IRL-based v.s.
BC-based predictor"): K trajectories and K scores regressed directly, no reward, no planning. Both BCs
train on Eq. (12) without the proposal term (``decoder.loss.wta_loss``: ``L_T + L_G + gamma L_cls``)
with the same manual backprop as the rest of the project.

**Agent-feature BC** (``init_bc``, ``bc_forward``, ``bc_loss_and_grads``, ``bc_predict``): a stage-1
encoder (``encoder.stage1``) trained from scratch end to end with a LaneGCN-style regression head on
the target agent's fused feature ``C_A[target]``. The drivable area reaches that feature only through
the fusion (DA nodes within a few metres of the lanes and the agent), so a change far ahead of the
agent barely moves its input.

**Grid BC** (``init_bc_grid``, ``bc_grid_forward``, ``bc_grid_backward``, ``bc_grid_loss_and_grads``,
``bc_grid_predict``): a head on the *trained, frozen* stage-1 outputs, the features GoIRL's reward head
reads. ``R = logsigmoid(conv1x1(C_coarse))`` (``encoder.reward``), so ``C_coarse`` (B, F_c, h, w),
agent-centred like every grid, carries all the drivable-area evidence the reward sees; the head reads
it together with ``target_feature`` (the motion history, which ``C_coarse`` does not hold)::

    x_0 = C_coarse                                          (B, F_c, h, w)
    x_s = relu(conv3x3_stride2(x_{s-1}))     s = 1..S       (B, C_s, h_s, w_s), h_s = ceil(h_{s-1} / 2)
    g   = relu(W_g flatten(x_S) + b_g)                      (B, H_bc)
    h   = LinearRes([g, target_feature])                    (B, H_bc)
    Y   = reshape(W_reg h + b_reg),  P_cls = softmax(W_cls h + b_cls)

Why this head: the strided 3x3 convolutions repeat the reward head's own downsampling (``C_fine ->
C_coarse``); ``flatten`` rather than pooling keeps *where* in the agent frame the drivable area lies
(what tells a free exit arm from a blocked one); the residual block and the two linears are the agent
BC's LaneGCN head, so the two BCs differ in their input only. Stage 1 is frozen as in GoIRL's stage 2
(its outputs come from ``experiments.Stage1Memo``), so GoIRL and the grid BC differ only in "learned
reward + planning" against "direct regression" on identical features.

Backward of the grid head: ``dY``, ``dP_cls`` from ``wta_loss`` -> softmax -> the two linears ->
residual block -> split ``d[g, target_feature]``, keep ``dg`` -> ReLU -> ``W_g`` -> unflatten -> each
stage's ReLU and strided-conv backward in reverse (the input gradient of ``C_coarse`` is dropped:
stage 1 is frozen).

Parameter keys of the grid BC: ``down.{s}.{weight,bias}``, ``grid.{weight,bias}``, ``block.*``
(``nn.init_residual_block``), ``reg.{weight,bias}``, ``cls.{weight,bias}``.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from goirl_ref import nn
from goirl_ref.decoder.loss import wta_loss
from goirl_ref.encoder.stage1 import collate, init_stage1, stage1_backward, stage1_forward
from goirl_ref.model import focal_future

GRID_CHANNELS = (16, 32, 32)    # C_s of the grid head's strided convs: 25 -> 13 -> 7 -> 4 cells


def _focal_gt(scenes, t_f, who):
    gt, ok = focal_future(scenes, t_f)
    if not np.all(ok):
        raise ValueError(f"{who}: every training scene needs a fully observed focal future")
    return gt


# ---------------------------------------------------------------------------------- agent-feature BC

def init_bc(rng, config) -> dict:
    """Agent-feature BC parameters: ``encoder.*`` (a stage-1 encoder) and ``head.*`` (LaneGCN-style
    regression head: a residual block, a linear layer to K * t_f * 2 coordinates and a linear layer to
    K scores). ``config``: a ``model.GoIRLConfig`` (reads ``stage1``, ``stage2.n_modes``, ``stage2.t_f``,
    ``bc_hidden``)."""
    s1, s2 = config.stage1, config.stage2
    params = {f"encoder.{k}": v for k, v in init_stage1(rng, s1).items()}
    parts = {"block": nn.init_residual_block(rng, s1.feature, config.bc_hidden),
             "reg": nn.init_linear(rng, config.bc_hidden, s2.n_modes * s2.t_f * 2),
             "cls": nn.init_linear(rng, config.bc_hidden, s2.n_modes)}
    params.update({f"head.{name}.{k}": v for name, sub in parts.items() for k, v in sub.items()})
    return params


def bc_forward(params: dict, scenes, config):
    """Agent-feature BC forward: (trajectories (B, K, t_f, 2) in metres, p_cls (B, K)), cache.

    ``h = LinearRes(C_A[target])``; ``Y = reshape(W_reg h + b_reg)``; ``P_cls = softmax(W_cls h + b_cls)``."""
    s2 = config.stage2
    batch = collate(scenes)
    outputs1, c_enc = stage1_forward(nn.subparams(params, "encoder"), batch, config.stage1)
    h, c_block = nn.residual_block_forward(outputs1.target_feature, nn.subparams(params, "head.block"))
    flat, c_reg = nn.linear_forward(h, nn.subparams(params, "head.reg"))
    logits, c_cls = nn.linear_forward(h, nn.subparams(params, "head.cls"))
    p_cls, c_soft = nn.softmax_forward(logits)
    trajectories = flat.reshape(len(scenes), s2.n_modes, s2.t_f, 2)
    return (trajectories, p_cls), (c_enc, c_block, c_reg, c_cls, c_soft)


def bc_loss_and_grads(params: dict, scenes, config):
    """WTA loss ``L_T + L_G + 3 L_cls`` (Eq. 12 without the proposal term, ``decoder.loss.wta_loss``)
    and its gradient for every agent-feature BC parameter (head and encoder).

    Backward: ``dY``, ``dP_cls`` from ``wta_loss`` -> softmax -> the two linear layers -> residual
    block -> ``stage1_backward`` of ``target_feature``. Returns (loss, parts, grads)."""
    s2 = config.stage2
    (traj, p_cls), (c_enc, c_block, c_reg, c_cls, c_soft) = bc_forward(params, scenes, config)
    gt = _focal_gt(scenes, s2.t_f, "bc_loss_and_grads")
    loss, parts, d = wta_loss(traj, gt, s2, p_cls=p_cls)
    dlogits = nn.softmax_backward(d["p_cls"], c_soft)
    grads = {}
    dh_reg, g = nn.linear_backward(d["trajectories"].reshape(len(scenes), -1), c_reg)
    nn.accumulate(grads, g, "head.reg")
    dh_cls, g = nn.linear_backward(dlogits, c_cls)
    nn.accumulate(grads, g, "head.cls")
    dfeat, g = nn.residual_block_backward(dh_reg + dh_cls, c_block)
    nn.accumulate(grads, g, "head.block")
    nn.accumulate(grads, stage1_backward({"target_feature": dfeat}, c_enc), "encoder")
    return loss, parts, grads


def bc_predict(params: dict, scenes, config):
    """Agent-feature BC inference: (trajectories (B, K, t_f, 2), p_cls (B, K))."""
    (traj, p_cls), _ = bc_forward(params, scenes, config)
    return traj, p_cls


# ------------------------------------------------------------------------------------------ grid BC

def _halved(size: int, n: int) -> int:
    """``size`` after ``n`` 3x3 / stride-2 / padding-1 convolutions (ceil-halving)."""
    for _ in range(n):
        size = -(-size // 2)
    return size


def init_bc_grid(rng, config, channels=GRID_CHANNELS) -> dict:
    """Grid BC head parameters (module docstring; torch default init). ``config``: a ``model.GoIRLConfig``
    (reads ``stage1.reward_channels`` = F_c, ``stage1.coarse_size``, ``stage1.feature``, ``bc_hidden``,
    ``stage2.n_modes``, ``stage2.t_f``); ``channels``: C_s of the strided convs (S = len)."""
    s1, s2, hidden = config.stage1, config.stage2, config.bc_hidden
    if not channels or min(channels) < 1:
        raise ValueError(f"init_bc_grid: channels must be positive ints, got {channels}")
    params, c_prev = {}, s1.reward_channels
    for s, c in enumerate(channels):
        nn.accumulate(params, nn.init_conv(rng, c_prev, int(c), 3, dims=2), f"down.{s}")
        c_prev = int(c)
    side = _halved(s1.coarse_size, len(channels))
    nn.accumulate(params, nn.init_linear(rng, c_prev * side * side, hidden), "grid")
    nn.accumulate(params, nn.init_residual_block(rng, hidden + s1.feature, hidden), "block")
    nn.accumulate(params, nn.init_linear(rng, hidden, s2.n_modes * s2.t_f * 2), "reg")
    nn.accumulate(params, nn.init_linear(rng, hidden, s2.n_modes), "cls")
    return params


class GridBCCache(NamedTuple):
    stages: list          # per strided conv: (conv cache, relu cache)
    grid_shape: tuple     # (B, C_S, h_S, w_S) before flatten
    grid: tuple           # linear cache of W_g
    grid_relu: tuple
    n_grid: int           # H_bc: the first columns of the residual block's input are g
    block: tuple
    reg: tuple
    cls: tuple
    soft: tuple


def bc_grid_forward(params: dict, s1out: dict, config):
    """Grid BC forward on frozen stage-1 outputs (module docstring). Backward: ``bc_grid_backward``.

    Inputs: params (``init_bc_grid`` keys); s1out a dict with ``C_coarse`` (B, F_c, h, w) and
    ``target_feature`` (B, F) (``Stage1Memo.rows`` / ``model.stage1_outputs``); config a GoIRLConfig.
    Returns: ((trajectories (B, K, t_f, 2), p_cls (B, K)), GridBCCache).
    """
    s1, s2 = config.stage1, config.stage2
    for key in ("C_coarse", "target_feature"):
        if key not in s1out:
            raise ValueError(f"bc_grid_forward: the stage-1 outputs have no '{key}'")
    x = nn.as_float(s1out["C_coarse"])
    feat = nn.as_float(s1out["target_feature"])
    n = len(x)
    if x.shape[1:] != (s1.reward_channels, s1.coarse_size, s1.coarse_size):
        raise ValueError(f"bc_grid_forward: C_coarse must be (B, F_c, h, w) = (B, {s1.reward_channels}, "
                         f"{s1.coarse_size}, {s1.coarse_size}), got {x.shape}")
    if feat.shape != (n, s1.feature):
        raise ValueError(f"bc_grid_forward: target_feature must be (B, F) = ({n}, {s1.feature}), got {feat.shape}")
    nn.check_finite("bc_grid_forward C_coarse", x)
    nn.check_finite("bc_grid_forward target_feature", feat)
    n_down = len({k.split(".")[1] for k in params if k.startswith("down.")})
    stages = []
    for s in range(n_down):
        x, conv = nn.conv2d_forward(x, nn.subparams(params, f"down.{s}"), stride=2, padding=1)
        x, relu = nn.relu_forward(x)
        stages.append((conv, relu))
    g, c_grid = nn.linear_forward(x.reshape(n, -1), nn.subparams(params, "grid"))          # B, H_bc
    g, c_grid_relu = nn.relu_forward(g)
    h, c_block = nn.residual_block_forward(np.concatenate([g, feat.astype(g.dtype)], axis=1),
                                           nn.subparams(params, "block"))
    flat, c_reg = nn.linear_forward(h, nn.subparams(params, "reg"))
    logits, c_cls = nn.linear_forward(h, nn.subparams(params, "cls"))
    p_cls, c_soft = nn.softmax_forward(logits)
    trajectories = flat.reshape(n, s2.n_modes, s2.t_f, 2)
    cache = GridBCCache(stages, x.shape, c_grid, c_grid_relu, g.shape[1], c_block, c_reg, c_cls, c_soft)
    return (trajectories, p_cls), cache


def bc_grid_backward(d_trajectories, d_p_cls, cache: GridBCCache) -> dict:
    """Gradients of (trajectories (B, K, t_f, 2), p_cls (B, K)) -> grads with the keys of ``init_bc_grid``
    (stage 1 is frozen: no gradient leaves the head)."""
    grads = {}
    n = cache.grid_shape[0]
    dh, g = nn.linear_backward(np.reshape(d_trajectories, (n, -1)), cache.reg)
    nn.accumulate(grads, g, "reg")
    dh_cls, g = nn.linear_backward(nn.softmax_backward(d_p_cls, cache.soft), cache.cls)
    nn.accumulate(grads, g, "cls")
    dcat, g = nn.residual_block_backward(dh + dh_cls, cache.block)
    nn.accumulate(grads, g, "block")
    dg = nn.relu_backward(dcat[:, :cache.n_grid], cache.grid_relu)
    dx, g = nn.linear_backward(dg, cache.grid)
    nn.accumulate(grads, g, "grid")
    dx = dx.reshape(cache.grid_shape)
    for s in range(len(cache.stages) - 1, -1, -1):
        conv, relu = cache.stages[s]
        dx, g = nn.conv2d_backward(nn.relu_backward(dx, relu), conv)
        nn.accumulate(grads, g, f"down.{s}")
    return grads


def bc_grid_loss_and_grads(params: dict, s1out: dict, gt, config):
    """WTA loss ``L_T + L_G + 3 L_cls`` (Eq. 12 without the proposal term) of the grid BC on frozen
    stage-1 outputs ``s1out`` and ground truth ``gt`` (B, t_f, 2); returns (loss, parts, grads)."""
    (traj, p_cls), cache = bc_grid_forward(params, s1out, config)
    loss, parts, d = wta_loss(traj, gt, config.stage2, p_cls=p_cls)
    return loss, parts, bc_grid_backward(d["trajectories"], d["p_cls"], cache)


def bc_grid_predict(params: dict, s1out: dict, config):
    """Grid BC inference: (trajectories (B, K, t_f, 2), p_cls (B, K))."""
    (traj, p_cls), _ = bc_grid_forward(params, s1out, config)
    return traj, p_cls
