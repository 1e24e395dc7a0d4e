"""Lane segment encoder (App. A.1, Eq. 13-14): node features and the dilated ``LaneConv`` of LaneGCN.

Node feature (Eq. 13), ``psi_1``, ``psi_2`` MLP blocks (``nn.mlp_forward``: Linear, LayerNorm, ReLU,
Linear) of the step vector ``dv_i`` and of the midpoint ``v_i``:

    u_i = psi_1(dv_i) + psi_2(v_i)                                              U in R^{N_l x F}

LaneConv (Eq. 14), one layer; ``Upsilon`` are ``scipy.sparse`` (N_l, N_l) 0/1 matrices with
``Upsilon[u, v] = 1`` iff node u receives from v (``SceneInputs.lane_pre[k]``, ``lane_suc[k]``,
``lane_left``, ``lane_right``):

    T = U Theta_0 + sum_sigma (Upsilon_pre^sigma U Theta_pre^sigma + Upsilon_suc^sigma U Theta_suc^sigma)
        + Upsilon_left U Theta_left + Upsilon_right U Theta_right                 (Eq. 14, C_L)
    U' = relu( LN_2( relu(LN_1(T)) Theta_2 ) + U )                               (norm + residual)

The norm / residual wrapper is LaneGCN's ``MapNet`` fuse layer (GroupNorm with one group on (N, F) is
LayerNorm over F). The whole sum is one matrix product of the stacked messages
``[U, Y_1 U, ..., Y_R U] (N, (R+1) F)`` with the weights concatenated along the input axis
``[Theta_0; Theta_1; ...] ``, so the layer is a single ``nn.linear_forward`` (no bias, as LaneGCN).

Backward: with ``dS = dT Theta_cat`` split into blocks ``dS_0, dS_r``,
``dTheta_r = dT^T (Y_r U)`` and ``dU = dS_0 + sum_r Y_r^T dS_r`` (the transposed sparse matrices)
plus the residual's ``dU'``-term. ``N_l = 0`` (a scene without lanes) works: every array has 0 rows.

Parameter keys per layer: ``ctr.weight`` (Theta_0), ``pre.{k}.weight``, ``suc.{k}.weight`` (k indexes
the dilations), ``left.weight``, ``right.weight``, ``norm.{weight,bias}``, ``ctr2.weight``,
``ctr2_norm.{weight,bias}`` (LaneGCN's ``fuse`` names, split per layer).
"""
from typing import NamedTuple

import numpy as np
from scipy import sparse

from goirl_ref.nn import (
    DTYPE, as_float, linear_forward, linear_backward, layer_norm_forward, layer_norm_backward, relu_forward,
    relu_backward, mlp_forward, mlp_backward, init_linear, init_layer_norm, init_mlp, subparams, accumulate,
)


def lane_relations(pre, suc, left, right, n_nodes, dtype=DTYPE):
    """The LaneConv relations as an ordered list ``[(param name, CSR (N, N)), ...]``.

    Order: ``pre.0 .. pre.{K-1}``, ``suc.0 .. suc.{K-1}``, ``left``, ``right``. Raises ValueError when a
    matrix is not (n_nodes, n_nodes) sparse or the pre / suc tuples differ in length. The matrices hold
    ``dtype`` (that of the features they multiply: float32 features stay float32).
    """
    pre, suc = tuple(pre), tuple(suc)
    if len(pre) != len(suc):
        raise ValueError(f"lane_relations: {len(pre)} predecessor but {len(suc)} successor dilations")
    named = ([(f"pre.{k}", m) for k, m in enumerate(pre)] + [(f"suc.{k}", m) for k, m in enumerate(suc)]
             + [("left", left), ("right", right)])
    out = []
    for name, m in named:
        if not sparse.issparse(m) or m.shape != (n_nodes, n_nodes):
            shape = getattr(m, "shape", type(m).__name__)
            raise ValueError(f"lane_relations: adjacency '{name}' must be a scipy.sparse ({n_nodes}, "
                             f"{n_nodes}) matrix, got {shape}")
        out.append((name, sparse.csr_matrix(m, dtype=dtype)))
    return out


# ---------------------------------------------------------------------------------------- LaneConv

class LaneConvCache(NamedTuple):
    names: list          # ["ctr", relation names...]
    matrices: list       # the R sparse relations
    n_feat: int          # F_in
    fuse: tuple          # linear cache of T = [U, Y U ...] Theta_cat
    norm: tuple
    relu1: tuple
    ctr2: tuple
    ctr2_norm: tuple
    relu_out: tuple


def init_laneconv(rng, f, n_dilations):
    """Parameters of one LaneConv layer with ``n_dilations`` pre / suc scales (F -> F)."""
    params = {}
    names = (["ctr"] + [f"pre.{k}" for k in range(n_dilations)] + [f"suc.{k}" for k in range(n_dilations)]
             + ["left", "right"])
    for name in names:
        accumulate(params, init_linear(rng, f, f, bias=False), name)
    accumulate(params, init_layer_norm(f), "norm")
    accumulate(params, init_linear(rng, f, f, bias=False), "ctr2")
    accumulate(params, init_layer_norm(f), "ctr2_norm")
    return params


def laneconv_forward(U, relations, params):
    """One dilated LaneConv layer with norm and residual (Eq. 14, see the module docstring).

    ``U' = relu(LN_2(relu(LN_1(U Theta_0 + sum_r Y_r U Theta_r)) Theta_2) + U)``

    Backward: ``laneconv_backward``; the relation messages go back through ``Y_r^T``.

    Inputs: U (N_l, F); relations from ``lane_relations``; params (``init_laneconv`` keys).
    Returns: U' (N_l, F), LaneConvCache.
    """
    U = as_float(U)
    names = ["ctr"] + [name for name, _ in relations]
    missing = [n for n in names if f"{n}.weight" not in params]
    if missing:
        raise ValueError(f"laneconv_forward: params lack {missing[:3]} (relations and dilations disagree)")
    messages = [U] + [np.asarray(m @ U) for _, m in relations]              # (R+1) x (N, F)
    stacked = np.concatenate(messages, axis=1)                               # N, (R+1) F
    theta = np.concatenate([params[f"{n}.weight"] for n in names], axis=1)   # F, (R+1) F
    t, fuse = linear_forward(stacked, {"weight": theta})
    t, norm = layer_norm_forward(t, subparams(params, "norm"))
    t, relu1 = relu_forward(t)
    t, ctr2 = linear_forward(t, subparams(params, "ctr2"))
    t, ctr2_norm = layer_norm_forward(t, subparams(params, "ctr2_norm"))
    out, relu_out = relu_forward(t + U)
    return out, LaneConvCache(names, [m for _, m in relations], U.shape[1], fuse, norm, relu1, ctr2,
                              ctr2_norm, relu_out)


def laneconv_backward(dout, cache):
    """dout (N_l, F) -> (dU (N_l, F), grads)."""
    grads = {}
    dres = relu_backward(dout, cache.relu_out)
    dt, g = layer_norm_backward(dres, cache.ctr2_norm)
    accumulate(grads, g, "ctr2_norm")
    dt, g = linear_backward(dt, cache.ctr2)
    accumulate(grads, g, "ctr2")
    dt = relu_backward(dt, cache.relu1)
    dt, g = layer_norm_backward(dt, cache.norm)
    accumulate(grads, g, "norm")
    dstacked, g = linear_backward(dt, cache.fuse)
    f = cache.n_feat
    for r, name in enumerate(cache.names):
        grads[f"{name}.weight"] = g["weight"][:, r * f:(r + 1) * f].copy()
    dU = dres + dstacked[:, :f]
    for r, m in enumerate(cache.matrices, start=1):
        dU = dU + np.asarray(m.T @ dstacked[:, r * f:(r + 1) * f])
    return dU, grads


# ------------------------------------------------------------------------------ stacks of layers

def count_layers(params, prefix="layers"):
    """Number of ``<prefix>.<i>.*`` layers in a parameter dict (``laneconv_stack_*``, the L2L fusion step)."""
    ids = {int(k.split(".")[1]) for k in params if k.startswith(prefix + ".")}
    return max(ids) + 1 if ids else 0


def laneconv_stack_forward(U, relations, params):
    """``layers.0 .. layers.{L-1}`` LaneConv layers in turn (the lane encoder and the L2L fusion step).

    Backward: ``laneconv_stack_backward`` runs the layers in reverse.

    Inputs: U (N_l, F); relations; params with ``layers.{i}.*`` keys. Returns: (U', list of caches).
    """
    caches = []
    for i in range(count_layers(params)):
        U, c = laneconv_forward(U, relations, subparams(params, f"layers.{i}"))
        caches.append(c)
    return U, caches


def laneconv_stack_backward(dout, caches):
    """dout (N_l, F) -> (dU (N_l, F), grads keyed ``layers.{i}.*``)."""
    grads = {}
    dU = as_float(dout)
    for i in range(len(caches) - 1, -1, -1):
        dU, g = laneconv_backward(dU, caches[i])
        accumulate(grads, g, f"layers.{i}")
    return dU, grads


def init_laneconv_stack(rng, f, n_dilations, n_layers):
    params = {}
    for i in range(n_layers):
        accumulate(params, init_laneconv(rng, f, n_dilations), f"layers.{i}")
    return params


# ------------------------------------------------------------------------------------ lane encoder

class LaneEncoderCache(NamedTuple):
    psi_dv: tuple
    psi_v: tuple
    layers: list


def init_lane_encoder(rng, f, n_dilations, n_layers):
    """``psi_dv``, ``psi_v`` (2 -> F -> F MLPs) and ``layers.{i}`` LaneConv layers."""
    params = {}
    accumulate(params, init_mlp(rng, 2, f, f), "psi_dv")
    accumulate(params, init_mlp(rng, 2, f, f), "psi_v")
    params.update(init_laneconv_stack(rng, f, n_dilations, n_layers))
    return params


def lane_encoder_forward(nodes, dv, relations, params):
    """Lane nodes -> C_L: ``u_i = psi_1(dv_i) + psi_2(v_i)`` (Eq. 13), then LaneConv layers (Eq. 14).

    Backward: ``lane_encoder_backward`` (layers in reverse, then both MLPs get ``dU``).

    Inputs: nodes (N_l, 2) midpoints ``v_i``; dv (N_l, 2) step vectors; relations (``lane_relations``);
            params (``init_lane_encoder`` keys).
    Returns: C_L (N_l, F), LaneEncoderCache.
    """
    nodes = as_float(nodes).reshape(-1, 2)
    dv = np.asarray(dv, dtype=nodes.dtype).reshape(-1, 2)
    if nodes.shape != dv.shape:
        raise ValueError(f"lane_encoder_forward: lane_nodes {nodes.shape} and lane_dv {dv.shape} differ")
    u_dv, psi_dv = mlp_forward(dv, subparams(params, "psi_dv"))
    u_v, psi_v = mlp_forward(nodes, subparams(params, "psi_v"))
    U, layers = laneconv_stack_forward(u_dv + u_v, relations, params)          # N_l, F
    return U, LaneEncoderCache(psi_dv, psi_v, layers)


def lane_encoder_backward(dC_L, cache):
    """dC_L (N_l, F) -> grads (the inputs are data: no gradient is returned for them)."""
    dU, grads = laneconv_stack_backward(dC_L, cache.layers)
    _, g = mlp_backward(dU, cache.psi_dv)
    accumulate(grads, g, "psi_dv")
    _, g = mlp_backward(dU, cache.psi_v)
    accumulate(grads, g, "psi_v")
    return grads
