"""Argoverse-style forecasting metrics (Argoverse 1 definitions, docs/design.md "Metrics").

For each scenario the predicted modes are sorted by probability (stable: ties keep their order),
the top ``k`` are kept and their probabilities renormalised to sum to 1. Then

    FDE_j      = || y_hat^j_{t_f} - y_{t_f} ||_2
    best       = argmin_j FDE_j            (first such mode in probability order on ties)
    minFDE_k   = FDE_best
    minADE_k   = (1 / t_f) sum_t || y_hat^best_t - y_t ||_2      (the ADE *of the min-FDE mode*)
    MR_k       = [minFDE_k > miss_threshold]                      (miss_threshold = 2.0 m)
    Brier      = (1 - p_best)^2
    brier-minFDE_k = minFDE_k + (1 - p_best)^2

These are the definitions of the Argoverse 1 leaderboard used in the paper's Tables 1, 2, 4.

Two methods scored on the same scenes are compared by ``paired_bootstrap``: the mean per-scene
difference and its percentile interval, resampling clusters of correlated scenes (``cluster_of``: a
synthetic traffic run, a real vehicle) rather than scenes.
"""
from __future__ import annotations

import re

import numpy as np

METRIC_KEYS = ("min_ade", "min_fde", "miss", "brier_min_fde", "brier")


def forecasting_metrics(pred, prob, gt, k: int = 6, miss_threshold: float = 2.0) -> dict:
    """Per-scenario metrics of K'-mode predictions.

    Inputs:
      pred: (N, K', T, 2) predicted trajectories, metres.
      prob: (N, K') non-negative mode probabilities (any positive scale; renormalised over the top k).
      gt:   (N, T, 2) ground-truth future.
      k:    modes kept (the top k by probability); K' < k keeps all K'.
    Returns: dict of (N,) float arrays keyed ``min_ade, min_fde, miss, brier_min_fde, brier``,
      plus ``best_mode`` (N,) int, the index into the original K' of the min-FDE mode.
    """
    pred = np.asarray(pred, dtype=np.float64)
    prob = np.asarray(prob, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.ndim != 4 or pred.shape[-1] != 2:
        raise ValueError(f"forecasting_metrics: pred must be (N, K, T, 2), got {pred.shape}")
    n, n_modes, t_f, _ = pred.shape
    if prob.shape != (n, n_modes):
        raise ValueError(f"forecasting_metrics: prob must be {(n, n_modes)}, got {prob.shape}")
    if gt.shape != (n, t_f, 2):
        raise ValueError(f"forecasting_metrics: gt must be {(n, t_f, 2)}, got {gt.shape}")
    for name, a in (("pred", pred), ("prob", prob), ("gt", gt)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"forecasting_metrics: {name} holds NaN or inf")
    if np.any(prob < 0):
        raise ValueError("forecasting_metrics: prob holds negative values")
    if int(k) < 1:
        raise ValueError(f"forecasting_metrics: k must be >= 1, got {k}")

    k = min(int(k), n_modes)
    order = np.argsort(-prob, axis=1, kind="stable")[:, :k]                 # N,k  top-k by probability
    top_pred = np.take_along_axis(pred, order[:, :, None, None], axis=1)    # N,k,T,2
    top_prob = np.take_along_axis(prob, order, axis=1)                      # N,k
    total = top_prob.sum(axis=1, keepdims=True)
    if np.any(total <= 0):
        raise ValueError("forecasting_metrics: the top-k probabilities of a scenario sum to 0")
    top_prob = top_prob / total

    dist = np.linalg.norm(top_pred - gt[:, None], axis=-1)                  # N,k,T
    fde = dist[:, :, -1]                                                    # N,k
    best = np.argmin(fde, axis=1)                                           # N   first minimum on ties
    rows = np.arange(n)
    min_fde = fde[rows, best]
    min_ade = dist[rows, best].mean(axis=1)
    brier = (1.0 - top_prob[rows, best]) ** 2
    return {
        "min_ade": min_ade,
        "min_fde": min_fde,
        "miss": (min_fde > miss_threshold).astype(np.float64),
        "brier_min_fde": min_fde + brier,
        "brier": brier,
        "best_mode": order[rows, best],
    }


def mode_spread(pred, prob, k: int = 6) -> np.ndarray:
    """Mean pairwise distance between the endpoints of the top-``k`` modes (by probability).

    ``spread = 2 / (k (k - 1)) sum_{i < j} || y_hat^i_{t_f} - y_hat^j_{t_f} ||``: 0 when every mode ends
    at the same point (collapsed modes), larger when the modes take different routes or speeds. Not an
    Argoverse metric; reported beside them to show whether a model's K modes are distinct.

    Inputs: pred (N, K', T, 2), prob (N, K') as for ``forecasting_metrics``. Returns: (N,) metres.
    """
    pred = np.asarray(pred, dtype=np.float64)
    prob = np.asarray(prob, dtype=np.float64)
    if pred.ndim != 4 or pred.shape[-1] != 2 or prob.shape != pred.shape[:2]:
        raise ValueError(f"mode_spread: pred must be (N, K, T, 2) and prob (N, K), got {pred.shape}, {prob.shape}")
    if not (np.all(np.isfinite(pred)) and np.all(np.isfinite(prob))):
        raise ValueError("mode_spread: pred or prob holds NaN or inf")
    k = min(int(k), pred.shape[1])
    if k < 2:
        return np.zeros(pred.shape[0])
    order = np.argsort(-prob, axis=1, kind="stable")[:, :k]
    ends = np.take_along_axis(pred[:, :, -1], order[:, :, None], axis=1)   # N, k, 2
    dist = np.linalg.norm(ends[:, :, None] - ends[:, None], axis=-1)        # N, k, k
    return dist.sum(axis=(1, 2)) / (k * (k - 1))


def summarize(metrics: dict) -> dict:
    """Means over scenarios of the metric arrays (``best_mode`` is dropped) as plain floats."""
    return {key: float(np.mean(metrics[key])) for key in METRIC_KEYS if key in metrics}


def metric_table(rows: dict, ks=(6, 1)) -> str:
    """A markdown table from ``{method: {"k6": summary, "k1": summary}}`` (summaries from ``summarize``).

    Two optional columns appear when any row has them: ``spread6`` (``r["k6"]["spread"]``, the mean
    pairwise endpoint distance of the six modes, ``mode_spread``) and ``demo FDE`` (``r["demo"]["demo_fde"]``,
    GoIRL's decoded demonstration plan, ``model.demonstration_fde``); other rows show "-"."""
    spread = any("spread" in r["k6"] for r in rows.values())
    demo = any("demo" in r for r in rows.values())
    head = "| method | minADE6 | minFDE6 | MR6 | brier-minFDE6 | Brier6 | minFDE1 |"
    head += " spread6 |" * spread + " demo FDE |" * demo
    lines = [head, "|" + "---|" * (7 + spread + demo)]
    for name, r in rows.items():
        s6, s1 = r["k6"], r["k1"]
        line = (f"| {name} | {s6['min_ade']:.3f} | {s6['min_fde']:.3f} | {s6['miss']:.3f} | "
                f"{s6['brier_min_fde']:.3f} | {s6['brier']:.3f} | {s1['min_fde']:.3f} |")
        if spread:
            line += f" {s6['spread']:.3f} |" if "spread" in s6 else " - |"
        if demo:
            line += f" {r['demo']['demo_fde']:.3f} |" if "demo" in r else " - |"
        lines.append(line)
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------- paired cluster bootstrap

PER_SCENE_KEYS = (("minFDE6", "min_fde6"), ("MR6", "mr6"), ("brier-minFDE6", "brier_min_fde6"))  # column, key
SYNTHETIC_ID = re.compile(r"^(?P<prefix>.+)-(?P<run>[0-9a-f]{10})-(?P<focal>\d{3,})$")
SENSOR_ID = re.compile(r"^(?P<log>.+)_(?P<start>\d{3,})_(?P<track>[^_]+)$")


def per_scene_metrics(pred, prob, gt) -> dict:
    """The per-scene values the paired bootstrap compares: ``min_fde6``, ``mr6`` (miss, 0 / 1) and
    ``brier_min_fde6``, each (N,), from ``forecasting_metrics`` at k = 6."""
    m = forecasting_metrics(pred, prob, gt, k=6)
    return {"min_fde6": m["min_fde"], "mr6": m["miss"], "brier_min_fde6": m["brier_min_fde"]}


def cluster_of(scenario_id: str) -> str:
    """The sampling unit a scene belongs to, read from its id: scenes of one cluster are correlated.

    - synthetic ``"{prefix}-{run_id}-{focal:03d}"`` (``scene.synthetic.recording``): the traffic run
      ``"{prefix}-{run_id}"``, whose focal cars share one simulation;
    - sensor-log window ``"{log_id}_{start:03d}_{track_id}"`` (``scene.av2_sensor``): the vehicle
      ``"{log_id}_{track_id}"``, whose overlapping windows share most of their steps;
    - any other id (an Argoverse 2 motion-forecasting scenario is a UUID: an independent clip) is its
      own cluster, so ``run --av2-dir`` data gets the ordinary per-scene bootstrap.
    """
    if not isinstance(scenario_id, str) or not scenario_id:
        raise ValueError(f"cluster_of: scenario_id must be a non-empty str, got {scenario_id!r}")
    synthetic = SYNTHETIC_ID.match(scenario_id)
    if synthetic:
        return f"{synthetic['prefix']}-{synthetic['run']}"
    sensor = SENSOR_ID.match(scenario_id)
    if sensor:
        return f"{sensor['log']}_{sensor['track']}"
    return scenario_id


def paired_bootstrap(a, b, clusters, n_boot: int = 10000, level: float = 0.95, seed: int = 0) -> dict:
    """Mean difference ``a - b`` of two methods on the same scenes and its cluster-bootstrap interval.

    ``d_i = a_i - b_i``; each of ``n_boot`` resamples draws C clusters with replacement out of the C
    distinct labels (all scenes of a drawn cluster come along) and takes the mean of ``d`` over the
    drawn scenes, ``sum_c w_c D_c / sum_c w_c n_c`` (``w_c`` draws of cluster c, ``D_c`` its sum of
    ``d``, ``n_c`` its scene count). The interval is the ``(1 - level) / 2`` and ``(1 + level) / 2``
    percentiles of those means (Efron's percentile interval). Pairing removes the scene-to-scene
    difficulty both methods share; clustering keeps correlated scenes (one traffic run, one vehicle)
    together, so they count as one draw. Deterministic for a seed.

    Inputs: a, b (N,) per-scene values of one metric; clusters (N,) labels (any hashable; sorted by
    ``np.unique``). Returns dict: mean (the mean of d over the N scenes), low, high, level, n_scenes,
    n_clusters, n_boot.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    clusters = np.asarray(clusters)
    if a.ndim != 1 or a.shape != b.shape or clusters.shape != a.shape:
        raise ValueError(f"paired_bootstrap: a, b and clusters must be (N,) of one length, got {a.shape}, "
                         f"{b.shape}, {clusters.shape}")
    if len(a) == 0:
        raise ValueError("paired_bootstrap: no scenes")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("paired_bootstrap: a or b holds NaN or inf")
    if isinstance(n_boot, bool) or not isinstance(n_boot, (int, np.integer)) or n_boot < 1:
        raise ValueError(f"paired_bootstrap: n_boot must be an int >= 1, got {n_boot!r}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"paired_bootstrap: level must lie in (0, 1), got {level}")
    diff = a - b
    labels, cluster = np.unique(clusters, return_inverse=True)
    n_clusters = len(labels)
    sums = np.bincount(cluster, weights=diff, minlength=n_clusters)                  # C  D_c
    sizes = np.bincount(cluster, minlength=n_clusters).astype(np.float64)           # C  n_c
    draws = np.random.default_rng(seed).integers(0, n_clusters, size=(n_boot, n_clusters))   # B,C
    means = sums[draws].sum(axis=1) / sizes[draws].sum(axis=1)                        # B
    low, high = np.percentile(means, [50.0 * (1.0 - level), 50.0 * (1.0 + level)])
    return {"mean": float(diff.mean()), "low": float(low), "high": float(high), "level": float(level),
            "n_scenes": len(a), "n_clusters": n_clusters, "n_boot": int(n_boot)}


def paired_differences(per_scene: dict, clusters, reference: str = "GoIRL", n_boot: int = 10000,
                       seed: int = 0) -> dict:
    """``{method: {key: paired_bootstrap(reference - method)}}`` for every method of ``per_scene``
    (``{method: per_scene_metrics dict}``) other than ``reference``, keys of ``PER_SCENE_KEYS``;
    {} when ``reference`` is missing."""
    if reference not in per_scene:
        return {}
    ref = per_scene[reference]
    return {name: {key: paired_bootstrap(ref[key], values[key], clusters, n_boot=n_boot, seed=seed)
                   for _, key in PER_SCENE_KEYS}
            for name, values in per_scene.items() if name != reference}


def interval_cell(d: dict) -> str:
    """``"mean [low, high]"`` of a ``paired_bootstrap`` result, three decimals."""
    return f"{d['mean']:+.3f} [{d['low']:+.3f}, {d['high']:+.3f}]"


def difference_table(differences: dict, reference: str = "GoIRL") -> str:
    """A markdown table ``reference - method`` (mean difference [interval]) from ``paired_differences``;
    a negative difference means ``reference`` has the lower (better) error."""
    lines = [f"| {reference} - method | " + " | ".join(col for col, _ in PER_SCENE_KEYS) + " |",
             "|---" * (len(PER_SCENE_KEYS) + 1) + "|"]
    for name, row in differences.items():
        lines.append(f"| {name} | " + " | ".join(interval_cell(row[key]) for _, key in PER_SCENE_KEYS) + " |")
    return "\n".join(lines) + "\n"


def save_per_scene(path, scenario_ids, per_scene: dict) -> None:
    """Write ``{method: per_scene_metrics dict}`` of N scenes to ``path`` (npz): ``scenario_id`` (N,) str,
    ``methods`` (M,) str and one (M, N) array per key of ``PER_SCENE_KEYS`` (row m: ``methods[m]``)."""
    methods = list(per_scene)
    arrays = {key: np.stack([np.asarray(per_scene[m][key], dtype=np.float64) for m in methods]).reshape(
        len(methods), len(scenario_ids)) for _, key in PER_SCENE_KEYS}
    np.savez_compressed(path, scenario_id=np.array(scenario_ids, dtype=str), methods=np.array(methods, dtype=str),
                        **arrays)


def load_per_scene(path) -> tuple:
    """(scenario ids list, {method: {key: (N,) array}}) of a ``save_per_scene`` file; ValueError naming a
    missing field or a shape that disagrees."""
    with np.load(path, allow_pickle=False) as f:
        for field in ("scenario_id", "methods") + tuple(key for _, key in PER_SCENE_KEYS):
            if field not in f:
                raise ValueError(f"{path}: no field {field!r} (not a save_per_scene file)")
        ids, methods = f["scenario_id"].tolist(), f["methods"].tolist()
        values = {key: f[key] for _, key in PER_SCENE_KEYS}
    for key, v in values.items():
        if v.shape != (len(methods), len(ids)):
            raise ValueError(f"{path}: field {key!r} is {v.shape}, expected {(len(methods), len(ids))}")
    return ids, {m: {key: values[key][i] for key in values} for i, m in enumerate(methods)}
