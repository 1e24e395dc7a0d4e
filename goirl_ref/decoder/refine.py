"""Fine-scale refinement: offsets, classification and probability fusion (Sec. 3.5, Eq. 10-11).

For each of the K modes ``\\bar Y_k (t_f, 2)`` the complete trajectory ``Z_k = [X, \\bar Y_k]``
(history ``X (T_obs, 2)`` then the mode, ``T = T_obs + t_f`` points, agent frame) is encoded as

    g_k = (1/T) sum_t C_fine(Z_{k,t})                    bilinear gather (``decoder.bilinear``) + GAP
    u_k = MLP_loc(vec(Z_k) / s)                          location embedding, s = position_scale
    z_k = ResBlocks([g_k ++ a ++ u_k])                   a = target-agent feature, LaneGCN LinearRes
    Delta Y_k = reshape(W_reg z_k + b_reg)  (t_f, 2)     regression head (metres)
    P_cls = softmax_k(w_cls . z_k + b_cls)               classification head
    Eq. (10)  Y_k = \\bar Y_k + Delta Y_k
    Eq. (11)  P(Y_k) = P_cls(k) P_mcmc(k) / sum_j P_cls(j) P_mcmc(j)

The refinement input is not detached: ``\\bar Y_k`` reaches ``Y_k`` directly, through the bilinear
weights of the gathered features and through the location MLP. Backward:

    d\\bar Y_k = dY_k + [dZ_k]_{T_obs:}    with dZ = bilinear^T(dg / T) + MLP_loc^T(du) / s
    dDelta Y = dY;  dz = W_reg^T dDelta Y + w_cls dlogit;  dlogit = softmax^T(dP_cls)

Fusion backward (``q = P_cls P_mcmc``, ``S = sum q``, ``P = q / S``):
``dq = (dP - sum_j dP_j P_j) / S``, ``dP_cls = dq P_mcmc``, ``dP_mcmc = dq P_cls``.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from goirl_ref import nn
from goirl_ref.decoder.bilinear import bilinear_sample_backward, bilinear_sample_forward
from goirl_ref.nn import as_float


class RefineCache(NamedTuple):
    bilinear: tuple
    loc: tuple
    blocks: tuple           # residual-block caches
    reg: tuple
    cls: tuple
    softmax: tuple
    shape: tuple            # (B, K, T_obs, t_f, F_d, F)
    position_scale: float


def init_refine(rng, f_fine, f_agent, n_points, t_f, d_loc, d_refine, n_blocks):
    """Parameters: ``loc.*`` (``nn.init_mlp(2 n_points -> d_loc -> d_loc)``, n_points = T_obs + t_f),
    ``blocks.{j}.*`` (``nn.init_residual_block``; block 0: F_d + F + d_loc -> d_refine, then
    d_refine -> d_refine), ``reg.{weight, bias}`` (d_refine -> 2 t_f), ``cls.{weight, bias}`` (d_refine -> 1)."""
    params = {f"loc.{k}": v for k, v in nn.init_mlp(rng, 2 * n_points, d_loc, d_loc).items()}
    f_in = f_fine + f_agent + d_loc
    for j in range(n_blocks):
        params.update({f"blocks.{j}.{k}": v for k, v in nn.init_residual_block(rng, f_in, d_refine).items()})
        f_in = d_refine
    params.update({f"reg.{k}": v for k, v in nn.init_linear(rng, f_in, 2 * t_f).items()})
    params.update({f"cls.{k}": v for k, v in nn.init_linear(rng, f_in, 1).items()})
    return params


def refine_forward(modes, history, fine_features, fine_grid, agent_feature, params, *, n_blocks,
                   position_scale):
    """Eq. (10) ``Y_k = \\bar Y_k + Delta Y_k``: offsets and classification probabilities for the K modes
    (module docstring; backward: ``refine_backward``).

    Inputs:
        modes: (B, K, t_f, 2) proposals ``\\bar Y``; history: (B, T_obs, 2) focal history ``X``.
        fine_features: (B, F_d, H_f, W_f) ``C_fine`` on ``fine_grid``; agent_feature: (B, F).
    Returns:
        ((trajectories Y (B, K, t_f, 2), offsets (B, K, t_f, 2), p_cls (B, K)), cache).
    """
    modes = as_float(modes)                                     # float32 stays float32 (Stage2Config.dtype)
    history = as_float(history).astype(modes.dtype, copy=False)
    agent_feature = as_float(agent_feature).astype(modes.dtype, copy=False)
    b_, k_, t_f, _ = modes.shape
    if history.ndim != 3 or history.shape[0] != b_ or history.shape[2] != 2:
        raise ValueError(f"refine_forward: history must be (B={b_}, T_obs, 2), got {history.shape}")
    t_obs = history.shape[1]
    complete = np.concatenate([np.broadcast_to(history[:, None], (b_, k_, t_obs, 2)), modes], axis=2)
    n_pts = t_obs + t_f
    gathered, c_bil = bilinear_sample_forward(fine_features, complete.reshape(b_, k_ * n_pts, 2), fine_grid)
    f_d = gathered.shape[-1]
    pooled = gathered.reshape(b_ * k_, n_pts, f_d).mean(axis=1)                      # B*K, F_d
    loc, c_loc = nn.mlp_forward(complete.reshape(b_ * k_, 2 * n_pts) / position_scale,
                                nn.subparams(params, "loc"))                          # B*K, d_loc
    agent = np.repeat(agent_feature, k_, axis=0)                                      # B*K, F
    z = np.concatenate([pooled, agent, loc], axis=1)
    c_blocks = []
    for j in range(n_blocks):
        z, c = nn.residual_block_forward(z, nn.subparams(params, f"blocks.{j}"))
        c_blocks.append(c)
    offsets, c_reg = nn.linear_forward(z, nn.subparams(params, "reg"))                # B*K, 2 t_f
    logits, c_cls = nn.linear_forward(z, nn.subparams(params, "cls"))                 # B*K, 1
    p_cls, c_sm = nn.softmax_forward(logits.reshape(b_, k_), axis=-1)
    offsets = offsets.reshape(b_, k_, t_f, 2)
    cache = RefineCache(c_bil, c_loc, tuple(c_blocks), c_reg, c_cls, c_sm,
                        (b_, k_, t_obs, t_f, f_d, agent_feature.shape[1]), float(position_scale))
    return (modes + offsets, offsets, p_cls), cache


def refine_backward(dtrajectories, dp_cls, cache: RefineCache):
    """Backward of ``refine_forward``.

    Inputs: dtrajectories (B, K, t_f, 2), dp_cls (B, K).
    Returns: (dmodes (B, K, t_f, 2), grads, dhistory (B, T_obs, 2), dfine_features, dagent_feature (B, F)).
    """
    b_, k_, t_obs, t_f, f_d, f_a = cache.shape
    n_pts = t_obs + t_f
    dtrajectories = as_float(dtrajectories)
    grads = {}
    dlogits = nn.softmax_backward(as_float(dp_cls), cache.softmax).reshape(b_ * k_, 1)
    dz_cls, g_cls = nn.linear_backward(dlogits, cache.cls)
    dz_reg, g_reg = nn.linear_backward(dtrajectories.reshape(b_ * k_, 2 * t_f), cache.reg)
    nn.accumulate(grads, g_cls, "cls")
    nn.accumulate(grads, g_reg, "reg")
    dz = dz_cls + dz_reg
    for j in reversed(range(len(cache.blocks))):
        dz, g = nn.residual_block_backward(dz, cache.blocks[j])
        nn.accumulate(grads, g, f"blocks.{j}")
    dpooled, dagent, dloc = dz[:, :f_d], dz[:, f_d:f_d + f_a], dz[:, f_d + f_a:]
    dflat, g_loc = nn.mlp_backward(dloc, cache.loc)
    nn.accumulate(grads, g_loc, "loc")
    dgathered = np.repeat(dpooled[:, None, :] / n_pts, n_pts, axis=1).reshape(b_, k_ * n_pts, f_d)
    dfine, dpoints = bilinear_sample_backward(dgathered, cache.bilinear)
    dcomplete = dpoints.reshape(b_, k_, n_pts, 2) + dflat.reshape(b_, k_, n_pts, 2) / cache.position_scale
    dmodes = dtrajectories + dcomplete[:, :, t_obs:]
    dhistory = dcomplete[:, :, :t_obs].sum(axis=1)
    dagent = dagent.reshape(b_, k_, f_a).sum(axis=1)
    return dmodes, grads, dhistory, dfine, dagent


class FusionCache(NamedTuple):
    p_cls: np.ndarray
    p_mcmc: np.ndarray
    p: np.ndarray
    total: np.ndarray       # (B, 1) sum_j P_cls(j) P_mcmc(j)


def fuse_probabilities_forward(p_cls, p_mcmc):
    """Eq. (11): ``P(k) = P_cls(k) P_mcmc(k) / sum_j P_cls(j) P_mcmc(j)``; (B, K), (B, K) -> (B, K).

    ``P_mcmc > 0`` for every mode (``decoder.cluster``) and ``P_cls > 0`` (softmax), so the sum is
    positive; a zero sum (impossible from this pipeline) raises ValueError instead of dividing by 0.
    """
    p_cls = as_float(p_cls)
    p_mcmc = as_float(p_mcmc).astype(p_cls.dtype, copy=False)
    if p_cls.shape != p_mcmc.shape or p_cls.ndim != 2:
        raise ValueError(f"fuse_probabilities: p_cls {p_cls.shape} and p_mcmc {p_mcmc.shape} must both be (B, K)")
    q = p_cls * p_mcmc
    total = q.sum(axis=1, keepdims=True)
    if not np.all(total > 0):
        raise ValueError("fuse_probabilities: sum_k P_cls P_mcmc is 0 (or NaN) for some scene")
    p = q / total
    return p, FusionCache(p_cls, p_mcmc, p, total)


def fuse_probabilities_backward(dp, cache: FusionCache):
    """(B, K) -> (dp_cls (B, K), dp_mcmc (B, K)); see the module docstring."""
    dp = as_float(dp)
    dq = (dp - np.sum(dp * cache.p, axis=1, keepdims=True)) / cache.total
    return dq * cache.p_mcmc, dq * cache.p_cls
