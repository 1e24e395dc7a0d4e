"""K-means over the L proposals of a scene -> K modes and their MCMC probabilities (Sec. 3.5).

"We oversample L (L >> K) plans ... apply the K-means clustering method to derive K possible future
trajectories from the set of L candidates ... the proportion of trajectories associated with each
clustered modality, P_mcmc". Here (docs/design.md "Decoder conventions"):

* ``kmeans_assign``: scikit-learn ``KMeans(n_clusters=K, n_init=1, random_state=seed)`` (Lloyd,
  k-means++ init, run on one thread) on the flattened proposals ``(L, 2 t_f)`` of each scene (a loop
  over the B scenes; assignments are not differentiable, the clustering is a discrete choice made in
  the forward pass). ``on="endpoint"`` clusters the proposals' final points ``(L, 2)`` instead (the
  modes stay means of whole member trajectories): the paper does not say which representation its
  K-means sees, and endpoints are what minFDE and the miss rate score (``Stage2Config.predict_cluster_on``).
* ``cluster_mean_forward``: mode ``k`` is the mean of its members and ``P_mcmc(k) = |members_k| / L``.

    forward   \\bar Y_k = (1 / |S_k|) \\sum_{l \\in S_k} \\bar y_l,      P_mcmc(k) = |S_k| / L
    backward  d\\bar y_l = d\\bar Y_{k(l)} / |S_{k(l)}|                    (P_mcmc is piecewise constant)

Always K valid modes. When the scene holds fewer than K distinct proposals (e.g. every plan is the
same) or K-means leaves a cluster empty, the clusters are completed by **splitting**: repeatedly the
largest cluster (first on ties) gives its member farthest from the cluster mean (first on ties) to a
new cluster. Every cluster keeps >= 1 member, so every ``P_mcmc > 0``, they sum to 1 and every mode is
a genuine mean of proposals (the gradient formula above holds unchanged). Copies of one proposal
thereby become duplicate modes whose shares add up to the copies' share. This needs ``L >= K``.

Finally clusters are relabelled by decreasing size (stable), so mode 0 is the most populated one.
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np

from goirl_ref.nn import DTYPE, as_float


def _complete_clusters(x, labels, n_modes):
    """Relabel to 0..m-1, split the largest cluster until ``n_modes`` clusters, sort by size."""
    labels = np.unique(labels, return_inverse=True)[1].reshape(-1)        # drop empty clusters
    n_used = int(labels.max()) + 1
    while n_used < n_modes:                                               # at most K iterations
        counts = np.bincount(labels, minlength=n_used)
        members = np.flatnonzero(labels == np.argmax(counts))
        spread = np.sum((x[members] - x[members].mean(axis=0)) ** 2, axis=1)
        labels[members[np.argmax(spread)]] = n_used
        n_used += 1
    counts = np.bincount(labels, minlength=n_modes)
    rank = np.empty(n_modes, dtype=np.int64)
    rank[np.argsort(-counts, kind="stable")] = np.arange(n_modes)
    return rank[labels]


CLUSTER_ON = ("trajectory", "endpoint")


def kmeans_assign(proposals, n_modes, seeds, on: str = "trajectory"):
    """Cluster each scene's proposals with scikit-learn K-means.

    Inputs:
        proposals: (B, L, t_f, 2) float; n_modes: K; seeds: int (all scenes) or (B,) ints, the
        ``random_state`` of each scene's ``KMeans(n_init=1)``; on: ``"trajectory"`` (the flattened
        proposals, (L, 2 t_f) per scene) or ``"endpoint"`` (their last points, (L, 2)).
    Returns:
        assignments (B, L) int64 in [0, K), every cluster non-empty, cluster 0 the largest.
    """
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits      # a scikit-learn dependency

    proposals = np.asarray(proposals, dtype=DTYPE)
    if proposals.ndim != 4 or proposals.shape[-1] != 2:
        raise ValueError(f"kmeans_assign: proposals must be (B, L, t_f, 2), got {proposals.shape}")
    b_, l_ = proposals.shape[:2]
    if l_ < n_modes:
        raise ValueError(f"kmeans_assign: need at least K={n_modes} proposals per scene, got L={l_}")
    if not np.all(np.isfinite(proposals)):
        raise ValueError("kmeans_assign: proposals hold NaN or inf")
    if on not in CLUSTER_ON:
        raise ValueError(f"kmeans_assign: on must be one of {CLUSTER_ON}, got {on!r}")
    seeds = np.broadcast_to(np.asarray(seeds, dtype=np.int64), (b_,))
    flat = proposals.reshape(b_, l_, -1) if on == "trajectory" else proposals[:, :, -1, :]
    assignments = np.empty((b_, l_), dtype=np.int64)
    for b in range(b_):                                                   # sklearn: one call per scene
        # distinct up to 1 nm: copies of a plan may differ in the last bit after BLAS kernels
        n_distinct = len(np.unique(np.round(flat[b], 9), axis=0))
        if n_distinct == 1:
            labels = np.zeros(l_, dtype=np.int64)
        else:
            km = KMeans(n_clusters=min(n_modes, n_distinct), n_init=1, random_state=int(seeds[b]))
            # one thread: (L, 2 t_f) = (600, 60) is tiny, and OpenMP threads on a busy CPU cost up to
            # 50x (measured: 3 ms vs 177 ms on the 2-core dev machine)
            with warnings.catch_warnings(), threadpool_limits(limits=1):
                warnings.simplefilter("ignore")      # "fewer distinct clusters" is handled below
                labels = km.fit(flat[b]).labels_.astype(np.int64)
        assignments[b] = _complete_clusters(flat[b], labels, n_modes)
    return assignments


class ClusterCache(NamedTuple):
    weights: np.ndarray     # (B, K, L) membership / |S_k|, the mean operator


def membership_weights(assignments, n_modes, dtype=DTYPE):
    """(B, L) int -> (A (B, K, L), counts (B, K)): ``A[b, k, l] = [k(l) = k] / |S_k|`` (0 rows for empty k)."""
    assignments = np.asarray(assignments)
    if assignments.ndim != 2 or assignments.dtype.kind not in "iu":
        raise ValueError(f"cluster: assignments must be int (B, L), got {assignments.dtype} {assignments.shape}")
    if np.any(assignments < 0) or np.any(assignments >= n_modes):
        raise ValueError(f"cluster: assignments must lie in [0, K={n_modes})")
    onehot = (assignments[:, None, :] == np.arange(n_modes)[None, :, None]).astype(dtype)   # B, K, L
    counts = onehot.sum(axis=2, keepdims=True)
    return onehot / np.maximum(counts, 1.0), counts[..., 0]


def cluster_mean_forward(proposals, assignments, n_modes):
    """Modes = member means, ``P_mcmc`` = member shares.

    Inputs: proposals (B, L, t_f, 2); assignments (B, L) int from ``kmeans_assign`` (or any fixed
    assignment, e.g. the torch twin reuses the NumPy one).
    Returns: ((modes (B, K, t_f, 2), p_mcmc (B, K)), cache).
    An empty cluster (only possible with a hand-made assignment) gives a zero mode and P_mcmc = 0.
    """
    proposals = as_float(proposals)
    if proposals.ndim != 4 or proposals.shape[:2] != np.shape(assignments):
        raise ValueError(f"cluster_mean_forward: proposals (B, L, t_f, 2) {proposals.shape} do not match "
                         f"assignments {np.shape(assignments)}")
    weights, counts = membership_weights(assignments, n_modes, proposals.dtype)
    modes = np.einsum("bkl,bltc->bktc", weights, proposals)                 # B, K, t_f, 2
    p_mcmc = counts / proposals.shape[1]                                    # B, K
    return (modes, p_mcmc), ClusterCache(weights)


def cluster_mean_backward(dmodes, cache: ClusterCache):
    """``d\\bar y_l = d\\bar Y_{k(l)} / |S_{k(l)}|``: (B, K, t_f, 2) -> (B, L, t_f, 2)."""
    dmodes = as_float(dmodes)
    if dmodes.ndim != 4 or dmodes.shape[:2] != cache.weights.shape[:2]:
        raise ValueError(f"cluster_mean_backward: dmodes must be (B, K, t_f, 2), got {dmodes.shape}")
    return np.einsum("bkl,bktc->bltc", cache.weights, dmodes)
