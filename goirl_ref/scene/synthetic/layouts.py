"""Synthetic intersections: randomised road layouts in the Scenario map model (docs/data.md).

The paper trains on Argoverse (Sec. 4.1); this module builds small stand-in maps so the whole pipeline
runs on a laptop. Each layout family returns a ``MapData`` with the Argoverse 2 lane vocabulary:

* ``straight``   multi-lane straight road (one- or two-way), cut into pieces along its length;
* ``t_junction`` a through road and a side arm (three arms);
* ``crossing``   a 4-way crossing with jittered arm angles;
* ``curved``     straight - circular arc - straight, multi-lane;
* ``merge``      a main road with an on-ramp: approach, acceleration lane, taper into the right lane;
* ``y_split``    a road forking into two branches (and merging back in the other direction).

A seventh family, ``real_map`` (``real_maps.py``), crops real Argoverse 2 maps; ``make_scenarios`` mixes
it in with ``real_map_share``.

Conventions (right-hand traffic): every lane runs in its direction of travel; lanes of one road
direction are indexed 0 (leftmost, next to the median) to n-1 (rightmost); centerlines and boundaries
are sampled every <= 1 m (``SPACING``); boundaries are the centerline offset by half the lane width.
Junction connectors (``is_intersection=True``) are cubic Bezier curves from the incoming lane's end to
the outgoing lane's start, tangent to both: left turns leave from the leftmost lane into the leftmost
lane, right turns from the rightmost into the rightmost, through moves from every lane (at a fork the
left branch from the left lanes, the right branch from the right lanes, the middle lane, or with two
lanes both, serving both). Drivable areas are a list of polygons whose union covers every lane: one
strip per road (reaching 1 m into the junction) and the convex hull of each junction box. Geometry is
finally rotated and shifted at random. Everything is drawn from the ``np.random.Generator`` passed in,
so a seed fixes the map.

``make_scenario`` / ``make_scenarios`` put traffic on the maps (``synthetic/traffic.py``) and record scenes
(``synthetic/recording.py``).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull

from goirl_ref.scene.geometry import (bernstein_basis, left_normals, offset_polyline, resample_polyline_by_spacing,
                                     wrap_angle)
from goirl_ref.scene.scenario import LaneSegment, MapData, Scenario
from goirl_ref.scene.synthetic.lane_graph import build_lane_graph
from goirl_ref.scene.synthetic.real_maps import REAL_LAYOUT, make_real_map, real_lane_graph
from goirl_ref.scene.synthetic.recording import scenarios_on_maps, split_options

LAYOUTS = ("straight", "t_junction", "crossing", "curved", "merge", "y_split")
# how often ``make_scenarios`` draws each family for a run (scenes per family then depend on the decisions)
LAYOUT_WEIGHTS = dict(straight=1 / 6, t_junction=1 / 6, crossing=1 / 6, curved=1 / 6, merge=1 / 6, y_split=1 / 6)
SPACING = 1.0          # m, centerline / boundary sampling
MARGIN = 0.5           # m, drivable area beyond the outermost lane boundary
TURN_ANGLE = np.deg2rad(40.0)    # |heading change| above which a junction move is a turn
U_TURN_ANGLE = np.deg2rad(150.0)  # moves turning more than this are not built


def bezier(p0, h0, p1, h1, k: float = 0.4, n: int = 40) -> np.ndarray:
    """Cubic Bezier from ``p0`` leaving along unit heading ``h0`` to ``p1`` arriving along ``h1``.

    Control points ``p0 + k d h0`` and ``p1 - k d h1`` with ``d = |p1 - p0|`` (k = 0.4 is close to a
    circular arc for a right angle).
    """
    d = np.hypot(*(p1 - p0))
    c = np.stack([p0, p0 + k * d * h0, p1 - k * d * h1, p1])              # 4, 2
    return bernstein_basis(3, np.linspace(0.0, 1.0, n), powers_by_column=True) @ c


def _direction(angle) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])


def _extend(line, before: float, after: float) -> np.ndarray:
    """The polyline prolonged straight by ``before`` / ``after`` metres at its ends."""
    t0, t1 = line[1] - line[0], line[-1] - line[-2]
    return np.concatenate([[line[0] - before * t0 / np.hypot(*t0)], line, [line[-1] + after * t1 / np.hypot(*t1)]])


def _strip(centerline, half_width, extend: float = 0.5) -> np.ndarray:
    """Polygon of the band ``half_width`` either side of a polyline, ``extend`` metres past its ends."""
    line = _extend(centerline, extend, extend)
    return np.concatenate([offset_polyline(line, -half_width), offset_polyline(line, half_width)[::-1]])


class _MapBuilder:
    """Collects lane segments, their links and drivable-area polygons; ``build`` applies the pose."""

    def __init__(self):
        self.lanes, self.areas = {}, []

    def lane(self, centerline, width, is_intersection=False) -> int:
        c = resample_polyline_by_spacing(centerline, SPACING)
        n = left_normals(c)
        lane_id = len(self.lanes) + 1
        self.lanes[lane_id] = LaneSegment(id=lane_id, centerline=c, left_boundary=c + 0.5 * width * n,
                                          right_boundary=c - 0.5 * width * n, is_intersection=bool(is_intersection))
        return lane_id

    def link(self, before: int, after: int) -> None:
        self.lanes[before].successors.append(after)
        self.lanes[after].predecessors.append(before)

    def neighbours(self, left: int, right: int) -> None:
        self.lanes[left].right_neighbor = right
        self.lanes[right].left_neighbor = left

    def build(self, rng) -> MapData:
        angle, shift = rng.uniform(-np.pi, np.pi), rng.uniform(-300.0, 300.0, size=2)
        rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        lanes = list(self.lanes.values())
        lines = [p for l in lanes for p in (l.centerline, l.left_boundary, l.right_boundary)] + self.areas
        cut = np.cumsum([len(p) for p in lines])[:-1]
        moved = np.split(np.concatenate(lines) @ rot.T + shift, cut)     # one matrix product for all
        for i, lane in enumerate(lanes):
            lane.centerline, lane.left_boundary, lane.right_boundary = moved[3 * i: 3 * i + 3]
        return MapData(lanes=self.lanes, drivable_areas=moved[3 * len(lanes):])


def _road(b: _MapBuilder, ref, n_fwd: int, n_bwd: int, width: float, cuts=(), extend=(0.5, 0.5)):
    """A road along the reference polyline ``ref`` (its median, direction of the forward lanes).

    ``n_fwd`` lanes right of ``ref`` run along it, ``n_bwd`` lanes left of it run against it; every lane
    is cut at the arclength fractions ``cuts`` into consecutive, linked pieces. Returns ``(fwd, bwd)``:
    ``fwd[p][k]`` / ``bwd[p][k]`` = id of lane k (0 = leftmost) in piece p, pieces in travel order.
    The road's drivable strip reaches ``extend = (before, after)`` metres beyond the ends of ``ref``.
    """
    ref = resample_polyline_by_spacing(ref, 0.5 * SPACING)
    n = len(ref)
    bounds = [0] + [int(round(f * (n - 1))) for f in cuts] + [n - 1]
    pieces = list(zip(bounds[:-1], bounds[1:]))
    fwd = [[0] * n_fwd for _ in pieces]
    bwd = [[0] * n_bwd for _ in pieces]
    for k in range(n_fwd):
        line = offset_polyline(ref, -(k + 0.5) * width)
        for p, (i0, i1) in enumerate(pieces):
            fwd[p][k] = b.lane(line[i0:i1 + 1], width)
            if p:
                b.link(fwd[p - 1][k], fwd[p][k])
    for k in range(n_bwd):
        line = offset_polyline(ref, (k + 0.5) * width)
        for p, (i0, i1) in enumerate(pieces[::-1]):
            bwd[p][k] = b.lane(line[i0:i1 + 1][::-1], width)
            if p:
                b.link(bwd[p - 1][k], bwd[p][k])
    for lanes in fwd + bwd:
        for left, right in zip(lanes[:-1], lanes[1:]):
            b.neighbours(left, right)
    long_ref = _extend(ref, *extend)
    b.areas.append(np.concatenate([offset_polyline(long_ref, -(n_fwd * width + MARGIN)),
                                   offset_polyline(long_ref, n_bwd * width + MARGIN)[::-1]]))
    return fwd, bwd


def _lane_counts(rng, low=1, high=3, p=(0.45, 0.4, 0.15)):
    p = np.asarray(p[: high - low + 1]) / np.sum(p[: high - low + 1])
    return int(rng.choice(np.arange(low, high + 1), p=p))


def _junction(b: _MapBuilder, rng, angles, lanes_in=None, lanes_out=None, forbidden=()):
    """Arms leaving the origin at ``angles`` (radians), joined by connectors inside a junction box.

    Arm i carries ``lanes_in[i]`` lanes towards the junction and ``lanes_out[i]`` away from it (random
    1-3 when None). ``forbidden``: (from_arm, to_arm) pairs without a connector.
    """
    m = len(angles)
    lanes_in = [_lane_counts(rng) for _ in range(m)] if lanes_in is None else lanes_in
    lanes_out = [_lane_counts(rng) for _ in range(m)] if lanes_out is None else lanes_out
    widths = rng.uniform(3.0, 3.8, size=m)
    half = np.maximum(lanes_in, lanes_out) * widths + MARGIN
    order = np.argsort(angles)
    gaps = np.mod(np.diff(np.asarray(angles)[order], append=angles[order[0]] + 2 * np.pi), 2 * np.pi)
    pair_half = np.maximum(half[order], np.roll(half[order], -1))
    need = np.where(gaps < np.pi - 1e-6, pair_half / np.tan(np.minimum(gaps, np.pi - 1e-6) / 2), 0.0)
    r0 = max(half.max(), need.max()) + rng.uniform(4.0, 9.0)     # corner radii of right turns >~ 6 m
    arms = []
    for i, angle in enumerate(angles):
        u = _direction(angle)
        length = rng.uniform(70.0, 90.0)
        fwd, bwd = _road(b, np.stack([r0 * u, (r0 + length) * u]), lanes_out[i], lanes_in[i], widths[i],
                         cuts=[rng.uniform(0.35, 0.65)], extend=(1.0, 0.5))
        arms.append(dict(angle=angle, out=fwd[0], inc=bwd[-1], width=widths[i]))
    corners = [r0 * _direction(a) + s * h * _direction(a + np.pi / 2) for a, h in zip(angles, half) for s in (-1, 1)]
    for i, arm in enumerate(arms):
        moves = [(wrap_angle(o["angle"] - arm["angle"] - np.pi), j) for j, o in enumerate(arms)
                 if j != i and (i, j) not in forbidden]
        moves = sorted((d, j) for d, j in moves if abs(d) <= U_TURN_ANGLE)[::-1]   # leftmost first
        through = [j for d, j in moves if abs(d) <= TURN_ANGLE]
        n_in = len(arm["inc"])
        for d, j in moves:
            n_out = len(arms[j]["out"])
            if d > TURN_ANGLE:
                pairs = [(0, 0)]
            elif d < -TURN_ANGLE:
                pairs = [(n_in - 1, n_out - 1)]
            else:                    # through lanes; q through moves (a fork) share the middle lanes
                r, q = through.index(j), len(through)
                src = range(int(np.floor(r * (n_in - 1) / q)), int(np.ceil((r + 1) * (n_in - 1) / q)) + 1)
                pairs = [(k, min(k - src[0], n_out - 1)) for k in src]
            for k_in, k_out in pairs:
                a, c = b.lanes[arm["inc"][k_in]].centerline, b.lanes[arms[j]["out"][k_out]].centerline
                h0, h1 = a[-1] - a[-2], c[1] - c[0]
                curve = bezier(a[-1], h0 / np.linalg.norm(h0), c[0], h1 / np.linalg.norm(h1))
                conn = b.lane(curve, arm["width"], is_intersection=True)
                b.link(arm["inc"][k_in], conn)
                b.link(conn, arms[j]["out"][k_out])
                lane = b.lanes[conn]
                corners += [lane.left_boundary, lane.right_boundary, _strip(curve, 0.5 * arm["width"] + MARGIN)]
    points = np.concatenate([np.atleast_2d(c) for c in corners])
    b.areas.append(points[ConvexHull(points).vertices])
    return arms


# ------------------------------------------------------------------------------------------- layouts

def _straight(b, rng):
    length = rng.uniform(160.0, 220.0)
    cuts = np.sort(rng.uniform(0.15, 0.85, size=int(rng.integers(2, 4))))
    cuts = cuts[np.concatenate([[True], np.diff(cuts) > 0.1])]
    n_bwd = 0 if rng.random() < 0.2 else _lane_counts(rng)
    _road(b, np.array([[0.0, 0.0], [length, 0.0]]), _lane_counts(rng, p=(0.3, 0.45, 0.25)), n_bwd,
          rng.uniform(3.0, 3.8), cuts=list(cuts))


def _curved(b, rng):
    n_fwd, n_bwd, width = _lane_counts(rng), _lane_counts(rng, 0, 2, p=(0.3, 0.4, 0.3)), rng.uniform(3.0, 3.8)
    radius = rng.uniform(25.0, 120.0) + 3 * width
    sweep = min(rng.uniform(np.deg2rad(40), np.deg2rad(110)), 120.0 / radius) * rng.choice([-1.0, 1.0])
    l1, l2 = rng.uniform(40.0, 70.0), rng.uniform(40.0, 70.0)
    centre = np.array([l1, np.sign(sweep) * radius])
    phi = -np.sign(sweep) * np.pi / 2 + np.linspace(0.0, sweep, 60)
    arc = centre + radius * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    end = arc[-1] + l2 * _direction(sweep)
    ref = np.concatenate([[[0.0, 0.0]], arc, [end]])
    total = l1 + radius * abs(sweep) + l2
    _road(b, ref, n_fwd, n_bwd, width, cuts=[l1 / total, (l1 + radius * abs(sweep)) / total])


def _merge(b, rng):
    n_main, n_bwd, width = _lane_counts(rng), _lane_counts(rng, 0, 2, p=(0.3, 0.4, 0.3)), rng.uniform(3.0, 3.8)
    length = rng.uniform(190.0, 220.0)
    x_a = rng.uniform(70.0, 90.0)                 # acceleration lane starts
    x_m = x_a + rng.uniform(30.0, 50.0)           # ... and ends, the taper starts
    x_t = x_m + rng.uniform(25.0, 35.0)           # taper joins the rightmost main lane
    fwd, _ = _road(b, np.array([[0.0, 0.0], [length, 0.0]]), n_main, n_bwd, width,
                   cuts=[x_a / length, x_m / length, x_t / length])
    right = [b.lanes[fwd[p][-1]].centerline[0] for p in (1, 2, 3)]     # rightmost lane at x_a, x_m, x_t
    p_a, p_m = right[0] - [0.0, width], right[1] - [0.0, width]         # the acceleration lane beside it
    alpha = rng.uniform(np.deg2rad(10), np.deg2rad(25))
    start = p_a - 60.0 * _direction(alpha)
    approach = bezier(start, _direction(alpha), p_a, np.array([1.0, 0.0]), k=0.3)
    accel = np.stack([p_a, p_m])
    taper = bezier(p_m, np.array([1.0, 0.0]), right[2], np.array([1.0, 0.0]), k=0.45)
    ids = [b.lane(line, width) for line in (approach, accel, taper)]
    b.link(ids[0], ids[1])
    b.link(ids[1], ids[2])
    b.link(ids[2], fwd[3][-1])
    b.lanes[ids[1]].left_neighbor = fwd[1][-1]            # merging early is a lane change
    b.areas += [_strip(resample_polyline_by_spacing(line, SPACING), 0.5 * width + MARGIN)
                for line in (approach, accel, taper)]


def _t_junction(b, rng):
    jitter = rng.uniform(-np.deg2rad(10), np.deg2rad(10), size=2)
    side = rng.choice([-1.0, 1.0]) * np.pi / 2 + rng.uniform(-np.deg2rad(25), np.deg2rad(25))
    _junction(b, rng, np.array([jitter[0], np.pi + jitter[1], side]))


def _crossing(b, rng):
    _junction(b, rng, np.arange(4) * np.pi / 2 + rng.uniform(-np.deg2rad(15), np.deg2rad(15), size=4))


def _y_split(b, rng):
    beta = rng.uniform(np.deg2rad(18), np.deg2rad(35), size=2)
    angles = np.array([np.pi + rng.uniform(-0.15, 0.15), beta[0], -beta[1]])
    lanes_in = [int(rng.integers(2, 4)), _lane_counts(rng, 1, 2), _lane_counts(rng, 1, 2)]
    lanes_out = [_lane_counts(rng, 1, 2), _lane_counts(rng, 1, 2), _lane_counts(rng, 1, 2)]
    _junction(b, rng, angles, lanes_in, lanes_out, forbidden=((1, 2), (2, 1)))


_BUILDERS = dict(straight=_straight, t_junction=_t_junction, crossing=_crossing, curved=_curved,
                 merge=_merge, y_split=_y_split)


def make_map(rng: np.random.Generator, layout: str | None = None) -> MapData:
    """A random map of family ``layout`` (one of ``LAYOUTS``; None = drawn uniformly).

    Inputs: ``rng`` the only source of randomness (same generator state -> identical arrays).
    Returns ``MapData`` with lane ids 1..M in construction order, posed by a random rotation and shift.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"make_map: rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if layout is None:
        layout = LAYOUTS[int(rng.integers(len(LAYOUTS)))]
    if layout not in _BUILDERS:
        raise ValueError(f"make_map: unknown layout {layout!r}, expected one of {LAYOUTS}")
    b = _MapBuilder()
    _BUILDERS[layout](b, rng)
    return b.build(rng)


# ------------------------------------------------------------------------------------ scenes

def make_scenarios(rng: np.random.Generator, n: int, layout: str | None = None, n_observed: int = 20,
                   n_future: int = 30, scenes_per_run: int = 4, runs_per_batch: int = 16, with_info: bool = False,
                   real_maps: list | None = None, real_map_share: float = 0.0, **options) -> list:
    """``n`` synthetic scenes: batches of ``runs_per_batch`` random maps of ``layout`` (None = a family
    drawn with ``LAYOUT_WEIGHTS`` per map), traffic simulated on all of them at once, and up to
    ``scenes_per_run`` scenes per run, each around a different focal vehicle
    (``recording.scenarios_on_maps``). ``options`` are ``TrafficConfig`` and ``RecordingConfig`` fields.

    Real maps (``real_maps.py``): with ``real_maps`` (a list of ``MapData``, ``real_maps.load_real_maps``)
    and ``real_map_share`` in (0, 1], each run of a batch is, with that chance, on a crop of a real map
    (``real_maps.make_real_map``) instead of a synthetic family; ``layout="real_map"`` makes every run
    one. With ``real_map_share = 0`` no random number is drawn for it, so the scenes are those made
    without real maps.

    Returns a list of ``Scenario`` (``(Scenario, FocalInfo)`` pairs with ``with_info``) in generation
    order; ids read ``syn-<layout>-<run>-<track>``, ``city`` is ``synthetic:<layout>``. The result is a
    deterministic function of the generator state and the arguments (batch size included).
    """
    traffic, recording = split_options(**options)
    if int(n) < 0 or int(scenes_per_run) < 1 or int(runs_per_batch) < 1:
        raise ValueError(f"make_scenarios: need n >= 0, scenes_per_run >= 1 and runs_per_batch >= 1, got {n}, "
                         f"{scenes_per_run}, {runs_per_batch}")
    if layout is not None and layout not in LAYOUTS + (REAL_LAYOUT,):
        raise ValueError(f"make_scenarios: unknown layout {layout!r}, expected one of {LAYOUTS + (REAL_LAYOUT,)}")
    share = float(real_map_share)
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"make_scenarios: real_map_share must be in [0, 1], got {real_map_share}")
    if (share > 0 or layout == REAL_LAYOUT) and not real_maps:
        raise ValueError("make_scenarios: real_map_share > 0 or layout='real_map' needs real_maps (a list of MapData)")
    weights = np.array([LAYOUT_WEIGHTS[name] for name in LAYOUTS])
    out, empty_batches, balance = [], 0, dict(turn=0, straight=0, other=0)
    while len(out) < n:
        names = ([layout] * runs_per_batch if layout is not None else
                 [LAYOUTS[i] for i in rng.choice(len(LAYOUTS), size=runs_per_batch, p=weights / weights.sum())])
        if share > 0 and layout is None:
            names = [REAL_LAYOUT if real else name for name, real in zip(names, rng.random(runs_per_batch) < share)]
        maps = [make_real_map(rng, real_maps, traffic) if name == REAL_LAYOUT else make_map(rng, name)
                for name in names]
        graphs = None   # built by the traffic model, unless a real map needs its dead ends
        if REAL_LAYOUT in names:
            graphs = [real_lane_graph(m, traffic) if name == REAL_LAYOUT else build_lane_graph(m, traffic)
                      for m, name in zip(maps, names)]
        runs = scenarios_on_maps(maps, rng, n_observed, n_future, scenes_per_run, recording, graphs=graphs,
                                 id_prefixes=[f"syn-{name}" for name in names],
                                 cities=[f"synthetic:{name}" for name in names], with_info=with_info,
                                 balance=balance, traffic=traffic)
        scenes = [s for run in runs for s in run]
        empty_batches = 0 if scenes else empty_batches + 1
        if empty_batches >= 10:
            raise ValueError(f"make_scenarios: 10 batches in a row without a moving focal vehicle (options {options})")
        out += scenes[:n - len(out)]
    return out


def make_scenario(rng: np.random.Generator, layout: str | None = None, n_observed: int = 20, n_future: int = 30,
                  **options) -> Scenario:
    """One synthetic scene (10 Hz, ``n_observed`` history + ``n_future`` future steps) on a fresh map of
    ``layout`` (None = a random family). ``options``: ``TrafficConfig`` / ``RecordingConfig`` fields.
    Deterministic given the generator state."""
    return make_scenarios(rng, 1, layout, n_observed, n_future, scenes_per_run=1, runs_per_batch=1, **options)[0]
