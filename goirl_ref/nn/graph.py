"""Graph message passing on edge lists: gather, scatter-add, segment max, segment softmax.

The fusion layers of the context encoder (App. A.1: A2L, L2A, D2L, L2D, A2A graph attention; LaneConv
``C_L = sum_i Upsilon_i U Theta_i``; PointDA max-pooling over the eight dilated neighbours) are all built
from four primitives on an edge list ``(src_e, dst_e)``:

    gather        m_e  = x[src_e]                          (read node features onto edges)
    scatter_add   y_n  = sum_{e: dst_e = n} m_e            (Upsilon U: sum messages into nodes)
    segment_max   y_n  = max_{e: dst_e = n} m_e            (PointDA max-pooling)
    segment_soft  a_e  = exp(s_e) / sum_{e': dst_e' = dst_e} exp(s_e')   (attention weights)

Every op is a pure ``*_forward`` / ``*_backward`` pair, vectorised with ``np.add.at`` and sort-based
segment reductions (``np.maximum.reduceat``); no Python loop touches a node or an edge. Index arrays
are validated (integer, 1-D, in range) and raise ``ValueError`` naming the argument. NaN and inf in the
float inputs propagate (documented per op).
"""
from typing import NamedTuple

import numpy as np

from .params import DTYPE


def _check_index(name, index, n_entries, n_range, op):
    """Validate an int index array of shape (n_entries,) with values in [0, n_range)."""
    index = np.asarray(index)
    if index.ndim != 1 or (n_entries is not None and index.shape[0] != n_entries):
        want = f"({n_entries},)" if n_entries is not None else "(E,)"
        raise ValueError(f"{op}: {name} must have shape {want}, got {index.shape}")
    if index.size and index.dtype.kind not in "iu":
        raise ValueError(f"{op}: {name} must hold integers, got dtype {index.dtype}")
    index = index.astype(np.int64, copy=False)
    if index.size and (index.min() < 0 or index.max() >= n_range):
        raise ValueError(f"{op}: {name} values must lie in [0, {n_range}), got range "
                         f"[{index.min()}, {index.max()}]")
    return index


def _check_count(name, n, op):
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"{op}: {name} must be a non-negative int, got {n!r}")
    return int(n)


def _rows(name, x, op):
    x = np.asarray(x, dtype=DTYPE)
    if x.ndim < 1:
        raise ValueError(f"{op}: {name} must have at least one axis (entries first), got a scalar")
    return x


# ---------------------------------------------------------------------------------------------------
# gather / scatter-add: each other's adjoint
# ---------------------------------------------------------------------------------------------------

class GatherCache(NamedTuple):
    index: np.ndarray   # (E,) int
    n_rows: int         # N


def gather_forward(x, index):
    """``out_e = x[index_e]`` (read node features onto edges).

    Backward: ``dx_n = sum_{e: index_e = n} dout_e`` (a scatter-add, ``np.add.at``).

    Inputs: x (N, F) (any trailing shape), index (E,) int in [0, N).
    Returns: out (E, F), cache. NaN/inf in ``x`` propagate to the rows that read them.
    """
    x = _rows("x", x, "gather_forward")
    index = _check_index("index", index, None, x.shape[0], "gather_forward")
    return x[index], GatherCache(index, x.shape[0])


def gather_backward(dout, cache):
    """dout (E, F) -> dx (N, F)."""
    dout = np.asarray(dout, dtype=DTYPE)
    dx = np.zeros((cache.n_rows,) + dout.shape[1:], dtype=DTYPE)
    np.add.at(dx, cache.index, dout)
    return dx


class ScatterAddCache(NamedTuple):
    index: np.ndarray   # (E,) int


def scatter_add_forward(src, index, n_out):
    """``out_n = sum_{e: index_e = n} src_e`` (sum edge messages into their destination node).

    Backward: ``dsrc_e = dout[index_e]`` (a gather). Rows ``n`` that no edge points to are 0.

    Inputs: src (E, F) (any trailing shape), index (E,) int in [0, n_out), n_out int.
    Returns: out (n_out, F), cache. NaN/inf in ``src`` propagate into their destination row.
    """
    src = _rows("src", src, "scatter_add_forward")
    n_out = _check_count("n_out", n_out, "scatter_add_forward")
    index = _check_index("index", index, src.shape[0], n_out, "scatter_add_forward")
    out = np.zeros((n_out,) + src.shape[1:], dtype=DTYPE)
    np.add.at(out, index, src)
    return out, ScatterAddCache(index)


def scatter_add_backward(dout, cache):
    """dout (n_out, F) -> dsrc (E, F)."""
    return np.asarray(dout, dtype=DTYPE)[cache.index]


# ---------------------------------------------------------------------------------------------------
# segment max (sort-based)
# ---------------------------------------------------------------------------------------------------

def _segment_max_2d(x2, segment):
    """Max and first arg-max of the rows of ``x2`` (E, M) grouped by ``segment`` (E,).

    Sort the entries by segment (stable, so ties keep their original order), reduce each run of equal
    ids with ``np.maximum.reduceat``, and find the first position in the run that attains the max
    (NaN counts as attaining a NaN max). Returns (present (S,) segment ids with entries,
    seg_max (S, M), argmax (S, M) original entry ids).
    """
    n_entries = x2.shape[0]
    order = np.argsort(segment, kind="stable")
    seg_sorted = segment[order]
    starts = np.flatnonzero(np.r_[True, seg_sorted[1:] != seg_sorted[:-1]])   # (S,)
    run_of = np.cumsum(np.r_[True, seg_sorted[1:] != seg_sorted[:-1]]) - 1     # (E,) run id per sorted entry
    xs = x2[order]                                                              # (E, M)
    seg_max = np.maximum.reduceat(xs, starts, axis=0)                           # (S, M)
    spread = seg_max[run_of]                                                    # (E, M)
    attains = (xs == spread) | (np.isnan(xs) & np.isnan(spread))
    position = np.where(attains, np.arange(n_entries)[:, None], n_entries)
    first = np.minimum.reduceat(position, starts, axis=0)                       # (S, M) sorted positions
    return seg_sorted[starts], seg_max, order[first]


class SegmentMaxCache(NamedTuple):
    present: np.ndarray   # (S,) ids of the non-empty segments
    argmax: np.ndarray    # (S, M) entry id of the max per (segment, feature column)
    x_shape: tuple        # (E, F...)


def segment_max_forward(x, segment, n_segments):
    """``out_{n,f} = max_{e: segment_e = n} x_{e,f}`` (PointDA max-pooling of neighbour messages).

    Backward: the whole upstream gradient of ``out_{n,f}`` goes to the arg-max entry,
    ``dx_{e,f} = dout_{n,f} [e = argmax_{e': segment_e' = n} x_{e',f}]``. On ties the *first* entry
    (lowest index) gets it. An empty segment gives ``out = 0`` (as ``torch_scatter.scatter_max``) and
    passes no gradient. A NaN entry makes its (segment, feature) max NaN and takes the gradient.

    Inputs: x (E, F) (any trailing shape), segment (E,) int in [0, n_segments), n_segments int.
    Returns: out (n_segments, F), cache.
    """
    x = _rows("x", x, "segment_max_forward")
    n_segments = _check_count("n_segments", n_segments, "segment_max_forward")
    segment = _check_index("segment", segment, x.shape[0], n_segments, "segment_max_forward")
    x2 = x.reshape(x.shape[0], int(np.prod(x.shape[1:])))  # E, M
    out = np.zeros((n_segments, x2.shape[1]), dtype=DTYPE)
    if x.shape[0] == 0:
        present, argmax = np.zeros(0, np.int64), np.zeros((0, x2.shape[1]), np.int64)
    else:
        present, seg_max, argmax = _segment_max_2d(x2, segment)
        out[present] = seg_max
    return out.reshape((n_segments,) + x.shape[1:]), SegmentMaxCache(present, argmax, x.shape)


def segment_max_backward(dout, cache):
    """dout (n_segments, F) -> dx (E, F)."""
    n_entries = cache.x_shape[0]
    dout = np.asarray(dout, dtype=DTYPE)
    dout2 = dout.reshape(dout.shape[0], int(np.prod(dout.shape[1:])))  # n_segments, M
    dx = np.zeros((n_entries, dout2.shape[1]), dtype=DTYPE)
    columns = np.arange(dout2.shape[1])[None, :]
    dx[cache.argmax, columns] = dout2[cache.present]   # (entry, column) pairs are distinct: no add.at
    return dx.reshape(cache.x_shape)


# ---------------------------------------------------------------------------------------------------
# segment softmax (graph attention weights)
# ---------------------------------------------------------------------------------------------------

class SegmentSoftmaxCache(NamedTuple):
    p: np.ndarray         # (E,) or (E, H) attention weights
    segment: np.ndarray   # (E,) int
    n_segments: int


def segment_softmax_forward(scores, segment, n_segments):
    """``p_e = exp(s_e - m_n) / sum_{e': segment_e' = n} exp(s_e' - m_n)``, ``n = segment_e``,
    ``m_n = max_{e: segment_e = n} s_e`` (the max shift changes nothing but overflow; not differentiated).

    Backward: ``ds_e = p_e (dp_e - sum_{e': segment_e' = n} p_e' dp_e')`` (the softmax Jacobian
    restricted to each segment).

    Inputs: scores (E,) or (E, H) (H heads, each normalised separately), segment (E,) int,
            n_segments int (empty segments are allowed and simply hold no entries).
    Returns: p shaped like scores, cache. Each non-empty segment sums to 1 per head. A NaN score makes
    its whole segment NaN (that head); a segment whose scores are all -inf, or that holds +inf, gives
    NaN, as ``torch.softmax`` does.
    """
    scores = _rows("scores", scores, "segment_softmax_forward")
    if scores.ndim > 2:
        raise ValueError(f"segment_softmax_forward: scores must be (E,) or (E, H), got {scores.shape}")
    n_segments = _check_count("n_segments", n_segments, "segment_softmax_forward")
    segment = _check_index("segment", segment, scores.shape[0], n_segments, "segment_softmax_forward")
    s2 = scores.reshape(scores.shape[0], int(np.prod(scores.shape[1:])))  # E, H
    shift = np.zeros((n_segments, s2.shape[1]), dtype=DTYPE)
    if s2.shape[0]:
        present, seg_max, _ = _segment_max_2d(s2, segment)
        shift[present] = seg_max
    with np.errstate(invalid="ignore"):                 # -inf - -inf -> NaN is the documented result
        e = np.exp(s2 - shift[segment])                                         # E, H
    denom = np.zeros_like(shift)
    np.add.at(denom, segment, e)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = (e / denom[segment]).reshape(scores.shape)
    return p, SegmentSoftmaxCache(p, segment, n_segments)


def segment_softmax_backward(dout, cache):
    """dout shaped like p -> dscores shaped like scores."""
    dout = np.asarray(dout, dtype=DTYPE)
    p_dout = cache.p * dout                                                     # E, [H]
    per_segment = np.zeros((cache.n_segments,) + p_dout.shape[1:], dtype=DTYPE)
    np.add.at(per_segment, cache.segment, p_dout)
    return p_dout - cache.p * per_segment[cache.segment]
