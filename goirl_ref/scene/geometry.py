"""Plane geometry shared by the scene code and the decoder: polyline resampling, normals and offsets,
angle wrapping, the Bernstein basis of Bezier curves.

* ``resample_polyline_by_count``: a fixed number of points equally spaced by arclength (as av2's
  ``interp_arc``; the Argoverse 2 reader).
* ``resample_polylines_by_spacing``: every polyline of a list at once, cut into the fewest equal
  arclength steps of at most ``spacing`` (one ``np.interp`` over the polylines laid end to end);
  ``resample_polyline_by_spacing`` is its one-polyline form. The callers (preprocessing, the lane
  graph of the traffic model, the synthetic layouts) lay out the joint arclength axis in two ways
  that differ only in rounding; ``axis`` keeps each caller's numbers bit for bit.
* ``left_normals`` / ``offset_polyline``: unit normals to the left of the direction of travel and
  the polyline shifted along them.
* ``wrap_angle``: angles to (-pi, pi].
* ``bernstein_basis``: Eq. (8), used by the synthetic junction connectors and the decoder's Bezier
  trajectories (``decoder.bezier`` imports it from here).

Nothing here imports the project beyond ``goirl_ref.nn.DTYPE``.
"""
from __future__ import annotations

from math import comb

import numpy as np

from goirl_ref.nn import DTYPE

AXES = ("shifted", "running")


def wrap_angle(a):
    """Angles wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=DTYPE), 2.0 * np.pi)


def resample_polyline_by_count(points: np.ndarray, n_points: int) -> np.ndarray:
    """``n_points`` points equally spaced by arc length along a (P, 2) polyline (as av2's ``interp_arc``).

    The first and last points are kept; repeated points are harmless; a polyline of zero length gives
    ``n_points`` copies of its point. Returns (n_points, 2) float64.
    """
    points = np.asarray(points, dtype=DTYPE)
    if points.ndim != 2 or points.shape[0] < 1 or n_points < 2:
        raise ValueError(f"resample_polyline_by_count: need (P >= 1, 2) points and n_points >= 2, "
                         f"got {points.shape} and {n_points}")
    step = np.linalg.norm(np.diff(points, axis=0), axis=1)                  # (P-1,)
    keep = np.concatenate([[True], step > 0])                               # drop zero-length segments
    points, arc = points[keep], np.concatenate([[0.0], np.cumsum(step[step > 0])])
    if arc[-1] == 0.0:
        return np.repeat(points[:1], n_points, axis=0)
    s = np.linspace(0.0, arc[-1], n_points)
    return np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])], axis=1)


def resample_polylines_by_spacing(polylines, spacing: float, axis: str = "shifted", arc_jitter: float = 0.0,
                                  return_length: bool = False):
    """Resample each (P_j, 2) polyline at ``n_j = ceil(length_j / spacing)`` (>= 1) equal arclength steps.

    Vectorised over all polylines: they are laid end to end on one arclength axis, 1 m apart, and
    interpolated with a single ``np.interp``. The two layouts of that axis give the same points up to
    rounding; each caller keeps its own so its numbers stay bit-identical:

    * ``axis="shifted"`` (preprocessing): each polyline's own arclength shifted by the total length
      (+ 1 m gaps) before it; steps ``n_j = ceil(length_j / spacing - 1e-9)``; sample k at
      ``offset_j + length_j k / n_j``.
    * ``axis="running"`` (lane graph, layouts): one running sum of segment lengths (1 m across a
      polyline boundary) plus ``arc_jitter`` times the point index (keeps the axis strictly increasing
      over repeated points); ``n_j = ceil(length_j / spacing)``; sample k at ``start_j + k (length_j / n_j)``.

    Returns ``(points (sum_j (n_j + 1), 2), n_steps (J,) int)``, polyline j owning ``n_j + 1`` points,
    and with ``return_length`` also ``length (J,)`` as measured on the axis.
    """
    if axis not in AXES:
        raise ValueError(f"resample_polylines_by_spacing: axis must be one of {AXES}, got {axis!r}")
    counts = np.array([len(p) for p in polylines], dtype=np.int64)
    pts = np.concatenate(polylines).astype(DTYPE)                                # P, 2
    owner = np.repeat(np.arange(len(polylines)), counts)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    if axis == "shifted":
        step = np.hypot(*np.diff(pts, axis=0).T) * (owner[1:] == owner[:-1])    # 0 across polylines
        arc = np.concatenate([[0.0], np.cumsum(step)])
        arc = arc - arc[first][owner]                                           # arc length within polyline
        length = arc[first + counts - 1]
        n_steps = np.maximum(1, np.ceil(length / spacing - 1e-9)).astype(np.int64)
        offset = np.concatenate([[0.0], np.cumsum(length + 1.0)[:-1]])
        sample_owner = np.repeat(np.arange(len(polylines)), n_steps + 1)
        k = np.arange(sample_owner.size) - np.repeat(np.cumsum(n_steps + 1) - (n_steps + 1), n_steps + 1)
        t = offset[sample_owner] + length[sample_owner] * k / n_steps[sample_owner]
        arc = arc + offset[owner]
    else:
        seg = np.where(owner[1:] == owner[:-1], np.hypot(*np.diff(pts, axis=0).T), 1.0)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        if arc_jitter:
            arc = arc + arc_jitter * np.arange(len(pts))
        start = arc[first]
        length = arc[first + counts - 1] - start
        n_steps = np.maximum(np.ceil(length / spacing), 1).astype(np.int64)
        sample_owner = np.repeat(np.arange(len(polylines)), n_steps + 1)
        k = np.arange(sample_owner.size) - (np.cumsum(n_steps + 1) - (n_steps + 1))[sample_owner]
        t = start[sample_owner] + k * (length / n_steps)[sample_owner]
    points = np.stack([np.interp(t, arc, pts[:, 0]), np.interp(t, arc, pts[:, 1])], axis=1)
    return (points, n_steps, length) if return_length else (points, n_steps)


def resample_polyline_by_spacing(points, spacing: float) -> np.ndarray:
    """(P, 2) polyline -> (M, 2) points equally spaced along its arclength, step <= ``spacing``
    (``resample_polylines_by_spacing`` of one polyline, ``axis="running"``)."""
    return resample_polylines_by_spacing([np.asarray(points, dtype=DTYPE)], spacing, axis="running")[0]


def left_normals(points) -> np.ndarray:
    """(P, 2) unit normals pointing to the left of the direction of travel (central differences)."""
    d = np.empty_like(points)
    d[1:-1] = points[2:] - points[:-2]
    d[0], d[-1] = points[1] - points[0], points[-1] - points[-2]
    d /= np.hypot(d[:, 0], d[:, 1])[:, None]
    return np.stack([-d[:, 1], d[:, 0]], axis=1)


def offset_polyline(points, offset: float) -> np.ndarray:
    """The polyline shifted ``offset`` metres to its left (negative: to the right)."""
    return points + offset * left_normals(points)


def bernstein_basis(n, t, powers_by_column: bool = False) -> np.ndarray:
    """Eq. (8): ``b_{i,n}(t) = \\binom{n}{i} t^i (1 - t)^{n-i}``, ``i = 0 .. n``.

    Properties (tested): the rows sum to 1 (partition of unity), ``b(0) = e_0`` and ``b(1) = e_n``
    (the curve starts at ``p_0`` and ends at ``p_n``), every entry lies in ``[0, 1]``.

    The powers are evaluated as one broadcast ``t ** i`` (the decoder) or, with ``powers_by_column``,
    column by column with scalar exponents (numpy squares by a product there; the synthetic junction
    connectors, whose committed toy scenes depend on those last bits). Both agree to ~1e-16.

    Inputs:
        n: int >= 1, the degree (the paper uses n = 5; the synthetic junction connectors n = 3).
        t: (T,) floats in [0, 1].
        powers_by_column: bool, see above.
    Returns:
        (T, n+1) float64 matrix ``M[s, i] = b_{i,n}(t_s)``.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"bernstein_basis: degree n must be an int >= 1, got {n!r}")
    n = int(n)
    t = np.asarray(t, dtype=DTYPE)
    if t.ndim != 1:
        raise ValueError(f"bernstein_basis: t must be 1-D, got shape {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(t < 0.0) or np.any(t > 1.0):
        raise ValueError("bernstein_basis: t must hold finite values in [0, 1]")
    i = np.arange(n + 1)                                           # n+1
    binom = np.array([comb(n, k) for k in range(n + 1)], dtype=DTYPE)
    # t**0 = 1 and (1-t)**0 = 1 also at t = 0 / t = 1 (numpy: 0.0**0 == 1.0)
    if powers_by_column:
        return np.stack([binom[k] * t ** k * (1.0 - t) ** (n - k) for k in range(n + 1)], axis=1)
    return binom * t[:, None] ** i * (1.0 - t[:, None]) ** (n - i)  # T, n+1
