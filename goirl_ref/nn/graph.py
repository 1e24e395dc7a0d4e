"""Graph message passing on edge lists: gather, scatter-add, segment max, segment softmax.

The fusion layers of the context encoder (App. A.1: A2L, L2A, D2L, L2D, A2A graph attention; LaneConv
``C_L = sum_i Upsilon_i U Theta_i``; PointDA max-pooling over the eight dilated neighbours) are all built
from four primitives on an edge list ``(src_e, dst_e)``:

    gather        m_e  = x[src_e]                          (read node features onto edges)
    scatter_add   y_n  = sum_{e: dst_e = n} m_e            (Upsilon U: sum messages into nodes)
    segment_max   y_n  = max_{e: dst_e = n} m_e            (PointDA max-pooling)
    segment_soft  a_e  = exp(s_e) / sum_{e': dst_e' = dst_e} exp(s_e')   (attention weights)

Every op is a pure ``*_forward`` / ``*_backward`` pair; no Python loop touches a node or an edge.
Sums over segments are one sparse product ``S @ m`` with the 0/1 matrix ``S_{n,e} = [index_e = n]``
(``scipy.sparse`` CSR, built in O(E) per call: ``np.add.at`` is 10-20 x slower on E ~ 1e5 rows), maxima
are run-length reductions (``np.maximum.reduceat``) over the entries sorted by segment (no sort when the
ids already come sorted, as the batch's DA edges do). Index arrays are validated (integer, 1-D, in
range) and raise ``ValueError`` naming the argument. NaN and inf in the float inputs propagate
(documented per op). Float inputs keep their dtype (float32 in, float32 out); others become float64.
"""
from typing import NamedTuple

import numpy as np
from scipy import sparse

from .dtypes import as_float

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


_float = as_float


def _rows(name, x, op):
    x = _float(x)
    if x.ndim < 1:
        raise ValueError(f"{op}: {name} must have at least one axis (entries first), got a scalar")
    return x


def segment_sum(values, index, n_out):
    """``out_n = sum_{e: index_e = n} values_e`` as one CSR product (the kernel of every scatter here).

    ``S`` (n_out, E) has a 1 at (index_e, e); its rows list the entries in increasing e, so each sum runs
    in entry order (the order ``np.add.at`` uses). Inputs: values (E, ...) float, index (E,) int64
    (already validated), n_out int. Returns (n_out, ...) in the dtype of ``values``.
    """
    if values.size == 0:
        return np.zeros((n_out,) + values.shape[1:], dtype=values.dtype)
    flat = values.reshape(values.shape[0], -1)
    counts = np.bincount(index, minlength=n_out)
    indptr = np.concatenate([[0], np.cumsum(counts)])
    entries = np.argsort(index, kind="stable") if np.any(index[1:] < index[:-1]) else np.arange(len(index))
    S = sparse.csr_matrix((np.ones(len(index), dtype=values.dtype), entries, indptr),
                          shape=(n_out, len(index)))
    return np.asarray(S @ flat).reshape((n_out,) + values.shape[1:])


# ---------------------------------------------------------------------------------------------------
# gather / scatter-add: each other's adjoint
# ---------------------------------------------------------------------------------------------------

class GatherCache(NamedTuple):
    index: np.ndarray   # (E,) int
    n_rows: int         # N


def gather_forward(x, index):
    """``out_e = x[index_e]`` (read node features onto edges).

    Backward: ``dx_n = sum_{e: index_e = n} dout_e`` (a scatter-add, ``segment_sum``).

    Inputs: x (N, F) (any trailing shape), index (E,) int in [0, N).
    Returns: out (E, F), cache. NaN/inf in ``x`` propagate to the rows that read them.
    """
    x = _rows("x", x, "gather_forward")
    index = _check_index("index", index, None, x.shape[0], "gather_forward")
    return x[index], GatherCache(index, x.shape[0])


def gather_backward(dout, cache):
    """dout (E, F) -> dx (N, F)."""
    return segment_sum(_float(dout), cache.index, cache.n_rows)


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
    return segment_sum(src, index, n_out), ScatterAddCache(index)


def scatter_add_backward(dout, cache):
    """dout (n_out, F) -> dsrc (E, F)."""
    return _float(dout)[cache.index]


# ---------------------------------------------------------------------------------------------------
# segment max (sort-based)
# ---------------------------------------------------------------------------------------------------

def _run_max(xs, starts, counts):
    """Max of each run of consecutive rows of ``xs`` (E, M): runs start at ``starts`` with ``counts`` rows.

    Short runs (the DA lattice: <= 32 edges per node) go through a (max count, S, M) buffer padded with
    -inf and one ``max`` over its first axis, about 2 x faster than ``np.maximum.reduceat`` along axis 0;
    long or very uneven runs (the buffer would exceed 2 E rows) use ``reduceat``."""
    k_max, n_runs = int(counts.max()), len(starts)
    if k_max * n_runs > 2 * len(xs):
        return np.maximum.reduceat(xs, starts, axis=0)
    run = np.repeat(np.arange(n_runs), counts)
    buf = np.empty((k_max, n_runs, xs.shape[1]), dtype=xs.dtype)
    buf[np.arange(len(xs)) - starts[run], run] = xs
    buf[np.arange(k_max)[:, None] >= counts[None, :]] = -np.inf                   # only the padding slots
    return buf.max(axis=0)      # NaN propagates; -inf padding never wins over an entry (ties keep -inf)


def _segment_max_2d(x2, segment, want_argmax=True):
    """Max and first arg-max of the rows of ``x2`` (E, M) grouped by ``segment`` (E,).

    Sort the entries by segment (stable, so ties keep their original order; skipped when ``segment``
    is already sorted), reduce each run of equal ids (``_run_max``), and mark the entries that attain
    their run's max (NaN counts as attaining a NaN max). Nearly always exactly one entry per
    (run, column) attains it; its position comes from ``np.nonzero`` of the mask. With ties only the
    first attaining entry is kept (a within-run cumulative count, computed only when a tie exists).
    Returns (present (S,) segment ids with entries, seg_max (S, M), argmax (S, M) original entry ids,
    or None without ``want_argmax``).
    """
    sort = bool(np.any(segment[1:] < segment[:-1]))
    order = np.argsort(segment, kind="stable") if sort else None
    seg_sorted = segment[order] if sort else segment
    xs = x2[order] if sort else x2                                               # (E, M)
    starts = np.flatnonzero(np.r_[True, seg_sorted[1:] != seg_sorted[:-1]])       # (S,)
    counts = np.diff(np.r_[starts, len(seg_sorted)])
    seg_max = _run_max(xs, starts, counts)                                        # (S, M)
    if not want_argmax:
        return seg_sorted[starts], seg_max, None
    spread = np.repeat(seg_max, counts, axis=0)                                   # (E, M)
    attains = xs == spread
    if np.isnan(seg_max).any():
        attains |= np.isnan(xs) & np.isnan(spread)
    if np.count_nonzero(attains) > seg_max.size:             # some (run, column) ties: keep the first
        running = np.cumsum(attains, axis=0, dtype=np.int64)
        before = np.repeat(running[starts] - attains[starts], counts, axis=0)
        attains &= (running - before) == 1
    rows, cols = np.nonzero(attains)                    # row-major: per column, the runs in order
    first = rows[np.argsort(cols, kind="stable")].reshape(x2.shape[1], len(starts)).T   # (S, M)
    return seg_sorted[starts], seg_max, (order[first] if sort else first)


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
    out = np.zeros((n_segments, x2.shape[1]), dtype=x.dtype)
    if x.shape[0] == 0:
        present, argmax = np.zeros(0, np.int64), np.zeros((0, x2.shape[1]), np.int64)
    else:
        present, seg_max, argmax = _segment_max_2d(x2, segment)
        out[present] = seg_max
    return out.reshape((n_segments,) + x.shape[1:]), SegmentMaxCache(present, argmax, x.shape)


def segment_max_backward(dout, cache):
    """dout (n_segments, F) -> dx (E, F)."""
    n_entries = cache.x_shape[0]
    dout = _float(dout)
    dout2 = dout.reshape(dout.shape[0], int(np.prod(dout.shape[1:])))  # n_segments, M
    dx = np.zeros((n_entries, dout2.shape[1]), dtype=dout.dtype)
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
    shift = np.zeros((n_segments, s2.shape[1]), dtype=s2.dtype)
    if s2.shape[0]:
        present, seg_max, _ = _segment_max_2d(s2, segment, want_argmax=False)
        shift[present] = seg_max
    with np.errstate(invalid="ignore"):                 # -inf - -inf -> NaN is the documented result
        e = np.exp(s2 - shift[segment])                                         # E, H
    denom = segment_sum(e, segment, n_segments)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = (e / denom[segment]).reshape(scores.shape)
    return p, SegmentSoftmaxCache(p, segment, n_segments)


def segment_softmax_backward(dout, cache):
    """dout shaped like p -> dscores shaped like scores."""
    p_dout = cache.p * _float(dout)                                             # E, [H]
    per_segment = segment_sum(p_dout, cache.segment, cache.n_segments)
    return p_dout - cache.p * per_segment[cache.segment]
