"""Data for the barricade experiment: random training barricades and the junction-heavy test set.

``random_barricade`` / ``augment_barricades``: stage-1 augmentation (``Stage1Config.barricade_augment``).
A training scene gets, with the given probability, a barricade across a random road (all lanes of
either direction, 4-10 m deep) that keeps ``clearance`` metres from every point of the focal's
observed and future path, so the demonstration never crosses it: MaxEnt then sees a zero-feature
patch on the road that the demonstration avoids. Apply it to the *scenarios* before preprocessing,
for the stage-1 training set only.

``junction_barricade_set``: scenes from the synthetic T-junction / crossing / Y-split layouts that
qualify for the exit-arm barricade (``barricade.barricade_case``) and whose focal passes the point
where its lane routes split within ``max_decision_time`` seconds; deterministic from the seed.
"""
from __future__ import annotations

import numpy as np

from goirl_ref.scene.barricade import road_width, barricade_case, block
from goirl_ref.scene.scenario import Scenario

JUNCTION_LAYOUTS = ("t_junction", "crossing", "y_split")


def distance_to_polygon(points, polygon) -> np.ndarray:
    """(M,) distance of each point to the polygon's boundary, 0 for points inside it."""
    from matplotlib.path import Path
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    a, b = polygon, np.roll(polygon, -1, axis=0)                               # edges a -> b
    ab = b - a
    t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab ** 2).sum(-1), 1e-12), 0, 1)
    d = np.hypot(*(points[:, None] - a[None] - t[..., None] * ab[None]).transpose(2, 0, 1)).min(axis=1)
    return np.where(Path(polygon).contains_points(points), 0.0, d)


def focal_path(scenario: Scenario, spacing: float = 0.5) -> np.ndarray:
    """(M, 2) the focal's observed and future positions, densified to ``spacing`` metres."""
    f = scenario.focal_index
    pts = scenario.positions[f][scenario.valid[f]]
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(int(np.ceil(np.hypot(*(b - a)) / spacing)), 1)
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def random_barricade(scenario: Scenario, rng, clearance: float = 3.0, depth=(4.0, 10.0), radius: float = 50.0,
                     tries: int = 20):
    """A (P, 2) polygon across a random road near the focal that stays ``clearance`` metres away from
    its whole path (``focal_path``), or None when ``tries`` draws all came too close.

    A draw: a non-junction lane with a centerline point within ``radius`` of the focal's present
    position, a random such point, a depth from ``depth``; cross-sections every 1 m along the lane
    spanning the road's width (``barricade.road_width``: all lanes of either direction + 1 m).
    """
    f, p = scenario.focal_index, scenario.n_observed - 1
    here = scenario.positions[f, p]
    path = focal_path(scenario)
    lanes = [l for l in scenario.map.lanes.values() if not l.is_intersection
             and np.hypot(*(l.centerline - here).T).min() <= radius and len(l.centerline) >= 3]
    for _ in range(tries if lanes else 0):
        c = lanes[int(rng.integers(len(lanes)))].centerline
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(c, axis=0).T))])
        near = np.flatnonzero(np.hypot(*(c - here).T) <= radius)
        s0 = arc[near[int(rng.integers(len(near)))]]
        s = np.arange(s0, min(s0 + rng.uniform(*depth), arc[-1]) + 1e-9, 1.0)
        if len(s) < 2:
            continue
        xy = np.stack([np.interp(s, arc, c[:, k]) for k in (0, 1)], axis=1)
        left, right = [], []
        for k, centre in enumerate(xy):
            t = xy[min(k + 1, len(s) - 1)] - xy[max(k - 1, 0)]
            t = t / max(np.hypot(*t), 1e-9)
            lo, hi = road_width(scenario, centre, t, 15.0, 1.0)
            n = np.array([-t[1], t[0]])
            left.append(centre + hi * n)
            right.append(centre + lo * n)
        polygon = np.concatenate([left, right[::-1]])
        if distance_to_polygon(path, polygon).min() > clearance:
            return polygon
    return None


def augment_barricades(scenarios, probability: float, seed: int = 0) -> list:
    """Scenarios where each one, with ``probability``, gets one ``random_barricade`` (``block``).

    Pure: scene i draws from ``np.random.default_rng([seed, i])``, the inputs are not changed, and
    ``probability == 0`` returns the same objects. A scene without a safe barricade stays as it is.
    """
    if not 0.0 <= probability <= 1.0:
        raise ValueError(f"augment_barricades: probability must lie in [0, 1], got {probability}")
    return [augment_barricade(scenario, i, probability, seed) for i, scenario in enumerate(scenarios)]


def augment_barricade(scenario: Scenario, i: int, probability: float, seed: int = 0) -> Scenario:
    """Scene ``i`` of ``augment_barricades``: with ``probability`` (drawn from ``default_rng([seed, i])``)
    ``scenario`` with one ``random_barricade``, else ``scenario`` itself; one at a time, so a split
    streamed from disk is augmented without holding it."""
    rng = np.random.default_rng([seed, i])
    polygon = random_barricade(scenario, rng) if probability > 0 and rng.random() < probability else None
    return scenario if polygon is None else block(scenario, polygon)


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
