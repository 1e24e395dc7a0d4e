"""Stage-2 inference: ``stage2_predict(params, inputs, config)`` is ``stage2_forward(params, inputs, config)[0]``
without what only the backward reads (``predict``, every evaluation: L = 600 plans per scene).

``stage2_forward`` keeps, for ``stage2_backward``, the state entering every step of the plan encoder's BiGRU
and every gate (``nn.gru_forward``'s cache), and the attention's ``tanh`` array with zeros written at the
masked steps at each of the n + 1 decoder steps. This module reuses ``stage2``'s steps and ops and replaces
two of them with forms that keep nothing for a backward:

* plan features (Eq. 5, ``_plan_features``). float64 runs the readable ops' arithmetic in the same order,
  every GEMM on the same rows (a GEMM on fewer rows can round a row differently): the outputs are the
  bits of ``stage2_forward`` (tests/test_decoder_inference.py). float32, which promises no bits, computes
  as torch's packed GRU does (``_bigru_live``): the state MLPs ``f_1, f_2, f_3`` and both GRUs'
  input projections once per visited coarse cell (they read the cell only; 600 plans of up to 25 states
  visit at most the grid's 625 cells), the plans sorted by length so the rows still running at step t are
  a prefix and ``h W_hh^T`` runs on those rows alone, the reverse direction from each plan's last state.
* the decoder's attention (Eq. 7, ``_attention``): the keys' half of the scores at the valid steps is
  gathered once for the n + 1 steps and ``tanh`` runs there only; float32 also takes the scores and the
  key projection at the valid steps only.

Everything else (plan anchors, Bezier curves, K-means, cluster means, refinement, fusion) is ``stage2``'s
own code.
"""
from __future__ import annotations

import numpy as np

from goirl_ref import nn
from goirl_ref.decoder.bezier import bezier_forward
from goirl_ref.decoder.cluster import cluster_mean_forward
from goirl_ref.decoder.plan_encoder import plan_mask, state_rows
from goirl_ref.decoder.proposal import n_points_of, proposal_forward
from goirl_ref.decoder.stage2 import (Stage2Config, Stage2Inputs, Stage2Outputs, _anchor_plans, _cast,
                                      _kmeans_assignments, _refine_and_fuse, check_inputs)
from goirl_ref.nn.activations import tanh
from goirl_ref.nn.attention import masked_softmax
from goirl_ref.nn.rnn import _input_bias, _recurrent_step


def live_rows_of(dtype) -> bool:
    """Whether inference in ``dtype`` multiplies the live rows only: float32 yes; float64 keeps every GEMM on
    the rows of the readable forward, so its predictions are the bits of ``stage2_forward``."""
    return np.dtype(dtype) != np.float64


def stage2_predict(params, inputs: Stage2Inputs, config: Stage2Config, assignments=None) -> Stage2Outputs:
    """``stage2_forward(params, inputs, config, assignments=assignments)[0]`` (deterministic K-means seed,
    what ``predict`` and the evaluation run): the same bits in float64, float32 within its rounding.
    Returns Stage2Outputs (no cache: nothing here can be differentiated)."""
    check_inputs(params, inputs, config)
    c = config
    params, inputs = _cast(params, inputs, np.dtype(c.dtype))
    live = live_rows_of(c.dtype)
    n_points = n_points_of(c.n_bezier, c.t_f, c.bezier)
    cells, lengths = np.asarray(inputs.plan_cells), np.asarray(inputs.plan_lengths)
    plan_features, mask = _plan_features(cells, lengths, inputs, nn.subparams(params, "plan_encoder"), c, live)
    anchors = _anchor_plans(cells, lengths, inputs.coarse_grid, n_points, c)
    proposals, points = _proposals(plan_features, mask, inputs.agent_feature, nn.subparams(params, "proposal"),
                                   c, n_points, anchors, live)
    nn.check_finite("stage2 proposals", proposals)
    if assignments is None:
        assignments = _kmeans_assignments(proposals, c, None, training=False)
    (modes, p_mcmc), _ = cluster_mean_forward(proposals, assignments, c.n_modes)
    (trajectories, offsets, p_cls, p), _, _ = _refine_and_fuse(modes, p_mcmc, inputs, params, c)
    nn.check_finite("stage2 trajectories", trajectories)
    return Stage2Outputs(proposals, points, np.asarray(assignments), modes, p_mcmc, offsets, trajectories, p_cls, p)


def predict(params, inputs: Stage2Inputs, config: Stage2Config) -> Stage2Outputs:
    """Inference (L = ``config.n_plans_eval`` plans in the paper): ``stage2_predict`` with the deterministic
    K-means seed, i.e. ``stage2_forward(params, inputs, config)[0]``."""
    return stage2_predict(params, inputs, config)


# ------------------------------------------------------------------------------------ plan features

def _plan_features(cells, lengths, inputs: Stage2Inputs, params, config: Stage2Config, live: bool):
    """Eq. (5) + BiGRU -> (plan_features (N, H, 2h) with zero rows at padded steps, mask (N, H) bool), N = B L
    scene-major, as ``plan_encoder_forward``'s first and third outputs."""
    cells, lengths, coarse_rows, reward, index = state_rows(cells, lengths, inputs.coarse_features, inputs.reward,
                                                            inputs.coarse_grid)
    n_plans, horizon = cells.shape[0] * cells.shape[1], cells.shape[2]
    mask = plan_mask(lengths, horizon).reshape(n_plans, horizon)
    grid = inputs.coarse_grid
    if live:
        cell_rows, inverse = np.unique(index, return_inverse=True)             # U visited cells
        cell_of = np.stack(np.divmod(cell_rows % (grid.height * grid.width), grid.width), axis=-1)
        embedding = _state_embeddings(coarse_rows[cell_rows], reward.reshape(-1, 1)[cell_rows],
                                      grid.center_of(cell_of), params, config.position_scale)   # U, d_e
        return _bigru_live(embedding, inverse.reshape(n_plans, horizon), lengths.reshape(-1), params), mask
    embedding = _state_embeddings(coarse_rows[index], reward.reshape(-1, 1)[index],
                                  grid.center_of(cells).reshape(-1, 2), params, config.position_scale)
    embedding = embedding.reshape(n_plans, horizon, -1)
    bigru = nn.subparams(params, "bigru")
    forward = _gru_exact(embedding, mask, _direction(bigru, ""))
    backward = _gru_exact(embedding[:, ::-1], mask[:, ::-1], _direction(bigru, "_reverse"))
    return np.concatenate([forward, backward[:, ::-1]], axis=2), mask


def _state_embeddings(coarse, reward, centres, params, position_scale):
    """``e(s) = [f_1(C_coarse(s)), f_2(R(s)), f_3(I(s))]`` (R, d_e) of R states: coarse (R, F_c), reward (R, 1),
    centres (R, 2) metres (float64, divided by ``position_scale`` then cast, as ``plan_encoder_forward``)."""
    loc = (centres / position_scale).astype(coarse.dtype)
    parts = [nn.mlp_forward(x, nn.subparams(params, name))[0]
             for x, name in ((coarse, "f_coarse"), (reward, "f_reward"), (loc, "f_loc"))]
    return np.concatenate(parts, axis=-1)


def _direction(bigru, suffix):
    """One direction's GRU parameters (weight_ih, weight_hh, bias_ih, bias_hh) from the BiGRU's torch keys."""
    return tuple(bigru[f"{k}_l0{suffix}"] for k in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"))


def _gru_exact(x, mask, weights):
    """``nn.gru_forward(x, mask, 0, ...)``'s outputs (N, T, H) (zeros at masked steps) with its arithmetic,
    order and GEMM rows, keeping no state or gate for a backward. x (N, T, F), mask (N, T) bool."""
    w_ih, w_hh, b_ih, b_hh = weights
    n_rows, n_steps, f_in = x.shape
    hidden = w_hh.shape[1]
    x = np.where(mask.T[..., None], x.transpose(1, 0, 2), 0.0).astype(x.dtype, copy=False)      # T, N, F
    gi = (x.reshape(-1, f_in) @ w_ih.T + _input_bias(b_ih, b_hh)).reshape(n_steps, n_rows, -1)
    b_hn = b_hh[2 * hidden:]
    outputs = np.zeros((n_steps, n_rows, hidden), dtype=x.dtype)
    h = np.zeros((n_rows, hidden), dtype=x.dtype)                       # the state, updated in place
    gates = tuple(np.empty_like(h) for _ in range(4))                   # scratch for r, z, n, hn
    for t in range(n_steps):
        rows = np.flatnonzero(mask[:, t])
        if rows.size == n_rows:
            _recurrent_step(gi[t], h, w_hh, b_hn, out=gates, h_new=h)   # h' written over h, after h W_hh^T
            outputs[t] = h
        elif rows.size:
            h_rows = _recurrent_step(gi[t, rows], h, w_hh, b_hn, rows=rows,
                                     out=tuple(g[:rows.size] for g in gates))[0]
            h[rows] = h_rows
            outputs[t, rows] = h_rows
    return outputs.transpose(1, 0, 2)


def _bigru_live(cell_embedding, state_cell, lengths, params):
    """The BiGRU on the live rows only (float32): plan features (N, T, 2h), zeros at padded steps.

    cell_embedding (U, d_e) ``e(s)`` of each visited cell; state_cell (N, T) int, the cell (row of
    ``cell_embedding``) of each plan state; lengths (N,) >= 1. Both directions' input projections run once
    per cell. The plans run longest first, so at step t the rows still running are the first ``n_t``;
    the forward direction reads state t of each, the reverse direction state ``length - 1 - t``.
    """
    n_rows, n_steps = state_cell.shape
    order = np.argsort(-lengths, kind="stable")
    by_length = lengths[order]
    n_live = np.count_nonzero(by_length[:, None] > np.arange(n_steps), axis=0)          # T, non-increasing
    bigru = nn.subparams(params, "bigru")
    hidden = bigru["weight_hh_l0"].shape[1]
    out = np.zeros((n_rows, n_steps, 2 * hidden), dtype=cell_embedding.dtype)
    for half, suffix in enumerate(("", "_reverse")):
        w_ih, w_hh, b_ih, b_hh = _direction(bigru, suffix)
        gi_cells = cell_embedding @ w_ih.T + _input_bias(b_ih, b_hh)                    # U, 3H
        h = np.zeros((n_rows, hidden), dtype=cell_embedding.dtype)
        gates = tuple(np.empty_like(h) for _ in range(4))
        for t in range(n_steps):
            n = n_live[t]
            if n == 0:
                break
            rows = order[:n]
            step = np.full(n, t) if half == 0 else by_length[:n] - 1 - t                # the state each row reads
            h_live = h[:n]
            _recurrent_step(gi_cells[state_cell[rows, step]], h_live, w_hh, b_hh[2 * hidden:],
                            out=tuple(g[:n] for g in gates), h_new=h_live)
            out[rows, step, half * hidden:(half + 1) * hidden] = h_live
    return out


# ------------------------------------------------------------------------------------ proposals

def _proposals(plan_features, mask, agent_feature, params, config: Stage2Config, n_points, anchors, live: bool):
    """Eq. (6)-(9) -> (proposals (B, L, t_f, 2), points (B, L, n_points, 2)), as ``proposal_forward``'s outputs:
    the same recurrence (``h_0``, attention, GRU cell, ``phi``, anchors, Bezier) with ``_attention``.
    ``recurrent=False`` (no attention) is ``proposal_forward`` itself."""
    c = config
    if not c.recurrent:
        return proposal_forward(plan_features, mask, agent_feature, params, n_points=n_points, t_f=c.t_f,
                                bezier=c.bezier, recurrent=False, position_scale=c.position_scale,
                                anchors=anchors)[0]
    dt = plan_features.dtype
    n_rows = plan_features.shape[0]
    b_ = agent_feature.shape[0]
    h = np.repeat(nn.linear_forward(agent_feature, nn.subparams(params, "h0"))[0], n_rows // b_, axis=0)
    p_att, p_gru, p_phi = (nn.subparams(params, k) for k in ("attention", "gru", "phi"))
    attend = _attention(plan_features, mask, nn.cast_params(p_att, dt), live)
    prev = np.zeros((n_rows, 2), dtype=dt)
    points = []
    for i in range(n_points):
        x = [attend(h), prev / c.position_scale] + ([] if anchors is None else [anchors[:, i] / c.position_scale])
        h = nn.gru_cell_forward(np.concatenate(x, axis=1), h, p_gru)[0]
        prev = nn.mlp_forward(h, p_phi, norm=None)[0]
        if anchors is not None:
            prev = prev + anchors[:, i]
        points.append(prev)
    points = np.stack(points, axis=1)
    trajectory = bezier_forward(points, c.t_f)[0] if c.bezier else points
    return trajectory.reshape(b_, -1, c.t_f, 2), points.reshape(b_, -1, n_points, 2)


def _attention(keys, mask, params, live: bool):
    """``Att(E(tau), .)`` of ``nn.additive_attention_forward`` with the keys fixed: returns ``attend(query)``
    -> context (N, D). keys (N, T, D) with zeros at masked steps (the BiGRU's outputs), mask (N, T).

    float64 projects the keys as ``nn.project_keys`` (every row) and forms the scores from a dense (N, T, A)
    ``tanh`` array whose masked steps stay 0, as the readable op does, so the scores are its bits; float32
    projects the valid steps' keys only and takes their scores as one product."""
    live_steps = np.flatnonzero(mask.ravel())                           # valid steps, plan-major
    counts = mask.sum(axis=1)                                           # valid steps per plan
    if live:
        key_live = keys.reshape(-1, keys.shape[2])[live_steps] @ params["w_key"].T + params["bias"]
    else:
        projected = nn.project_keys(keys, mask, params)
        key_live = projected.key_part.reshape(-1, params["v"].shape[0])[live_steps]
        keys = projected.keys                                           # the very array the readable op reads
        u = np.zeros(keys.shape[:2] + params["v"].shape, dtype=keys.dtype)   # masked steps stay 0
        u_rows = u.reshape(-1, u.shape[2])

    def attend(query):
        pre = np.repeat(query @ params["w_query"].T, counts, axis=0)       # valid steps, A: W_q q ...
        pre += key_live                                                   # ... + W_k k_t + b
        tanh(pre, out=pre)
        if live:
            score = np.zeros(mask.shape, dtype=keys.dtype)
            score.reshape(-1)[live_steps] = pre @ params["v"]
        else:
            u_rows[live_steps] = pre
            score = u @ params["v"]
        return np.einsum("bt,bth->bh", masked_softmax(score, mask), keys)

    return attend
