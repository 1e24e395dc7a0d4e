"""K-means modes: differentiable cluster means, P_mcmc shares, degenerate scenes always give K modes."""
import numpy as np
import pytest

from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads
from goirl_ref.decoder.cluster import cluster_mean_backward, cluster_mean_forward, kmeans_assign


def blobs(rng, b, centres, per, t_f=6, noise=0.05):
    """(B, L, t_f, 2) proposals around a few well separated trajectories."""
    k = len(centres)
    base = np.asarray(centres, dtype=float)[:, None, :] * np.arange(1, t_f + 1)[None, :, None]  # k, t_f, 2
    labels = np.repeat(np.arange(k), per)
    out = base[labels][None] + noise * rng.normal(size=(b, k * per, t_f, 2))
    return out, labels


def distinct_rows(x, atol=1e-12):
    """Rows of x that differ by more than atol (a mean of copies equals the copy up to rounding)."""
    reps = []
    for row in x:
        if not any(np.max(np.abs(row - r)) <= atol for r in reps):
            reps.append(row)
    return reps


def check_valid(assignments, modes, p_mcmc, n_modes, l_):
    assert assignments.shape[1] == l_ and assignments.min() >= 0 and assignments.max() < n_modes
    assert modes.shape[1] == n_modes and np.all(np.isfinite(modes))
    assert np.all(p_mcmc > 0)
    np.testing.assert_allclose(p_mcmc.sum(axis=1), 1.0, rtol=0, atol=1e-14)
    assert np.all(np.diff(p_mcmc, axis=1) <= 0)             # sorted: mode 0 the most populated


def test_kmeans_recovers_separated_clusters(rng):
    props, labels = blobs(rng, 2, [(1, 0), (0, 1), (-1, 0.2)], per=5, t_f=6)
    a = kmeans_assign(props, 3, seeds=0)
    for b in range(2):    # same partition as the generating labels (up to renaming)
        pairs = set(zip(labels.tolist(), a[b].tolist()))
        assert len(pairs) == 3
    (modes, p_mcmc), _ = cluster_mean_forward(props, a, 3)
    check_valid(a, modes, p_mcmc, 3, 15)
    np.testing.assert_allclose(p_mcmc, 1 / 3)


def test_kmeans_on_endpoints_groups_by_where_proposals_end(rng):
    """Two endpoints, each reached along two very different paths: clustered on the endpoints the two
    groups are the two ends (modes = means of whole member trajectories); on the trajectories K = 2
    need not split them so."""
    t = np.linspace(0.0, 1.0, 8)[:, None]
    ends = np.array([[20.0, 0.0], [20.0, 3.0]])                   # 3 m apart at the end
    bends = np.array([[0.0, 12.0], [0.0, -12.0]])                 # 24 m apart half-way
    paths = [t * e + np.sin(np.pi * t) * b for e in ends for b in bends]          # end-major: 0, 0, 1, 1
    props = np.stack([np.stack(paths * 5)]) + 0.01 * rng.normal(size=(1, 20, 8, 2))
    end_of = np.tile([0, 0, 1, 1], 5)
    a_end = kmeans_assign(props, 2, 0, on="endpoint")[0]
    assert len(set(zip(end_of.tolist(), a_end.tolist()))) == 2     # the partition = the two ends
    a_traj = kmeans_assign(props, 2, 0)[0]
    assert len(set(zip(end_of.tolist(), a_traj.tolist()))) == 4     # trajectories: split by the bend instead
    (modes, p_mcmc), _ = cluster_mean_forward(props, a_end[None], 2)
    np.testing.assert_allclose(np.sort(modes[0, :, -1, 1]), [0.0, 3.0], atol=0.02)
    np.testing.assert_allclose(p_mcmc, 0.5)
    with pytest.raises(ValueError, match="on must be one of"):
        kmeans_assign(props, 2, 0, on="goal")


def test_kmeans_is_deterministic_for_a_seed(rng):
    props = rng.normal(size=(2, 20, 6, 2))
    np.testing.assert_array_equal(kmeans_assign(props, 4, 7), kmeans_assign(props, 4, 7))


def test_cluster_mean_values_and_shares(rng):
    props = rng.normal(size=(1, 5, 3, 2))
    a = np.array([[1, 0, 1, 1, 0]])
    (modes, p_mcmc), _ = cluster_mean_forward(props, a, 2)
    np.testing.assert_allclose(modes[0, 0], props[0, [1, 4]].mean(0), rtol=1e-14)
    np.testing.assert_allclose(modes[0, 1], props[0, [0, 2, 3]].mean(0), rtol=1e-14)
    np.testing.assert_allclose(p_mcmc, [[0.4, 0.6]], rtol=1e-14)


def test_cluster_mean_backward_vs_torch_and_differences(torch, rng):
    props = rng.normal(size=(2, 9, 4, 2))
    a = kmeans_assign(props, 3, 0)
    dmodes = rng.normal(size=(2, 3, 4, 2))
    (modes, _), cache = cluster_mean_forward(props, a, 3)
    dprops = cluster_mean_backward(readonly(dmodes), cache)
    onehot = torch.tensor((a[:, None, :] == np.arange(3)[None, :, None]).astype(float))

    def twin(props):
        return torch.einsum("bkl,bltc->bktc", onehot / onehot.sum(2, keepdim=True), props)

    out_t, grads = torch_grads(twin, {"props": props}, dmodes, torch)
    assert_close(modes, out_t, name="modes")
    assert_close(dprops, grads["props"], name="dproposals")
    num = numerical_grad(lambda x: cluster_mean_forward(x, a, 3)[0][0], props, dmodes)
    assert rel_error(dprops, num) < 1e-7
    # each member receives dmode / |members|
    k0 = np.flatnonzero(a[0] == 0)
    np.testing.assert_allclose(dprops[0, k0], np.broadcast_to(dmodes[0, 0] / len(k0), dprops[0, k0].shape))


@pytest.mark.parametrize("case", ["all_identical", "two_distinct", "k_distinct"])
def test_degenerate_scenes_give_k_valid_modes(rng, case):
    l_, k_ = 12, 4
    one = rng.normal(size=(6, 2))
    if case == "all_identical":
        props = np.broadcast_to(one, (1, l_, 6, 2)).copy()
    elif case == "two_distinct":
        props = np.stack([one + 3 * (i % 2) for i in range(l_)])[None]
    else:
        props = np.stack([one + (i % k_) for i in range(l_)])[None]
    a = kmeans_assign(props, k_, 0)
    (modes, p_mcmc), _ = cluster_mean_forward(props, a, k_)
    check_valid(a, modes, p_mcmc, k_, l_)
    distinct = {"all_identical": 1, "two_distinct": 2, "k_distinct": 4}[case]
    assert len(distinct_rows(modes[0].reshape(k_, -1))) == distinct
    # the shares of duplicate modes add up to their proposal's share
    for m in distinct_rows(modes[0].reshape(k_, -1)):
        same = np.all(np.isclose(modes[0].reshape(k_, -1), m, rtol=0, atol=1e-12), axis=1)
        copies = np.all(np.isclose(props[0].reshape(l_, -1), m, rtol=0, atol=1e-12), axis=1)
        np.testing.assert_allclose(p_mcmc[0, same].sum(), copies.mean(), rtol=1e-14)
    if case == "all_identical":
        np.testing.assert_allclose(p_mcmc[0], [9 / 12, 1 / 12, 1 / 12, 1 / 12])


def test_kmeans_rejects_too_few_proposals_and_nan(rng):
    with pytest.raises(ValueError, match="at least K"):
        kmeans_assign(rng.normal(size=(1, 3, 4, 2)), 4, 0)
    bad = rng.normal(size=(1, 6, 4, 2))
    bad[0, 2, 1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        kmeans_assign(bad, 3, 0)
    with pytest.raises(ValueError, match="assignments"):
        cluster_mean_forward(rng.normal(size=(1, 6, 4, 2)), np.full((1, 6), 3), 3)
