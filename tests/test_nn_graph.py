"""goirl_ref.nn.graph: gather, scatter-add, segment max, segment softmax vs torch and finite differences."""
import numpy as np
import pytest

from goirl_ref.nn.graph import (
    gather_forward, gather_backward, scatter_add_forward, scatter_add_backward,
    segment_max_forward, segment_max_backward, segment_softmax_forward, segment_softmax_backward,
)
from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads

N, E, F = 5, 9, 3


def edges(rng, n_entries=E, n_segments=N, leave_empty=(3,)):
    """Random segment ids in [0, n_segments) that never use the ids in ``leave_empty``."""
    allowed = np.setdiff1d(np.arange(n_segments), leave_empty)
    return rng.choice(allowed, size=n_entries)


# --------------------------------------------------------------------------------------------- gather

def test_gather_forward_backward_vs_torch(rng, torch):
    x, index = rng.normal(size=(N, F)), edges(rng)
    out, cache = gather_forward(x, index)
    dout = rng.normal(size=out.shape)
    t_out, t_grads = torch_grads(lambda x, index: torch.index_select(x, 0, index), {"x": x, "index": index},
                                 dout, torch=torch)
    assert_close(out, t_out, name="gather out")
    assert_close(gather_backward(dout, cache), t_grads["x"], name="gather dx")
    assert np.all(gather_backward(dout, cache)[3] == 0.0)   # node 3 is read by no edge


def test_gather_finite_differences_and_readonly(rng):
    x, index = rng.normal(size=(N, F)), edges(rng)
    dout = rng.normal(size=(E, F))
    x_ro, index_ro, dout_ro = readonly(x, index, dout)
    out, cache = gather_forward(x_ro, index_ro)
    dx = gather_backward(dout_ro, cache)
    num = numerical_grad(lambda v: gather_forward(v, index)[0], x, dout)
    assert rel_error(dx, num) < 1e-7
    assert np.array_equal(x_ro, x) and np.array_equal(dout_ro, dout)
    assert np.array_equal(gather_backward(dout_ro, cache), dx)   # cache untouched by the first call


# ---------------------------------------------------------------------------------------- scatter-add

def test_scatter_add_forward_backward_vs_torch(rng, torch):
    src, index = rng.normal(size=(E, F)), edges(rng)
    out, cache = scatter_add_forward(src, index, N)
    dout = rng.normal(size=out.shape)
    t_out, t_grads = torch_grads(lambda src, index: torch.zeros(N, F).index_add(0, index, src),
                                 {"src": src, "index": index}, dout, torch=torch)
    assert_close(out, t_out, name="scatter_add out")
    assert np.all(out[3] == 0.0)
    assert_close(scatter_add_backward(dout, cache), t_grads["src"], name="scatter_add dsrc")


def test_scatter_add_finite_differences_and_readonly(rng):
    src, index = rng.normal(size=(E, F)), edges(rng)
    dout = rng.normal(size=(N, F))
    src_ro, index_ro, dout_ro = readonly(src, index, dout)
    _, cache = scatter_add_forward(src_ro, index_ro, N)
    dsrc = scatter_add_backward(dout_ro, cache)
    num = numerical_grad(lambda v: scatter_add_forward(v, index, N)[0], src, dout)
    assert rel_error(dsrc, num) < 1e-7
    assert np.array_equal(src_ro, src)


def test_gather_and_scatter_add_are_adjoint(rng):
    # <gather(x), y> == <x, scatter_add(y)>: the two ops are each other's transpose
    x, y, index = rng.normal(size=(N, F)), rng.normal(size=(E, F)), edges(rng)
    lhs = np.sum(gather_forward(x, index)[0] * y)
    rhs = np.sum(x * scatter_add_forward(y, index, N)[0])
    assert abs(lhs - rhs) < 1e-12 * (abs(lhs) + 1)


def test_gather_and_scatter_add_nan_reaches_only_its_rows():
    x = np.array([[1.0], [np.nan], [3.0]])
    out, _ = gather_forward(x, np.array([0, 1, 2, 1]))
    assert np.array_equal(np.isnan(out[:, 0]), [False, True, False, True])
    total, _ = scatter_add_forward(out, np.array([0, 0, 1, 2]), 3)
    assert np.isnan(total[0, 0]) and total[1, 0] == 3.0 and np.isnan(total[2, 0])


# ---------------------------------------------------------------------------------------- segment max

def torch_segment_max(torch, x, segment, n_segments):
    idx = segment.view(-1, *([1] * (x.dim() - 1))).expand_as(x)
    return torch.zeros((n_segments,) + tuple(x.shape[1:])).scatter_reduce(0, idx, x, reduce="amax",
                                                                         include_self=False)


def test_segment_max_forward_backward_vs_torch(rng, torch):
    x, segment = rng.normal(size=(E, F)), edges(rng)   # continuous values: no ties
    out, cache = segment_max_forward(x, segment, N)
    dout = rng.normal(size=out.shape)
    t_out, t_grads = torch_grads(lambda x, segment: torch_segment_max(torch, x, segment, N),
                                 {"x": x, "segment": segment}, dout, torch=torch)
    assert_close(out, t_out, name="segment_max out")
    assert np.all(out[3] == 0.0)                       # empty segment -> 0
    assert_close(segment_max_backward(dout, cache), t_grads["x"], name="segment_max dx")


def test_segment_max_negative_values_and_trailing_shape(rng):
    # all-negative entries: the max must be negative (not the 0 of an empty segment)
    x = -1.0 - rng.random(size=(E, 2, 2))
    segment = edges(rng)
    out, _ = segment_max_forward(x, segment, N)
    expected = np.zeros((N, 2, 2))
    for n in np.unique(segment):                       # readable reference loop in the test only
        expected[n] = x[segment == n].max(axis=0)
    assert np.array_equal(out, expected)
    assert np.all(out[np.unique(segment)] < 0)


def test_segment_max_finite_differences_and_readonly(rng):
    x, segment = rng.normal(size=(E, F)), edges(rng)
    dout = rng.normal(size=(N, F))
    x_ro, seg_ro, dout_ro = readonly(x, segment, dout)
    _, cache = segment_max_forward(x_ro, seg_ro, N)
    dx = segment_max_backward(dout_ro, cache)
    num = numerical_grad(lambda v: segment_max_forward(v, segment, N)[0], x, dout)
    assert rel_error(dx, num) < 1e-7
    assert np.array_equal(x_ro, x)


def test_segment_max_ties_send_gradient_to_first_entry():
    x = np.array([[2.0, 1.0], [5.0, 7.0], [5.0, 7.0], [4.0, 9.0]])
    segment = np.array([1, 0, 0, 0])
    out, cache = segment_max_forward(x, segment, 2)
    assert np.array_equal(out, [[5.0, 9.0], [2.0, 1.0]])
    dx = segment_max_backward(np.array([[10.0, 20.0], [30.0, 40.0]]), cache)
    assert np.array_equal(dx, [[30.0, 40.0], [10.0, 0.0], [0.0, 0.0], [0.0, 20.0]])


def test_segment_max_nan_propagates_to_its_segment_only():
    x = np.array([[1.0], [np.nan], [3.0], [0.5]])
    out, cache = segment_max_forward(x, np.array([0, 0, 0, 1]), 3)
    assert np.isnan(out[0, 0]) and out[1, 0] == 0.5 and out[2, 0] == 0.0
    dx = segment_max_backward(np.array([[1.0], [2.0], [3.0]]), cache)
    assert np.array_equal(dx, [[0.0], [1.0], [0.0], [2.0]])     # the NaN entry takes the gradient


def test_segment_max_no_entries():
    out, cache = segment_max_forward(np.zeros((0, 3)), np.zeros(0, dtype=np.int64), 2)
    assert np.array_equal(out, np.zeros((2, 3)))
    assert segment_max_backward(np.ones((2, 3)), cache).shape == (0, 3)


# ------------------------------------------------------------------------------------ segment softmax

def torch_segment_softmax(torch, s, segment, n_segments):
    """The torch_geometric ``softmax(src, index)`` formulation with scatter_reduce / index_add."""
    idx = segment.view(-1, *([1] * (s.dim() - 1))).expand_as(s)
    zeros = torch.zeros((n_segments,) + tuple(s.shape[1:]))
    shift = zeros.scatter_reduce(0, idx, s.detach(), reduce="amax", include_self=False)
    e = torch.exp(s - shift[segment])
    return e / zeros.index_add(0, segment, e)[segment]


@pytest.mark.parametrize("shape", [(E,), (E, 2)], ids=["E", "E,H"])
def test_segment_softmax_vs_torch(rng, torch, shape):
    scores, segment = rng.normal(size=shape), edges(rng)
    p, cache = segment_softmax_forward(scores, segment, N)
    dout = rng.normal(size=p.shape)
    t_p, t_grads = torch_grads(lambda scores, segment: torch_segment_softmax(torch, scores, segment, N),
                               {"scores": scores, "segment": segment}, dout, torch=torch)
    assert_close(p, t_p, name="segment_softmax p")
    assert_close(segment_softmax_backward(dout, cache), t_grads["scores"], name="segment_softmax ds")
    sums = scatter_add_forward(p.reshape(E, -1), segment, N)[0]
    assert_close(sums[np.unique(segment)], np.ones((len(np.unique(segment)), sums.shape[1])))


@pytest.mark.parametrize("shape", [(E,), (E, 2)], ids=["E", "E,H"])
def test_segment_softmax_finite_differences_and_readonly(rng, shape):
    scores, segment = rng.normal(size=shape), edges(rng)
    dout = rng.normal(size=shape)
    s_ro, seg_ro, dout_ro = readonly(scores, segment, dout)
    _, cache = segment_softmax_forward(s_ro, seg_ro, N)
    ds = segment_softmax_backward(dout_ro, cache)
    num = numerical_grad(lambda v: segment_softmax_forward(v, segment, N)[0], scores, dout)
    assert rel_error(ds, num) < 1e-7
    assert np.array_equal(s_ro, scores) and np.array_equal(dout_ro, dout)
    assert np.array_equal(segment_softmax_backward(dout_ro, cache), ds)


def test_segment_softmax_is_max_shifted():
    # exp(1000) overflows; the max shift keeps it exact
    p, _ = segment_softmax_forward(np.array([1000.0, 1000.0 + np.log(3.0), -5.0]), np.array([0, 0, 1]), 2)
    assert_close(p, np.array([0.25, 0.75, 1.0]))


def test_segment_softmax_nan_and_inf_behaviour():
    scores = np.array([0.3, np.nan, 1.0, -np.inf, -np.inf, 2.0, -np.inf])
    segment = np.array([0, 0, 1, 2, 2, 3, 3])
    p, _ = segment_softmax_forward(scores, segment, 4)
    assert np.all(np.isnan(p[:2]))                     # NaN spreads over its own segment only
    assert p[2] == 1.0
    assert np.all(np.isnan(p[3:5]))                    # all -inf segment -> NaN, like torch.softmax
    assert p[5] == 1.0 and p[6] == 0.0                 # a single -inf next to a finite score -> 0


# ------------------------------------------------------------------------------------------ bad input

def test_bad_indices_raise_value_error():
    x = np.zeros((4, 2))
    with pytest.raises(ValueError, match="index values must lie in"):
        gather_forward(x, np.array([0, 4]))
    with pytest.raises(ValueError, match="index values must lie in"):
        gather_forward(x, np.array([-1]))
    with pytest.raises(ValueError, match="index must hold integers"):
        gather_forward(x, np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match=r"index must have shape \(4,\)"):
        scatter_add_forward(x, np.array([0, 1]), 3)
    with pytest.raises(ValueError, match="segment values must lie in"):
        segment_max_forward(x, np.array([0, 1, 2, 3]), 3)
    with pytest.raises(ValueError, match="n_segments must be a non-negative int"):
        segment_softmax_forward(np.zeros(4), np.array([0, 0, 1, 1]), 2.0)
    with pytest.raises(ValueError, match=r"scores must be \(E,\) or \(E, H\)"):
        segment_softmax_forward(np.zeros((4, 2, 2)), np.array([0, 0, 1, 1]), 2)


# ------------------------------------------------------------------- fast kernels: sorted ids, dtypes

def reference_segment_max(x, segment, n_segments):
    """Readable loop: max per segment and the first entry attaining it (test only)."""
    out, first = np.zeros((n_segments, x.shape[1])), np.full((n_segments, x.shape[1]), -1)
    for n in np.unique(segment):
        rows = np.flatnonzero(segment == n)
        out[n] = x[rows].max(axis=0)
        first[n] = rows[np.argmax(x[rows] == out[n], axis=0)]
    return out, first


@pytest.mark.parametrize("layout", ["sorted", "unsorted", "skewed"])
def test_segment_max_with_many_ties_matches_reference_loop(rng, layout):
    # sorted / unsorted ids with even runs take the padded-buffer max; "skewed" (one run of 150 entries)
    # takes np.maximum.reduceat
    segment = edges(rng, n_entries=200, n_segments=12, leave_empty=(5,))
    segment = np.sort(segment) if layout == "sorted" else segment
    if layout == "skewed":
        segment = rng.permutation(np.r_[np.zeros(150, np.int64), segment[:50]])
    x = rng.integers(0, 3, size=(200, 4)).astype(float)          # small integer set: ties everywhere
    out, cache = segment_max_forward(x, segment, 12)
    expected, first = reference_segment_max(x, segment, 12)
    assert np.array_equal(out, expected)
    dout = rng.normal(size=out.shape)
    dx = segment_max_backward(dout, cache)
    want = np.zeros_like(x)
    for n in np.unique(segment):
        want[first[n], np.arange(4)] = dout[n]
    assert np.array_equal(dx, want)


def test_scatter_add_unsorted_and_sorted_index_sum_in_entry_order(rng):
    index = edges(rng, n_entries=300)
    src = rng.normal(size=(300, 3))
    out, _ = scatter_add_forward(src, index, N)
    expected = np.zeros((N, 3))
    np.add.at(expected, index, src)                           # the reference: same entry order
    assert np.array_equal(out, expected)
    order = np.argsort(index, kind="stable")
    assert np.array_equal(scatter_add_forward(src[order], index[order], N)[0], expected)


def test_graph_ops_keep_float32(rng):
    x32 = rng.normal(size=(E, F)).astype(np.float32)
    segment = edges(rng)
    outs = [gather_forward(x32[:N], segment)[0], scatter_add_forward(x32, segment, N)[0],
            segment_max_forward(x32, segment, N)[0], segment_softmax_forward(x32[:, 0], segment, N)[0]]
    assert all(o.dtype == np.float32 for o in outs)
    _, cache = gather_forward(x32[:N], segment)
    assert gather_backward(x32, cache).dtype == np.float32
    _, cache = segment_max_forward(x32, segment, N)
    assert segment_max_backward(x32[:N], cache).dtype == np.float32
    p, cache = segment_softmax_forward(x32[:, 0], segment, N)
    assert segment_softmax_backward(p, cache).dtype == np.float32
    p64, _ = segment_softmax_forward(x32[:, 0].astype(np.float64), segment, N)
    assert np.allclose(p, p64, rtol=1e-5, atol=1e-6)
