"""Timing of scene preprocessing: milliseconds per stage of ``preprocess`` (``benchmark_preprocess``)."""
from __future__ import annotations

import numpy as np

from goirl_ref.scene.preprocess import PreprocessConfig, preprocess


def benchmark_preprocess(scenarios, config: PreprocessConfig = PreprocessConfig(), repeats: int = 3,
                         verbose: bool = True) -> dict:
    """Time ``preprocess`` per scene (best of ``repeats``); returns per-stage and total milliseconds.

    Returns {"total_ms": (S,) array, "<stage>_ms": (S,) array, "n_lane_nodes": (S,), "n_da_nodes": (S,)}.
    """
    rows = []
    for scenario in scenarios:
        best, sizes = None, None
        for _ in range(repeats):
            t = {}
            inputs = preprocess(scenario, config, timings=t)
            t["total"] = sum(t.values())
            best = t if best is None or t["total"] < best["total"] else best
            sizes = (len(inputs.lane_nodes), len(inputs.da_nodes))
        rows.append((best, sizes))
    result = {f"{k}_ms": np.array([1e3 * b[k] for b, _ in rows]) for k in rows[0][0]} if rows else {}
    result["n_lane_nodes"] = np.array([s[0] for _, s in rows])
    result["n_da_nodes"] = np.array([s[1] for _, s in rows])
    if verbose and rows:
        stages = ", ".join(f"{k[:-3]} {v.mean():.1f}" for k, v in result.items() if k.endswith("_ms"))
        print(f"preprocess: {len(rows)} scenes, mean ms per scene: {stages}; "
              f"mean nodes: lanes {result['n_lane_nodes'].mean():.0f}, DA {result['n_da_nodes'].mean():.0f}")
    return result
