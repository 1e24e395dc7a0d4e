"""Bilinear sampling of a grid feature map at metric points (Sec. 3.5, refinement: "gather nearby
fine-grained context features" along the complete trajectory).

The fine map ``C_fine (B, C, H, W)`` stores one feature vector per cell centre. A point ``(x, y)`` in
metres has continuous cell coordinates (cell centres at integers)

    u = (x - x_0) / res - 1/2   (column, +x),      v = (y - y_0) / res - 1/2   (row, +y),

and its feature is the bilinear blend of the four surrounding centres; centres outside the grid
contribute zero ("zero padding"). This is exactly ``torch.nn.functional.grid_sample(...,
mode="bilinear", padding_mode="zeros", align_corners=False)`` with the normalised coordinates
``x_n = 2 (x - x_0) / (W res) - 1``, ``y_n = 2 (y - y_0) / (H res) - 1`` (the torch test).

With ``c = floor(u)``, ``r = floor(v)``, ``a = u - c``, ``b = v - r`` and ``f_{jk} = C[:, r+j, c+k]``
(zero outside):

    forward   g = (1-b)(1-a) f_00 + (1-b) a f_01 + b (1-a) f_10 + b a f_11
    backward  dC[:, r+j, c+k] += w_{jk} dg                   (scatter-add, inside cells only)
              dx = dg . [(1-b)(f_01 - f_00) + b (f_11 - f_10)] / res
              dy = dg . [(1-a)(f_10 - f_00) + a (f_11 - f_01)] / res

The map is piecewise bilinear: its derivative in x / y jumps where a point crosses a cell-centre
line (u or v integer); tests keep points away from those lines.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from goirl_ref.nn import as_float


class BilinearCache(NamedTuple):
    rows: np.ndarray        # (B, P, 4) int corner rows (clipped into the grid)
    cols: np.ndarray        # (B, P, 4) int corner columns (clipped)
    weights: np.ndarray     # (B, P, 4) bilinear weights, 0 for corners outside the grid
    corners: np.ndarray     # (B, P, 4, C) corner features f_00, f_01, f_10, f_11 (0 outside)
    frac: np.ndarray        # (B, P, 2) (a, b) fractional parts
    resolution: float
    shape: tuple            # (B, C, H, W) of the feature map


def bilinear_sample_forward(features, points, grid):
    """Sample ``features`` at metric ``points`` (bilinear, zero outside the grid).

    Inputs:
        features: (B, C, H, W) float, one vector per cell of ``grid`` (rows +y, cols +x).
        points: (B, P, 2) float ``(x, y)`` in metres, the frame of ``grid``.
        grid: ``goirl_ref.irl.grid.Grid`` with ``grid.shape == (H, W)``.
    Returns:
        values (B, P, C), cache.
    NaN in ``points`` raises ValueError (a NaN cannot be placed on the grid).
    """
    features = as_float(features)
    points = as_float(points).astype(features.dtype, copy=False)     # the map's float type throughout
    if features.ndim != 4:
        raise ValueError(f"bilinear_sample_forward: features must be (B, C, H, W), got {features.shape}")
    b_, c_, h_, w_ = features.shape
    if tuple(grid.shape) != (h_, w_):
        raise ValueError(f"bilinear_sample_forward: features map is {h_} x {w_} but the grid is "
                         f"{grid.shape[0]} x {grid.shape[1]}")
    if points.ndim != 3 or points.shape[0] != b_ or points.shape[2] != 2:
        raise ValueError(f"bilinear_sample_forward: points must be (B={b_}, P, 2), got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("bilinear_sample_forward: points hold NaN or inf")
    res = grid.resolution
    origin = np.asarray(grid.origin, dtype=points.dtype)
    u = (points[..., 0] - origin[0]) / res - 0.5                        # B, P  (column coordinate)
    v = (points[..., 1] - origin[1]) / res - 0.5                        # B, P  (row coordinate)
    c0 = np.floor(u)
    r0 = np.floor(v)
    a = u - c0
    b = v - r0
    c0 = c0.astype(np.int64)
    r0 = r0.astype(np.int64)
    # corner order f_00, f_01, f_10, f_11 = (r, c), (r, c+1), (r+1, c), (r+1, c+1)
    rows = np.stack([r0, r0, r0 + 1, r0 + 1], axis=-1)                   # B, P, 4
    cols = np.stack([c0, c0 + 1, c0, c0 + 1], axis=-1)                   # B, P, 4
    weights = np.stack([(1 - b) * (1 - a), (1 - b) * a, b * (1 - a), b * a], axis=-1)
    inside = (rows >= 0) & (rows < h_) & (cols >= 0) & (cols < w_)
    rows = np.clip(rows, 0, h_ - 1)
    cols = np.clip(cols, 0, w_ - 1)
    weights = weights * inside
    fmap = features.transpose(0, 2, 3, 1)                                # B, H, W, C
    batch = np.arange(b_)[:, None, None]
    corners = fmap[batch, rows, cols] * inside[..., None]                # B, P, 4, C
    values = np.einsum("bpk,bpkc->bpc", weights, corners)                # B, P, C
    cache = BilinearCache(rows, cols, weights, corners, np.stack([a, b], axis=-1), res,
                          (b_, c_, h_, w_))
    return values, cache


def bilinear_sample_backward(dvalues, cache: BilinearCache):
    """Backward of ``bilinear_sample_forward``: (B, P, C) -> (dfeatures (B, C, H, W), dpoints (B, P, 2))."""
    dvalues = as_float(dvalues)
    b_, c_, h_, w_ = cache.shape
    if dvalues.shape != cache.corners.shape[:2] + (c_,):
        raise ValueError(f"bilinear_sample_backward: dvalues must be {cache.corners.shape[:2] + (c_,)}, "
                         f"got {dvalues.shape}")
    # features: scatter w_jk * dg into the four corner cells (outside corners have w = 0)
    contrib = cache.weights[..., None] * dvalues[:, :, None, :]          # B, P, 4, C
    dfmap = np.zeros((b_, h_, w_, c_), dtype=contrib.dtype)
    batch = np.broadcast_to(np.arange(b_)[:, None, None], cache.rows.shape)
    np.add.at(dfmap, (batch, cache.rows, cache.cols), contrib)
    dfeatures = dfmap.transpose(0, 3, 1, 2)                               # B, C, H, W
    # points: derivative of the bilinear blend in u and v, chain rule through 1/res
    a = cache.frac[..., 0:1]
    b = cache.frac[..., 1:2]
    f00, f01, f10, f11 = (cache.corners[:, :, k] for k in range(4))      # each B, P, C
    dg_du = (1 - b) * (f01 - f00) + b * (f11 - f10)
    dg_dv = (1 - a) * (f10 - f00) + a * (f11 - f01)
    dx = np.sum(dvalues * dg_du, axis=-1) / cache.resolution
    dy = np.sum(dvalues * dg_dv, axis=-1) / cache.resolution
    return np.ascontiguousarray(dfeatures), np.stack([dx, dy], axis=-1)
