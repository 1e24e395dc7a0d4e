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
"""
from __future__ import annotations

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
