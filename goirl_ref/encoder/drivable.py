"""Drivable-area encoder (App. A.1): ``PointDA`` blocks, PointNet-like, over the dilated DA lattice.

The DA nodes ``V_d in R^{N_d x 2}`` (1 m lattice inside the drivable polygons) are linked to their
eight neighbours at several lattice offsets (``SceneInputs.da_edges``: row 0 source j, row 1
destination i, every edge in both directions). One PointDA block, for destination node i with
incoming edges j -> i:

    m_ij = phi([x_j - x_i, f_j])                 neighbour MLP on the relative offset and the feature
    g_i  = max_{j -> i} m_ij                     max-pooling over the incoming edges (segment_max)
    f_i' = relu(f_i + rho([f_i, g_i]))           concat with the node's own feature, MLP, residual

``rho`` is an ``nn.mlp`` block (Linear, LayerNorm, ReLU, Linear); ``phi`` is the same without the
LayerNorm (the paper names no norm): it runs on every edge (E ~ 25 N_d rows on the dilated lattice),
where a norm would be the most expensive op of stage 1 (NumPy time doubles) while ``rho`` keeps one
per node. ``m_ij`` is the linear output without a final ReLU (ties in the max have probability zero). A node with no
incoming edge gets ``g_i = 0`` (``segment_max`` of an empty segment). The encoder first lifts the
node positions, ``f_i = psi(x_i)`` (2 -> F_d -> F_d MLP; the paper names no other DA attribute), then
applies ``blocks.0 .. blocks.{B-1}``. The same block is the D2D step of the fusion (Fig. 6).

Backward: ``df_i`` collects the residual term, the ``f_i``-half of ``rho``'s input gradient and,
through the gather ``f_j -> m_ij``, the gradient of every edge j -> i that won a max.
``x_j - x_i`` is data (no gradient).

Parameter keys: ``input.*`` (psi), ``blocks.{b}.neighbor.*`` (phi), ``blocks.{b}.fuse.*`` (rho), each
with the ``nn.mlp`` keys ``0.weight 0.bias norm.weight norm.bias 1.weight 1.bias`` (phi without ``norm.*``).
"""
from typing import NamedTuple

import numpy as np

from goirl_ref.nn import (
    as_float, gather_forward, gather_backward, segment_max_forward, segment_max_backward, mlp_forward,
    mlp_backward, linear_forward, linear_backward, relu_forward,
    relu_backward, init_mlp, subparams, accumulate,
)


def check_edges(edges, n_nodes, name="da_edges"):
    """(2, E) int edge list with values in [0, n_nodes) -> (src (E,), dst (E,)) int64, else ValueError."""
    edges = np.asarray(edges)
    if edges.ndim != 2 or edges.shape[0] != 2:
        raise ValueError(f"{name} must have shape (2, E), got {edges.shape}")
    if edges.size and edges.dtype.kind not in "iu":
        raise ValueError(f"{name} must hold integers, got dtype {edges.dtype}")
    edges = edges.astype(np.int64, copy=False)
    if edges.size and (edges.min() < 0 or edges.max() >= n_nodes):
        raise ValueError(f"{name} values must lie in [0, {n_nodes}), got [{edges.min()}, {edges.max()}]")
    return edges[0], edges[1]


class PointDACache(NamedTuple):
    f: np.ndarray         # (N_d, F) block input
    positions: np.ndarray # (N_d, 2)
    w: np.ndarray         # (F, 2 + F) phi's first weight [W_r | W_f]
    gather_src: tuple     # a[src]
    gather_dst: tuple     # c[dst]
    neighbor_relu: tuple
    neighbor_out: tuple   # phi's second Linear
    pool: tuple
    fuse: tuple
    relu_out: tuple
    n_feat: int


def init_pointda(rng, f):
    """One PointDA block on F-dim node features: ``neighbor.*`` (phi, no LayerNorm), ``fuse.*`` (rho)."""
    params = {}
    accumulate(params, init_mlp(rng, 2 + f, f, f, norm=None), "neighbor")
    accumulate(params, init_mlp(rng, 2 * f, f, f), "fuse")
    return params


def pointda_forward(f, positions, src, dst, params):
    """One PointDA block: ``f_i' = relu(f_i + rho([f_i, max_{j->i} phi([x_j - x_i, f_j])]))``.

    ``phi``'s first Linear is linear in the edge input, so with ``W = [W_r | W_f]`` (the
    ``neighbor.0.weight`` columns) it splits into two node-level products and two gathers:

        W [x_j - x_i; f_j] + b = a_j - c_i,   a = f W_f^T + x W_r^T,   c = x W_r^T - b   (N_d rows each)

    (E ~ 25 N_d edges never see a matrix product here). Same numbers as the concatenated input up to
    rounding. Backward (``pointda_backward``): with ``dh`` the edge gradient of that sum,
    ``da = sum_{e: src_e = j} dh_e``, ``dc = -sum_{e: dst_e = i} dh_e`` (two scatter-adds), then
    ``dW_f = da^T f``, ``dW_r = (da + dc)^T x``, ``db = -sum_i dc_i``, ``df = da W_f``.

    Inputs: f (N_d, F) node features; positions (N_d, 2); src, dst (E,) int edges j -> i (sorted by dst
            runs faster); params (``init_pointda`` keys).
    Returns: f' (N_d, F), PointDACache.
    """
    f = as_float(f)
    positions = np.asarray(positions, dtype=f.dtype)
    n_nodes, n_feat = f.shape
    phi = subparams(params, "neighbor")
    w = np.asarray(phi["0.weight"], dtype=f.dtype)                             # F, 2 + F
    x_part = positions @ w[:, :2].T                                            # N, F
    a_e, gather_src = gather_forward(f @ w[:, 2:].T + x_part, src)             # E, F
    c_e, gather_dst = gather_forward(x_part - phi["0.bias"].astype(f.dtype), dst)
    h, neighbor_relu = relu_forward(a_e - c_e)
    m, neighbor_out = linear_forward(h, subparams(phi, "1"))                   # E, F
    pooled, pool = segment_max_forward(m, dst, n_nodes)                        # N, F
    o, fuse = mlp_forward(np.concatenate([f, pooled], axis=1), subparams(params, "fuse"))
    out, relu_out = relu_forward(f + o)
    return out, PointDACache(f, positions, w, gather_src, gather_dst, neighbor_relu, neighbor_out, pool, fuse,
                             relu_out, n_feat)


def pointda_backward(dout, cache):
    """dout (N_d, F) -> (df (N_d, F), grads)."""
    c, grads = cache, {}
    d = relu_backward(dout, c.relu_out)
    dy, g = mlp_backward(d, c.fuse)
    accumulate(grads, g, "fuse")
    f = c.n_feat
    dm = segment_max_backward(dy[:, f:], c.pool)                               # E, F
    dh, g = linear_backward(dm, c.neighbor_out)
    accumulate(grads, g, "neighbor.1")
    dh = relu_backward(dh, c.neighbor_relu)
    da = gather_backward(dh, c.gather_src)                                     # N, F
    dc = -gather_backward(dh, c.gather_dst)                                    # N, F
    grads["neighbor.0.weight"] = np.concatenate([(da + dc).T @ c.positions, da.T @ c.f], axis=1)
    grads["neighbor.0.bias"] = -dc.sum(axis=0)
    return d + dy[:, :f] + da @ c.w[:, 2:], grads


def _n_blocks(params, prefix="blocks"):
    ids = {int(k.split(".")[1]) for k in params if k.startswith(prefix + ".")}
    return max(ids) + 1 if ids else 0


def pointda_stack_forward(f, positions, src, dst, params):
    """``blocks.0 .. blocks.{B-1}`` PointDA blocks in turn. Returns (f', list of caches)."""
    caches = []
    for b in range(_n_blocks(params)):
        f, c = pointda_forward(f, positions, src, dst, subparams(params, f"blocks.{b}"))
        caches.append(c)
    return f, caches


def pointda_stack_backward(dout, caches):
    """dout (N_d, F) -> (df, grads keyed ``blocks.{b}.*``)."""
    grads = {}
    df = as_float(dout)
    for b in range(len(caches) - 1, -1, -1):
        df, g = pointda_backward(df, caches[b])
        accumulate(grads, g, f"blocks.{b}")
    return df, grads


def init_pointda_stack(rng, f, n_blocks):
    """``blocks.{b}.*``: ``n_blocks`` PointDA blocks (``init_pointda``) on F-dim features."""
    params = {}
    for b in range(n_blocks):
        accumulate(params, init_pointda(rng, f), f"blocks.{b}")
    return params


# ------------------------------------------------------------------------------------ DA encoder

class DAEncoderCache(NamedTuple):
    input: tuple
    blocks: list


def init_da_encoder(rng, f, n_blocks):
    """``input`` (2 -> F_d -> F_d MLP on the node position) and ``blocks.{b}`` PointDA blocks."""
    params = {}
    accumulate(params, init_mlp(rng, 2, f, f), "input")
    params.update(init_pointda_stack(rng, f, n_blocks))
    return params


def da_encoder_forward(positions, edges, params):
    """DA lattice -> C_D: ``f_i = psi(x_i)`` followed by the PointDA blocks (App. A.1).

    Backward: ``da_encoder_backward``.

    Inputs: positions (N_d, 2) DA node positions; edges (2, E) int (source row 0, destination row 1);
            params (``init_da_encoder`` keys).
    Returns: C_D (N_d, F_d), DAEncoderCache.
    """
    positions = as_float(positions).reshape(-1, 2)
    src, dst = check_edges(edges, positions.shape[0])
    f, inp = mlp_forward(positions, subparams(params, "input"))
    f, blocks = pointda_stack_forward(f, positions, src, dst, params)
    return f, DAEncoderCache(inp, blocks)


def da_encoder_backward(dC_D, cache):
    """dC_D (N_d, F_d) -> grads."""
    df, grads = pointda_stack_backward(dC_D, cache.blocks)
    _, g = mlp_backward(df, cache.input)
    accumulate(grads, g, "input")
    return grads
