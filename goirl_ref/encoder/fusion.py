"""Agent-map feature fusion (App. A.1, Fig. 6): A2L, L2L, D2L, L2D, D2D, L2A, A2A.

Graph attention (the paper's "graph attention layers [Vaswani et al.; LaneGCN]"), one layer for
target nodes i (features h_i, position p_i) and source nodes j (features g_j, position p_j) over the
edges j -> i of the same scene within a distance threshold:

    e_ij = delta(p_j - p_i)                      relative-position MLP (2 -> D -> D)
    q_i = W_q h_i + b_q,   k_ij = W_k g_j + e_ij,   v_ij = W_v g_j + b_v + e_ij
    s_ij = q_i . k_ij / sqrt(D),   alpha_ij = exp(s_ij) / sum_{j' -> i} exp(s_ij')   (segment softmax,
                                                                                   max-shifted)
    m_i = sum_{j -> i} alpha_ij v_ij                                            (scatter_add)
    h_i' = relu( LN_2( relu(LN_1(W_s h_i + W_m m_i)) W_2 ) + h_i )             (LaneGCN Att wrapper)

A target without incoming edges gets ``m_i = 0`` (only its own ``W_s h_i`` path). One head, D = the
config's attention width (the paper: "all attention layers are set to 128 feature channels"). The key
has no bias: ``q_i . b_k`` is the same for all edges into i and cancels in the softmax.

Backward: with ``dm`` from the wrapper, ``d(alpha v)_ij = dm_i``; ``dalpha_ij = dm_i . v_ij``,
``dv_ij = alpha_ij dm_i``; the segment-softmax Jacobian gives ``ds``; ``dq_i = sum_j ds_ij k_ij / sqrt D``,
``dk_ij = ds_ij q_i / sqrt D``; ``de_ij = dk_ij + dv_ij`` feeds delta's parameters; the gathers' adjoints
(scatter-adds) bring ``dk, dv`` back to the sources, ``dq`` to the targets.

Edges (outside the differentiable path) come from ``scipy.spatial.cKDTree`` distance queries over the
whole mini-batch at once: every scene is shifted along x by more than its extent plus the radius, so a
query can never pair nodes of different scenes. L2L reuses ``lane.laneconv_stack_forward``, D2D reuses
``drivable.pointda_stack_forward``.

Parameter keys of an attention layer: ``dist.*`` (nn.mlp keys), ``query.{weight,bias}``, ``key.weight``,
``value.{weight,bias}``, ``skip.weight``, ``message.weight``, ``norm.*``, ``linear.weight``, ``linear_norm.*``.
"""
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from goirl_ref.nn import (
    DTYPE, as_float, gather_forward, gather_backward, scatter_add_forward, scatter_add_backward,
    segment_softmax_forward, segment_softmax_backward, linear_forward, linear_backward,
    layer_norm_forward, layer_norm_backward, relu_forward, relu_backward, mlp_forward, mlp_backward,
    init_linear, init_layer_norm, init_mlp, subparams, accumulate,
)
from goirl_ref.encoder.lane import laneconv_stack_forward, laneconv_stack_backward, count_layers
from goirl_ref.encoder.drivable import pointda_stack_forward, pointda_stack_backward


# ------------------------------------------------------------------------------------------- edges

def radius_edges(dst_pos, dst_batch, src_pos, src_batch, radius):
    """All (src j, dst i) pairs of the same scene with ``||p_j - p_i|| <= radius``, sorted by (i, j).

    Inputs: dst_pos (N_t, 2), dst_batch (N_t,) int scene ids, src_pos (N_s, 2), src_batch (N_s,), radius.
    Returns: (src (E,), dst (E,)) int64. Not differentiated (the graph is data).
    """
    dst_pos, src_pos = np.asarray(dst_pos, DTYPE).reshape(-1, 2), np.asarray(src_pos, DTYPE).reshape(-1, 2)
    if len(dst_pos) == 0 or len(src_pos) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    span = max(np.abs(dst_pos).max(), np.abs(src_pos).max())
    shift = 2.0 * span + 2.0 * radius + 1.0                     # scenes never come within `radius`
    a = dst_pos + np.column_stack([np.asarray(dst_batch) * shift, np.zeros(len(dst_pos))])
    b = src_pos + np.column_stack([np.asarray(src_batch) * shift, np.zeros(len(src_pos))])
    pairs = cKDTree(a).sparse_distance_matrix(cKDTree(b), radius, output_type="ndarray")
    dst, src = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
    order = np.lexsort((src, dst))
    return src[order], dst[order]


class FusionGraph(NamedTuple):
    """Everything the fusion needs besides features: positions, relations and the edges per step."""
    agent_pos: np.ndarray      # (N_a, 2)
    lane_pos: np.ndarray       # (N_l, 2)
    da_pos: np.ndarray         # (N_d, 2)
    relations: list            # lane.lane_relations output (L2L)
    da_src: np.ndarray         # DA lattice edges (D2D)
    da_dst: np.ndarray
    edges: dict                # step -> (src, dst) for a2l, d2l, l2d, l2a, a2a


def build_fusion_graph(agent_pos, agent_batch, lane_pos, lane_batch, da_pos, da_batch, relations,
                       da_src, da_dst, radii):
    """Distance-threshold edges of the five attention steps; ``radii`` maps step name -> metres."""
    sets = {"a": (agent_pos, agent_batch), "l": (lane_pos, lane_batch), "d": (da_pos, da_batch)}
    edges = {}
    for step in ("a2l", "d2l", "l2d", "l2a", "a2a"):
        (s_pos, s_batch), (t_pos, t_batch) = sets[step[0]], sets[step[2]]
        edges[step] = radius_edges(t_pos, t_batch, s_pos, s_batch, radii[step])
    return FusionGraph(as_float(agent_pos), as_float(lane_pos), as_float(da_pos),
                       relations, da_src, da_dst, edges)


# --------------------------------------------------------------------------------- graph attention

class AttentionCache(NamedTuple):
    dist: tuple
    query: tuple
    key: tuple
    value: tuple
    gather_q: tuple
    gather_k: tuple
    gather_v: tuple
    q_e: np.ndarray       # (E, D) q_i per edge
    k: np.ndarray         # (E, D)
    v: np.ndarray         # (E, D)
    softmax: tuple
    scatter: tuple
    skip: tuple
    message: tuple
    norm: tuple
    relu1: tuple
    linear: tuple
    linear_norm: tuple
    relu_out: tuple
    scale: float


def init_attention_layer(rng, f_target, f_source, d):
    params = {}
    accumulate(params, init_mlp(rng, 2, d, d), "dist")
    accumulate(params, init_linear(rng, f_target, d), "query")
    accumulate(params, init_linear(rng, f_source, d, bias=False), "key")   # a key bias cancels in the softmax
    accumulate(params, init_linear(rng, f_source, d), "value")
    accumulate(params, init_linear(rng, f_target, f_target, bias=False), "skip")
    accumulate(params, init_linear(rng, d, f_target, bias=False), "message")
    accumulate(params, init_layer_norm(f_target), "norm")
    accumulate(params, init_linear(rng, f_target, f_target, bias=False), "linear")
    accumulate(params, init_layer_norm(f_target), "linear_norm")
    return params


def attention_forward(h, target_pos, g, source_pos, src, dst, params):
    """One graph-attention layer (module docstring): targets h (N_t, F_t) attend to sources g (N_s, F_s).

    Backward: ``attention_backward``.

    Inputs: h (N_t, F_t), target_pos (N_t, 2), g (N_s, F_s), source_pos (N_s, 2), src / dst (E,) int
            edges j -> i; params (``init_attention_layer`` keys).
    Returns: h' (N_t, F_t), AttentionCache.
    """
    n_target = h.shape[0]
    e, dist = mlp_forward(source_pos[src] - target_pos[dst], subparams(params, "dist"))   # E, D
    q, query = linear_forward(h, subparams(params, "query"))                              # N_t, D
    k_node, key = linear_forward(g, subparams(params, "key"))                             # N_s, D
    v_node, value = linear_forward(g, subparams(params, "value"))
    q_e, gather_q = gather_forward(q, dst)
    k_e, gather_k = gather_forward(k_node, src)
    v_e, gather_v = gather_forward(v_node, src)
    k, v = k_e + e, v_e + e
    scale = 1.0 / float(np.sqrt(q.shape[1]))                     # a Python float: keeps float32
    alpha, softmax = segment_softmax_forward(np.sum(q_e * k, axis=1) * scale, dst, n_target)  # E
    m, scatter = scatter_add_forward(alpha[:, None] * v, dst, n_target)                  # N_t, D
    t_skip, skip = linear_forward(h, subparams(params, "skip"))
    t_msg, message = linear_forward(m, subparams(params, "message"))
    t, norm = layer_norm_forward(t_skip + t_msg, subparams(params, "norm"))
    t, relu1 = relu_forward(t)
    t, linear = linear_forward(t, subparams(params, "linear"))
    t, linear_norm = layer_norm_forward(t, subparams(params, "linear_norm"))
    out, relu_out = relu_forward(t + h)
    return out, AttentionCache(dist, query, key, value, gather_q, gather_k, gather_v, q_e, k, v, softmax,
                               scatter, skip, message, norm, relu1, linear, linear_norm, relu_out, scale)


def attention_backward(dout, cache):
    """dout (N_t, F_t) -> (dh (N_t, F_t), dg (N_s, F_s), grads)."""
    c, grads = cache, {}
    dres = relu_backward(dout, c.relu_out)
    dt, gr = layer_norm_backward(dres, c.linear_norm)
    accumulate(grads, gr, "linear_norm")
    dt, gr = linear_backward(dt, c.linear)
    accumulate(grads, gr, "linear")
    dt = relu_backward(dt, c.relu1)
    dt, gr = layer_norm_backward(dt, c.norm)
    accumulate(grads, gr, "norm")
    dh_skip, gr = linear_backward(dt, c.skip)
    accumulate(grads, gr, "skip")
    dm, gr = linear_backward(dt, c.message)
    accumulate(grads, gr, "message")
    d_alpha_v = scatter_add_backward(dm, c.scatter)                                      # E, D
    alpha = c.softmax.p
    dv = alpha[:, None] * d_alpha_v
    dscore = segment_softmax_backward(np.sum(d_alpha_v * c.v, axis=1), c.softmax) * c.scale
    dq_e, dk = dscore[:, None] * c.k, dscore[:, None] * c.q_e
    _, gr = mlp_backward(dk + dv, c.dist)
    accumulate(grads, gr, "dist")
    dh_q, gr = linear_backward(gather_backward(dq_e, c.gather_q), c.query)
    accumulate(grads, gr, "query")
    dg_k, gr = linear_backward(gather_backward(dk, c.gather_k), c.key)
    accumulate(grads, gr, "key")
    dg_v, gr = linear_backward(gather_backward(dv, c.gather_v), c.value)
    accumulate(grads, gr, "value")
    return dres + dh_skip + dh_q, dg_k + dg_v, grads


def init_attention_stack(rng, f_target, f_source, d, n_layers):
    params = {}
    for i in range(n_layers):
        accumulate(params, init_attention_layer(rng, f_target, f_source, d), f"layers.{i}")
    return params


def attention_stack_forward(h, target_pos, g, source_pos, edges, params, self_attention=False):
    """``layers.0 ..`` attention layers; with ``self_attention`` (A2A) the sources are the current h."""
    src, dst = edges
    caches = []
    for i in range(count_layers(params)):
        h, c = attention_forward(h, target_pos, h if self_attention else g, source_pos, src, dst,
                                 subparams(params, f"layers.{i}"))
        caches.append(c)
    return h, caches


def attention_stack_backward(dout, caches, self_attention=False):
    """dout (N_t, F_t) -> (dh, dg (None for self-attention: folded into dh), grads)."""
    grads, dg_total = {}, None
    dh = dout
    for i in range(len(caches) - 1, -1, -1):
        dh, dg, gr = attention_backward(dh, caches[i])
        accumulate(grads, gr, f"layers.{i}")
        if self_attention:
            dh = dh + dg
        else:
            dg_total = dg if dg_total is None else dg_total + dg
    return dh, dg_total, grads


# ---------------------------------------------------------------------------------- fusion (Fig. 6)

class FusionCache(NamedTuple):
    caches: dict          # step -> caches list
    shapes: tuple         # (C_A.shape, C_L.shape, C_D.shape)
    dtype: np.dtype       # of the features (float64, or float32 in float32 training)


def init_fusion(rng, f, f_d, d, n_dilations, att_layers, l2l_layers, d2d_blocks):
    """Parameters of the seven fusion steps, keyed ``{step}.layers.{i}.*`` / ``d2d.blocks.{b}.*``."""
    from goirl_ref.encoder.lane import init_laneconv_stack
    from goirl_ref.encoder.drivable import init_pointda_stack
    params = {}
    dims = {"a": f, "l": f, "d": f_d}
    for step in ("a2l", "d2l", "l2d", "l2a", "a2a"):
        accumulate(params, init_attention_stack(rng, dims[step[2]], dims[step[0]], d, att_layers), step)
    accumulate(params, init_laneconv_stack(rng, f, n_dilations, l2l_layers), "l2l")
    accumulate(params, init_pointda_stack(rng, f_d, d2d_blocks), "d2d")
    return params


def fusion_forward(C_A, C_L, C_D, graph, params):
    """A2L, L2L, D2L, L2D, D2D, L2A, A2A in turn (Fig. 6). Backward: ``fusion_backward``.

    Inputs: C_A (N_a, F), C_L (N_l, F), C_D (N_d, F_d) encoder outputs; graph (``build_fusion_graph``);
            params (``init_fusion`` keys).
    Returns: (agents (N_a, F), lanes (N_l, F), drivable (N_d, F_d)) fused features, FusionCache.
    """
    p, E, caches = params, graph.edges, {}
    A, L, D = C_A, C_L, C_D
    L, caches["a2l"] = attention_stack_forward(L, graph.lane_pos, A, graph.agent_pos, E["a2l"], subparams(p, "a2l"))
    L, caches["l2l"] = laneconv_stack_forward(L, graph.relations, subparams(p, "l2l"))
    L, caches["d2l"] = attention_stack_forward(L, graph.lane_pos, D, graph.da_pos, E["d2l"], subparams(p, "d2l"))
    D, caches["l2d"] = attention_stack_forward(D, graph.da_pos, L, graph.lane_pos, E["l2d"], subparams(p, "l2d"))
    D, caches["d2d"] = pointda_stack_forward(D, graph.da_pos, graph.da_src, graph.da_dst, subparams(p, "d2d"))
    A, agent_caches = agent_fusion_forward(A, L, graph, p)
    caches.update(agent_caches)
    return (A, L, D), FusionCache(caches, (np.shape(C_A), np.shape(C_L), np.shape(C_D)), np.asarray(C_D).dtype)


AGENT_FUSION_STEPS = ("l2a", "a2a")     # the steps that lie only on the path to the agents' features


def agent_fusion_forward(A, L, graph, params):
    """L2A then A2A, the last two steps of ``fusion_forward``: the encoded agents ``A`` (N_a, F) attend
    to the fused lanes ``L`` (N_l, F), then to each other. Nothing else in stage 1 reads their output,
    so stage 2 can train these two steps (``model``) on stage-1 features held fixed.

    Inputs: A (N_a, F) agent-encoder output, L (N_l, F) lanes after D2L, graph (needs ``agent_pos``,
            ``lane_pos`` and ``edges["l2a"]``, ``edges["a2a"]``), params (keys ``l2a.*``, ``a2a.*``; others
            are ignored). Returns: (A' (N_a, F), caches dict step -> caches list).
    """
    E, caches = graph.edges, {}
    A, caches["l2a"] = attention_stack_forward(A, graph.agent_pos, L, graph.lane_pos, E["l2a"],
                                               subparams(params, "l2a"))
    A, caches["a2a"] = attention_stack_forward(A, graph.agent_pos, A, graph.agent_pos, E["a2a"],
                                               subparams(params, "a2a"), self_attention=True)
    return A, caches


def agent_fusion_backward(d_agents, caches):
    """Backward of ``agent_fusion_forward``: dA' (N_a, F) -> (dA (N_a, F), dL (N_l, F) or None, grads
    keyed ``l2a.*``, ``a2a.*``)."""
    grads = {}
    dA, _, g = attention_stack_backward(d_agents, caches["a2a"], self_attention=True)
    accumulate(grads, g, "a2a")
    dA, dL, g = attention_stack_backward(dA, caches["l2a"])
    accumulate(grads, g, "l2a")
    return dA, dL, grads


def fusion_backward(d_agents, d_lanes, d_drivable, cache):
    """Gradients of the fused outputs (any may be None = 0) -> (dC_A, dC_L, dC_D, grads).

    The steps run in reverse; a feature read by two later steps (the lanes after D2L feed L2D, L2A and
    the output; C_A feeds A2L and L2A; C_D feeds D2L and L2D) sums their gradients.
    """
    c, grads = cache.caches, {}
    shape_a, shape_l, shape_d = cache.shapes
    dt = cache.dtype
    dA = np.zeros(shape_a, dt) if d_agents is None else np.asarray(d_agents, dt)
    dL = np.zeros(shape_l, dt) if d_lanes is None else np.asarray(d_lanes, dt)
    dD = np.zeros(shape_d, dt) if d_drivable is None else np.asarray(d_drivable, dt)

    def add(step, g):
        accumulate(grads, g, step)

    dA, dL_from_l2a, g = agent_fusion_backward(dA, c)
    accumulate(grads, g, "")
    dD, g = pointda_stack_backward(dD, c["d2d"])
    add("d2d", g)
    dD, dL_from_l2d, g = attention_stack_backward(dD, c["l2d"])
    add("l2d", g)
    for extra in (dL_from_l2a, dL_from_l2d):
        if extra is not None:
            dL = dL + extra
    dL, dD_from_d2l, g = attention_stack_backward(dL, c["d2l"])
    add("d2l", g)
    if dD_from_d2l is not None:
        dD = dD + dD_from_d2l
    dL, g = laneconv_stack_backward(dL, c["l2l"])
    add("l2l", g)
    dL, dA_from_a2l, g = attention_stack_backward(dL, c["a2l"])
    add("a2l", g)
    if dA_from_a2l is not None:
        dA = dA + dA_from_a2l
    return dA, dL, dD, grads
