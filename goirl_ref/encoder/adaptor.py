"""Feature adaptor (Sec. 3.3 "Feature Adaptor", App. A.1): graph features -> grid features ``C_fine``.

Every fine grid cell c (1 m, aligned with the DA lattice) takes the fused feature of its nearest DA
node if that node lies within 1 m, else zeros ("undrivable cells are padded with zeros"):

    C_fine[b, :, r, c] = C_D[n(b, r, c)]   if n(b, r, c) >= 0,   else 0

with ``n`` the nearest-node index precomputed by the preprocessing (``SceneInputs.adaptor_index``,
-1 beyond ``adaptor_max_distance``); after ``collate`` it indexes the batch's concatenated DA nodes.

Backward: the adjoint of that gather is a scatter-add over the cells,
``dC_D[n] = sum_{(b, r, c): n(b, r, c) = n} dC_fine[b, :, r, c]`` (a DA node nearest to several cells
collects all their gradients; padded cells pass none).
"""
from typing import NamedTuple

import numpy as np

from goirl_ref.nn import as_float, gather_forward, gather_backward


class AdaptorCache(NamedTuple):
    cells: np.ndarray     # (M,) flat ids (b*H*W + r*W + c) of the cells with a DA node
    gather: tuple         # gather cache of C_D[n]
    out_shape: tuple      # (B, F_d, H, W)


def adaptor_forward(C_D, nearest):
    """``C_fine[b, :, r, c] = C_D[nearest[b, r, c]]`` or 0 where ``nearest == -1``.

    Backward: ``adaptor_backward`` (scatter-add of the cell gradients onto their DA nodes).

    Inputs: C_D (N_d, F_d) DA node features; nearest (B, H, W) int in [-1, N_d).
    Returns: C_fine (B, F_d, H, W), AdaptorCache.
    """
    C_D = as_float(C_D)
    nearest = np.asarray(nearest)
    if nearest.ndim != 3 or (nearest.size and nearest.dtype.kind not in "iu"):
        raise ValueError(f"adaptor_forward: nearest must be an int (B, H, W) array, got "
                         f"{nearest.dtype} {nearest.shape}")
    if C_D.ndim != 2:
        raise ValueError(f"adaptor_forward: C_D must be (N_d, F_d), got {C_D.shape}")
    if nearest.size and (nearest.min() < -1 or nearest.max() >= C_D.shape[0]):
        raise ValueError(f"adaptor_forward: nearest values must lie in [-1, {C_D.shape[0]}), got "
                         f"[{nearest.min()}, {nearest.max()}]")
    B, H, W = nearest.shape
    flat = nearest.reshape(-1)
    cells = np.flatnonzero(flat >= 0)
    rows, gather = gather_forward(C_D, flat[cells])                          # M, F_d
    out = np.zeros((B * H * W, C_D.shape[1]), dtype=C_D.dtype)
    out[cells] = rows
    C_fine = out.reshape(B, H, W, -1).transpose(0, 3, 1, 2)                 # B, F_d, H, W
    return np.ascontiguousarray(C_fine), AdaptorCache(cells, gather, C_fine.shape)


def adaptor_backward(dC_fine, cache):
    """dC_fine (B, F_d, H, W) -> dC_D (N_d, F_d)."""
    B, F, H, W = cache.out_shape
    dC_fine = as_float(dC_fine)
    if dC_fine.shape != (B, F, H, W):
        raise ValueError(f"adaptor_backward: dC_fine must be {(B, F, H, W)}, got {dC_fine.shape}")
    d = dC_fine.transpose(0, 2, 3, 1).reshape(B * H * W, F)
    return gather_backward(d[cache.cells], cache.gather)
