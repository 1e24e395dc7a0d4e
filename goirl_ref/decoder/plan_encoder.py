"""Plan encoder: state embeddings along each sampled plan and a masked BiGRU (Sec. 3.5, Eq. 5).

For every state ``s_i`` of a plan ``tau = [s_1 .. s_M]`` (a coarse-grid cell) the decoder reads the
coarse context feature, the reward and the cell location, embeds each with its own MLP and concatenates:

    Eq. (5)  e(s_i) = f_1(C_coarse(s_i)) ++ f_2(R(s_i)) ++ f_3(I(s_i))

``I(s)`` is the cell centre ``(x, y)`` in metres divided by ``position_scale`` (the grid half-width,
50 m in the paper, so ``I`` lies in [-1, 1]). Each ``f_j`` is ``goirl_ref.nn.mlp`` (Linear -> LayerNorm
-> ReLU -> Linear). The ``H`` embeddings of a plan go through a bidirectional GRU with the plan's
validity mask (states after the plan's end are skipped, docs/design.md "The MaxEnt IRL core": the padding repeats the
last cell), giving the plan feature ``E(tau) (H, 2h)`` (forward || backward halves, zero rows at
padded steps) and the final states ``(2h,)``.

Backward: BiGRU backward gives ``de``; it splits into the three MLP inputs' gradients; the gathers
scatter-add into the maps (``goirl_ref.nn.gather``): ``dC_coarse[b, :, cell] += sum over plan states in
that cell``, likewise ``dR``; ``I`` is constant.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from goirl_ref import nn
from goirl_ref.nn import as_float


class PlanEncoderCache(NamedTuple):
    gather_coarse: tuple     # nn.gather cache of C_coarse
    gather_reward: tuple     # nn.gather cache of R
    mlp_coarse: tuple
    mlp_reward: tuple
    mlp_loc: tuple
    bigru: tuple
    widths: tuple            # (d_coarse, d_reward, d_loc) output widths of f_1, f_2, f_3
    shape: tuple             # (B, L, H)
    map_shape: tuple         # (B, F_c, H_g, W_g)


def plan_mask(plan_lengths, horizon) -> np.ndarray:
    """(B, L) int lengths -> (B, L, horizon) bool, True for the first ``length`` states of each plan."""
    return np.arange(horizon) < np.asarray(plan_lengths)[..., None]


def check_plans(plan_cells, plan_lengths, grid, where="plan_encoder"):
    """Validate ``sample_plans`` output against the coarse grid; raises ValueError naming the field."""
    plan_cells = np.asarray(plan_cells)
    plan_lengths = np.asarray(plan_lengths)
    if plan_cells.ndim != 4 or plan_cells.shape[-1] != 2 or plan_cells.dtype.kind not in "iu":
        raise ValueError(f"{where}: plan_cells must be int (B, L, horizon, 2), got {plan_cells.dtype} "
                         f"{plan_cells.shape}")
    if plan_lengths.shape != plan_cells.shape[:2] or plan_lengths.dtype.kind not in "iu":
        raise ValueError(f"{where}: plan_lengths must be int (B, L) = {plan_cells.shape[:2]}, got "
                         f"{plan_lengths.dtype} {plan_lengths.shape}")
    if np.any(plan_lengths < 1) or np.any(plan_lengths > plan_cells.shape[2]):
        raise ValueError(f"{where}: plan_lengths must lie in [1, horizon={plan_cells.shape[2]}]")
    if not np.all(grid.inside(plan_cells)):
        raise ValueError(f"{where}: plan_cells hold cells outside the {grid.height} x {grid.width} coarse grid")
    return plan_cells, plan_lengths


def init_plan_encoder(rng, f_coarse, d_coarse, d_reward, d_loc, hidden):
    """Parameters: ``f_coarse.*`` (F_c -> d_coarse), ``f_reward.*`` (1 -> d_reward), ``f_loc.*``
    (2 -> d_loc), each ``nn.init_mlp`` with hidden width = output width, and ``bigru.*``
    (``nn.init_bigru(d_coarse + d_reward + d_loc, hidden)``, torch nn.GRU names)."""
    params = {}
    for name, sub in (("f_coarse", nn.init_mlp(rng, f_coarse, d_coarse, d_coarse)),
                      ("f_reward", nn.init_mlp(rng, 1, d_reward, d_reward)),
                      ("f_loc", nn.init_mlp(rng, 2, d_loc, d_loc)),
                      ("bigru", nn.init_bigru(rng, d_coarse + d_reward + d_loc, hidden))):
        params.update({f"{name}.{k}": v for k, v in sub.items()})
    return params


def state_rows(plan_cells, plan_lengths, coarse_features, reward, grid):
    """Validated plans and maps, the maps as rows, and where each plan state reads them.

    Returns (plan_cells (B, L, H, 2), plan_lengths (B, L), coarse_rows (B*H_g*W_g, F_c) ``C_coarse`` one row
    per cell, reward (B, H_g, W_g) in the features' dtype, index (B*L*H,) the flat row ``b H_g W_g + row W_g
    + col`` of every plan state). ValueError naming the field for a bad shape."""
    plan_cells, plan_lengths = check_plans(plan_cells, plan_lengths, grid)
    coarse_features = as_float(coarse_features)                 # float32 stays float32 (Stage2Config.dtype)
    reward = as_float(reward).astype(coarse_features.dtype, copy=False)
    b_ = plan_cells.shape[0]
    if coarse_features.ndim != 4 or coarse_features.shape[0] != b_ or coarse_features.shape[2:] != grid.shape:
        raise ValueError(f"plan_encoder: coarse_features must be (B={b_}, F_c, {grid.height}, {grid.width}), "
                         f"got {coarse_features.shape}")
    if reward.shape != (b_,) + grid.shape:
        raise ValueError(f"plan_encoder: reward must be (B={b_}, {grid.height}, {grid.width}), got {reward.shape}")
    hw = grid.height * grid.width
    index = (np.arange(b_)[:, None, None] * hw + plan_cells[..., 0] * grid.width
             + plan_cells[..., 1]).reshape(-1)                                     # B*L*H
    coarse_rows = coarse_features.transpose(0, 2, 3, 1).reshape(b_ * hw, coarse_features.shape[1])
    return plan_cells, plan_lengths, coarse_rows, reward, index


def plan_encoder_forward(plan_cells, plan_lengths, coarse_features, reward, grid, params, position_scale):
    """Eq. (5) state embeddings + masked BiGRU -> the plan features ``E(tau)``.

    Inputs:
        plan_cells: (B, L, H, 2) int coarse cells (row, col), ``sample_plans`` output.
        plan_lengths: (B, L) int in [1, H].
        coarse_features: (B, F_c, H_g, W_g) ``C_coarse``; reward: (B, H_g, W_g) ``R``.
        grid: the coarse ``Grid``; params: see ``init_plan_encoder``; position_scale: metres -> I(s).
    Returns:
        ((plan_features (B*L, H, 2h), final_states (B*L, 2h), mask (B*L, H) bool), cache).
        Plans are flattened scene-major: row ``b * L + l`` is plan ``l`` of scene ``b``.
    """
    plan_cells, plan_lengths, coarse_rows, reward, index = state_rows(plan_cells, plan_lengths, coarse_features,
                                                                      reward, grid)
    b_, l_, h_, _ = plan_cells.shape
    f_c, hw = coarse_rows.shape[1], grid.height * grid.width
    c_state, g_coarse = nn.gather_forward(coarse_rows, index)                      # B*L*H, F_c
    r_state, g_reward = nn.gather_forward(reward.reshape(b_ * hw, 1), index)       # B*L*H, 1
    loc = (grid.center_of(plan_cells).reshape(-1, 2) / position_scale).astype(coarse_rows.dtype)      # B*L*H, 2
    e1, m1 = nn.mlp_forward(c_state, nn.subparams(params, "f_coarse"))
    e2, m2 = nn.mlp_forward(r_state, nn.subparams(params, "f_reward"))
    e3, m3 = nn.mlp_forward(loc, nn.subparams(params, "f_loc"))
    embedding = np.concatenate([e1, e2, e3], axis=-1).reshape(b_ * l_, h_, -1)   # B*L, H, d_e
    mask = plan_mask(plan_lengths, h_).reshape(b_ * l_, h_)
    plan_features, final_states, g_bigru = nn.bigru_forward(embedding, mask, nn.subparams(params, "bigru"))
    cache = PlanEncoderCache(g_coarse, g_reward, m1, m2, m3, g_bigru,
                             (e1.shape[-1], e2.shape[-1], e3.shape[-1]), (b_, l_, h_),
                             (b_, f_c) + grid.shape)
    return (plan_features, final_states, mask), cache


def plan_encoder_backward(dplan_features, dfinal_states, cache: PlanEncoderCache):
    """Backward of ``plan_encoder_forward``.

    Inputs: dplan_features (B*L, H, 2h), dfinal_states (B*L, 2h) (zeros if unused).
    Returns: (grads (keys of params), dcoarse_features (B, F_c, H_g, W_g), dreward (B, H_g, W_g)).
    """
    b_, l_, h_ = cache.shape
    _, f_c, hg, wg = cache.map_shape
    dembedding, grads_bigru = nn.bigru_backward(dplan_features, dfinal_states, cache.bigru)
    de = dembedding.reshape(b_ * l_ * h_, -1)
    w1, w2, _ = cache.widths
    dc_state, g1 = nn.mlp_backward(de[:, :w1], cache.mlp_coarse)
    dr_state, g2 = nn.mlp_backward(de[:, w1:w1 + w2], cache.mlp_reward)
    _, g3 = nn.mlp_backward(de[:, w1 + w2:], cache.mlp_loc)                        # I(s) is constant
    dcoarse_rows = nn.gather_backward(dc_state, cache.gather_coarse)               # B*Hg*Wg, F_c
    dreward_rows = nn.gather_backward(dr_state, cache.gather_reward)               # B*Hg*Wg, 1
    grads = {}
    for name, g in (("f_coarse", g1), ("f_reward", g2), ("f_loc", g3), ("bigru", grads_bigru)):
        grads.update({f"{name}.{k}": v for k, v in g.items()})
    dcoarse = dcoarse_rows.reshape(b_, hg, wg, f_c).transpose(0, 3, 1, 2)
    return grads, np.ascontiguousarray(dcoarse), dreward_rows.reshape(b_, hg, wg)
