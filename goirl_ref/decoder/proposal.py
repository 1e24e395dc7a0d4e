"""Trajectory-proposal decoder: GRU + soft attention emitting Bezier control points (Sec. 3.5, Eq. 6-7).

For each plan feature ``E(tau) (H, 2h)`` a GRU cell ``G`` with additive attention recurrently
emits the ``n + 1`` control points of a Bezier curve (``goirl_ref.decoder.bezier``):

    Eq. (7)  h_{i+1} = G([Att(E(tau), h_i) ++ p_{i-1} / s], h_i),        i = 0 .. n
    Eq. (6)  p_i = phi(h_{i+1})

Choices where the paper is silent (documented here, tested against the torch twin):

* ``h_0 = W_0 a + b_0``, a linear projection of the fused target-agent feature ``a (F,)`` to the
  GRU width (the paper: "the initial one h_0 is the updated target agent feature"); the L plans of
  a scene share it.
* The GRU input is the attention context **and the previous control point** ``p_{i-1}`` scaled by
  ``s = position_scale`` (``p_{-1} = 0``, the agent's present position, the origin of the agent
  frame); feeding the previous output is the usual autoregressive decoder and keeps the curve
  consistent from point to point.
* ``phi`` = Linear -> ReLU -> Linear ("an MLP with a single hidden layer"), output in metres.
* ``anchors`` (``Stage2Config.plan_anchor``, not in the paper; ``decoder.anchor``): ``p_i = a_i +
  phi(h_{i+1})`` with ``a_i`` the plan's polyline at the point's arc-length fraction, and ``a_i / s``
  appended to the GRU input of step i; the anchors are data, so the backward is unchanged
  (``dphi = dp``; the anchor slice of the GRU input gradient is dropped).

Ablations of Table 4:

* ``bezier=False``: the same recurrent decoder emits the ``t_f`` trajectory points themselves
  (``t_f`` GRU steps, ``p_i`` = the i-th future point; no curve), so "recurrent point generation"
  is still on and only the parameterisation changes.
* ``recurrent=False``: all points (``n + 1`` control points, or ``t_f`` points if also
  ``bezier=False``) in one shot: ``P = reshape(psi([h_0 ++ mean_i E(tau)_i]))`` with ``psi`` an MLP
  with one hidden layer and the mean over the plan's valid states; no GRU, no attention.

Backward (recurrent): back-propagation through time, ``i = n .. 0``:
``dp_i = dP_i + dx_{i+1}[p-part] / s``; ``dh_{i+1} += phi^T(dp_i)``;
``(dx_i, dh_i) = G^T(dh_{i+1})``; ``(dh_i^q, dE) += Att^T(dx_i[context part])``; ``dh_i += dh_i^q``;
finally ``dW_0 = sum_{plans} dh_0 a^T``, ``da = sum_l W_0^T dh_0``.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from goirl_ref import nn
from goirl_ref.decoder.bezier import bezier_backward, bezier_forward
from goirl_ref.nn import as_float


class ProposalCache(NamedTuple):
    h0: tuple                # nn.linear cache of h_0 = W_0 a + b_0
    steps: tuple             # per step (attention cache, gru cache, phi cache); () if one-shot
    oneshot: tuple           # (mlp cache, mask (N, H), counts (N, 1)) if one-shot, else ()
    bezier: tuple            # bezier cache, or () when bezier=False
    shape: tuple             # (B, L, H, D)
    n_points: int
    position_scale: float


def n_points_of(n_bezier, t_f, bezier):
    """Number of emitted points: ``n + 1`` control points, or the ``t_f`` points when ``bezier=False``."""
    return n_bezier + 1 if bezier else t_f


def init_proposal(rng, f_agent, d_plan, hidden, attention, phi_hidden, n_points, recurrent=True, anchored=False):
    """Parameters (flat dotted keys):

    * ``h0.weight (hidden, f_agent)``, ``h0.bias``                                   always
    * ``attention.{w_query, w_key, bias, v}`` (``nn.init_attention(hidden, d_plan, attention)``),
      ``gru.{weight_ih (3 hidden, d_plan + 2 [+ 2 anchored]), weight_hh, bias_ih, bias_hh}``,
      ``phi.{0.weight, 0.bias, 1.weight, 1.bias}`` (hidden -> phi_hidden -> 2)        recurrent
    * ``oneshot.{0.*, 1.*}`` (hidden + d_plan -> phi_hidden -> 2 n_points)            one-shot

    ``anchored`` (``Stage2Config.plan_anchor``, ``decoder.anchor``): the GRU also reads the anchor of
    the point it emits, and the output layer (``phi.1`` / ``oneshot.1``) starts at zero, so an
    untrained decoder returns the anchors themselves.
    """
    parts = [("h0", nn.init_linear(rng, f_agent, hidden))]
    if recurrent:
        parts += [("attention", nn.init_attention(rng, hidden, d_plan, attention)),
                  ("gru", nn.init_gru_cell(rng, d_plan + (4 if anchored else 2), hidden)),
                  ("phi", nn.init_mlp(rng, hidden, phi_hidden, 2, norm=None))]
    else:
        parts += [("oneshot", nn.init_mlp(rng, hidden + d_plan, phi_hidden, 2 * n_points, norm=None))]
    params = {f"{name}.{k}": v for name, sub in parts for k, v in sub.items()}
    if anchored:
        out = "phi.1" if recurrent else "oneshot.1"
        params[f"{out}.weight"] = np.zeros_like(params[f"{out}.weight"])
        params[f"{out}.bias"] = np.zeros_like(params[f"{out}.bias"])
    return params


def proposal_forward(plan_features, mask, agent_feature, params, *, n_points, t_f, bezier,
                     recurrent, position_scale, anchors=None):
    """Eq. (6)-(9): plan features -> points -> trajectory proposals.

    Inputs:
        plan_features: (B*L, H, D) ``E(tau)`` (scene-major rows); mask: (B*L, H) bool valid states.
        agent_feature: (B, F) fused target-agent feature.
        params: ``init_proposal``; n_points: ``n_points_of(n, t_f, bezier)``.
        anchors: None (the paper) or (B*L, n_points, 2) ``decoder.anchor.plan_anchors`` (flattened):
            ``p_i = a_i + phi(h_{i+1})`` and the GRU input of step i gains ``a_i / s``.
    Returns:
        ((proposals (B, L, t_f, 2), points (B, L, n_points, 2)), cache); ``points`` are the control
        points (``bezier=True``) or the trajectory itself.
    """
    plan_features = as_float(plan_features)                     # float32 stays float32 (Stage2Config.dtype)
    dt = plan_features.dtype
    agent_feature = as_float(agent_feature).astype(dt, copy=False)
    nl, h_, d_ = plan_features.shape
    b_ = agent_feature.shape[0]
    if agent_feature.ndim != 2 or nl % b_:
        raise ValueError(f"proposal_forward: agent_feature must be (B, F) with B dividing {nl} plans, "
                         f"got {agent_feature.shape}")
    l_ = nl // b_
    if not bezier and n_points != t_f:
        raise ValueError(f"proposal_forward: without the Bezier curve n_points must equal t_f={t_f}")
    if anchors is not None:
        anchors = as_float(anchors).astype(dt, copy=False)
        if anchors.shape != (nl, n_points, 2):
            raise ValueError(f"proposal_forward: anchors must be (B*L={nl}, {n_points}, 2), got {anchors.shape}")
    h0_scene, c_h0 = nn.linear_forward(agent_feature, nn.subparams(params, "h0"))   # B, Hd
    h = np.repeat(h0_scene, l_, axis=0)                                               # B*L, Hd
    steps, oneshot = (), ()
    if recurrent:
        p_att, p_gru, p_phi = (nn.subparams(params, k) for k in ("attention", "gru", "phi"))
        prev = np.zeros((nl, 2), dtype=dt)                      # p_{-1} = present position (origin)
        points, steps = [], []
        projected = nn.project_keys(plan_features, mask, p_att)    # W_k k_t + b: the same at every step
        for i in range(n_points):
            (context, _), c_att = nn.additive_attention_forward(h, plan_features, mask, p_att, projected)
            x = [context, prev / position_scale] + ([] if anchors is None else [anchors[:, i] / position_scale])
            h, c_gru = nn.gru_cell_forward(np.concatenate(x, axis=1), h, p_gru)
            prev, c_phi = nn.mlp_forward(h, p_phi, norm=None)   # N, 2
            if anchors is not None:
                prev = prev + anchors[:, i]
            points.append(prev)
            steps.append((c_att, c_gru, c_phi))
        points = np.stack(points, axis=1)                        # N, n_points, 2
        steps = tuple(steps)
    else:
        counts = mask.sum(axis=1, keepdims=True).astype(dt)     # N, 1 (>= 1: plans hold >= 1 state)
        pooled = np.einsum("nh,nhd->nd", mask.astype(dt), plan_features) / counts
        flat, c_mlp = nn.mlp_forward(np.concatenate([h, pooled], axis=1), nn.subparams(params, "oneshot"),
                                     norm=None)
        points = flat.reshape(nl, n_points, 2)
        if anchors is not None:
            points = points + anchors
        oneshot = (c_mlp, mask, counts)
    if bezier:
        trajectory, c_bez = bezier_forward(points, t_f)
    else:
        trajectory, c_bez = points, ()
    cache = ProposalCache(c_h0, steps, oneshot, c_bez, (b_, l_, h_, d_), n_points, float(position_scale))
    return (trajectory.reshape(b_, l_, t_f, 2), points.reshape(b_, l_, n_points, 2)), cache


def proposal_backward(dproposals, cache: ProposalCache):
    """Backward of ``proposal_forward``.

    Inputs: dproposals (B, L, t_f, 2).
    Returns: (dplan_features (B*L, H, D), dagent_feature (B, F), grads (keys of params)).
    """
    b_, l_, h_, d_ = cache.shape
    nl = b_ * l_
    dproposals = as_float(dproposals).reshape(nl, -1, 2)
    dt = dproposals.dtype
    dpoints = bezier_backward(dproposals, cache.bezier) if cache.bezier else dproposals
    grads = {}
    dplan = np.zeros((nl, h_, d_), dtype=dt)
    if cache.steps:
        dh = None                                          # dL/dh_{i+1} from later steps
        dprev_next = np.zeros((nl, 2), dtype=dt)            # dL/dp_i through the GRU input of step i+1
        for i in reversed(range(cache.n_points)):
            c_att, c_gru, c_phi = cache.steps[i]
            dh_phi, g_phi = nn.mlp_backward(dpoints[:, i] + dprev_next, c_phi)
            dh_new = dh_phi if dh is None else dh + dh_phi
            dx, dh, g_gru = nn.gru_cell_backward(dh_new, c_gru)
            dcontext, dprev_next = dx[:, :d_], dx[:, d_:d_ + 2] / cache.position_scale   # anchor input: data
            dquery, dkeys, g_att = nn.additive_attention_backward(dcontext, c_att)
            dh = dh + dquery
            dplan += dkeys
            for name, g in (("phi", g_phi), ("gru", g_gru), ("attention", g_att)):
                nn.accumulate(grads, g, name)
        dh0 = dh
    else:
        c_mlp, mask, counts = cache.oneshot
        dz, g_mlp = nn.mlp_backward(dpoints.reshape(nl, -1), c_mlp)
        hidden = dz.shape[1] - d_
        dh0 = dz[:, :hidden]
        dplan += mask[..., None] * (dz[:, None, hidden:] / counts[:, :, None])
        nn.accumulate(grads, g_mlp, "oneshot")
    dh0_scene = dh0.reshape(b_, l_, -1).sum(axis=1)                       # B, Hd: h_0 shared by L plans
    dagent, g_h0 = nn.linear_backward(dh0_scene, cache.h0)
    nn.accumulate(grads, g_h0, "h0")
    return dplan, dagent, grads
