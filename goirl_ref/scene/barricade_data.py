"""Data for the barricade experiment: the junction-heavy test set.

``junction_barricade_set``: scenes from the synthetic T-junction / crossing / Y-split layouts that
qualify for the exit-arm barricade (``barricade.barricade_case``) and whose focal passes the point
where its lane routes split within ``max_decision_time`` seconds; deterministic from the seed.
"""
from __future__ import annotations

import numpy as np

from goirl_ref.scene.barricade import barricade_case

JUNCTION_LAYOUTS = ("t_junction", "crossing", "y_split")


def junction_barricade_set(n: int, seed: int = 0, layouts=JUNCTION_LAYOUTS, max_decision_time: float = 2.0,
                           batch: int = 8, max_generated=None):
    """``n`` qualifying junction scenes: (scenarios, cases, counts).

    Batches of ``batch`` scenes per layout in turn (``synthetic.make_scenarios`` with
    ``np.random.default_rng([seed, k])`` for batch k) until ``n`` scenes qualify with
    ``case.decision_time <= max_decision_time`` or ``max_generated`` (default 40 n) were generated.
    counts: {"generated": int, reason: int, ..., "decides late": int} (reasons of ``barricade_case``).
    """
    from goirl_ref.scene import synthetic
    max_generated = 40 * n if max_generated is None else max_generated
    scenarios, cases, counts, k = [], [], {"generated": 0}, 0
    while len(scenarios) < n and counts["generated"] < max_generated:
        layout = layouts[k % len(layouts)]
        for s in synthetic.make_scenarios(np.random.default_rng([seed, k]), batch, layout=layout):
            case, why = barricade_case(s)
            if case is not None and case.decision_time > max_decision_time:
                why = "decides late"
            counts["generated"] += 1
            counts[why] = counts.get(why, 0) + 1
            if why == "ok" and len(scenarios) < n:
                scenarios.append(s)
                cases.append(case)
        k += 1
    return scenarios, cases, counts
