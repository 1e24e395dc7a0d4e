"""Recorded scenes from traffic runs: focal choice, manoeuvre labels, tracking noise, view radius.

``scenarios_on_maps`` turns runs of the traffic model (``synthetic/traffic.py``) into recorded ``Scenario``s
(docs/data.md). One run per map, all simulated together; each scene is a window of ``n_observed +
n_future`` steps starting at ``warmup + window_shifts`` around a different focal vehicle:

* focal choice: candidates are on the map throughout the window, no bus, faster than
  ``min_focal_speed`` at the present (``focal_candidates``); picks favour junction decisions (a lane
  with >= 2 successors passed into one of them early in the future) with ``junction_share`` and keep
  turns at ``turn_share`` among them (``_pick_focals``);
* focal kinematics (``focal_mix``, default "synthetic": the choice above): with shares of the
  ``kinematics.FOCAL_KINDS`` (moving / slow / starting / stopping / stationary, from the true window),
  each pick is of the kind furthest below its share (``_pick_by_kind``); moving picks keep the turn
  share. ``split_options`` then gives the traffic parked cars and longer stops (``MIX_TRAFFIC``) and the
  moving picks no junction preference (``MIX_RECORDING``) unless those options are set;
* manoeuvre labels of the true future: ``classify_futures`` into ``MANEUVERS`` (left / right /
  straight / lane change / stationary) from the heading change and the lateral offset;
* recording: positions get AR(1) tracking noise, velocities and headings white noise; another vehicle
  is valid while on the map and within ``view_radius`` of the focal's true position, so agents appear
  and disappear; the focal is valid throughout.

Every knob of the recording lives in ``RecordingConfig``; the traffic itself is set by ``TrafficConfig``.
``split_options`` sorts keyword options (as ``make_scenarios`` takes them) into the two.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import NamedTuple

import numpy as np
from scipy.signal import lfilter

from goirl_ref.scene.geometry import wrap_angle
from goirl_ref.scene.scenario import FOCAL_TRACK, SCORED_TRACK, TRACK_FRAGMENT, UNSCORED_TRACK, Scenario
from goirl_ref.scene.synthetic.config import TrafficConfig
from goirl_ref.scene.synthetic.kinematics import FOCAL_KINDS, focal_kinds, focal_shares, park_vehicles
from goirl_ref.scene.synthetic.traffic import LaneGraph, TrafficResult, simulate_traffic_batch

MANEUVERS = ("left", "right", "straight", "lane_change", "stationary")
# traffic settings a kinematic focal mix gets unless given: parked cars, and stops long enough that
# cars stand, start and stop within a 5-s window. A stationary pick is drawn among every stationary
# vehicle of a run, so parked cars and cars waiting in a lane compete: these numbers put about a quarter
# of the stationary focals waiting in a lane and the rest parked, as on the real logs
# (realism.placement_shares, docs/data.md). With MIX_RECORDING, moving picks do not favour junction
# decisions. Both were chosen by benchmarks/mix_realism.py: of its 18 candidates (stop share, parked
# density, junction share) this one's validation split lies closest to the real logs
# (realism.realism_distance; docs/data.md)
MIX_TRAFFIC = dict(parked_density=1 / 160, stop_share=0.4, stop_wait=(2.0, 30.0))
MIX_RECORDING = dict(junction_share=0.0)


@dataclass(frozen=True)
class RecordingConfig:
    """Every knob of the scene recording (SI units; simulation steps of ``TrafficConfig.dt``)."""
    warmup: int = 10                       # steps simulated before the earliest scene window
    window_shifts: tuple = (0, 5, 10, 15, 20, 25, 30, 35, 40)   # scene windows start at warmup + shift
    decision_within: int = 20              # a junction decision must fall in the first steps of the future
    view_radius: float = 60.0              # m, other agents are valid while this close to the focal
    position_noise: float = 0.05           # m, AR(1) tracking noise (stationary std) on positions
    noise_correlation: float = 0.9         # AR(1) coefficient per step
    velocity_noise: float = 0.1            # m/s
    heading_noise: float = 0.02            # rad
    min_focal_speed: float = 2.0           # m/s at the present step
    junction_share: float = 0.85           # chance to pick a focal that passes a junction decision
    turn_share: float = 0.5                # among those, the share of turning ones
    plain_scenes_per_run: int = 2          # at most this many scenes from a run without junction decisions
    focal_mix: object = "synthetic"        # "synthetic", "real" or 5 shares of kinematics.FOCAL_KINDS

    def __post_init__(self):
        focal_shares(self.focal_mix)       # ValueError on a bad mix


def split_options(**options) -> tuple:
    """Keyword options -> ``(TrafficConfig, RecordingConfig)``; ValueError names unknown ones. With a
    kinematic ``focal_mix`` the options missing from ``options`` default to ``MIX_TRAFFIC`` and
    ``MIX_RECORDING``."""
    traffic_names = {f.name for f in fields(TrafficConfig)}
    recording_names = {f.name for f in fields(RecordingConfig)}
    unknown = sorted(set(options) - traffic_names - recording_names)
    if unknown:
        raise ValueError(f"unknown option(s) {unknown}; known: TrafficConfig {sorted(traffic_names)}, "
                         f"RecordingConfig {sorted(recording_names)}")
    recording = {k: v for k, v in options.items() if k in recording_names}
    traffic = {k: v for k, v in options.items() if k in traffic_names}
    if focal_shares(recording.get("focal_mix", RecordingConfig.focal_mix)) is not None:
        traffic, recording = {**MIX_TRAFFIC, **traffic}, {**MIX_RECORDING, **recording}
    return TrafficConfig(**traffic), RecordingConfig(**recording)


def settings_dict(traffic: TrafficConfig, recording: RecordingConfig) -> dict:
    """Both configs as one JSON-ready dict, traffic fields first (the ``traffic`` entry of dataset
    manifests and ``toy_data/settings.json``)."""
    return {**asdict(traffic), **asdict(recording)}


def classify_futures(xy, n_observed: int, turn_angle: float = np.deg2rad(30.0), lane_offset: float = 2.0):
    """The manoeuvre of each of C (C, T, 2) tracks after the present step: (C,) array of ``MANEUVERS``.

    Headings from 0.5-s displacements at the present step and at the end; ``|dpsi| > turn_angle`` is a
    turn (left if dpsi > 0). Otherwise the end point's lateral offset in the present frame, minus the
    offset a constant-curvature path with the same heading change would have (``d sin(dpsi / 2)``), is a
    lane change when above ``lane_offset``. Less than 2 m travelled in the future is ``stationary``.
    """
    xy = np.asarray(xy, dtype=np.float64)
    p = int(n_observed) - 1
    if xy.ndim != 3 or xy.shape[2] != 2 or not 6 <= n_observed <= xy.shape[1] - 5:
        raise ValueError(f"classify_futures: need (C, T, 2) tracks with 6 <= n_observed <= T - 5, got {xy.shape}, "
                         f"n_observed={n_observed}")
    travel = xy[:, -1] - xy[:, p]
    dist = np.hypot(travel[:, 0], travel[:, 1])
    before, after = xy[:, p] - xy[:, p - 5], xy[:, -1] - xy[:, -6]
    standing = np.hypot(before[:, 0], before[:, 1]) < 0.5       # use the first future motion instead
    before = np.where(standing[:, None], xy[:, min(p + 5, xy.shape[1] - 1)] - xy[:, p], before)
    psi0 = np.arctan2(before[:, 1], before[:, 0])
    dpsi = wrap_angle(np.arctan2(after[:, 1], after[:, 0]) - psi0)
    lateral = -np.sin(psi0) * travel[:, 0] + np.cos(psi0) * travel[:, 1]
    label = np.where(np.abs(lateral - dist * np.sin(dpsi / 2)) > lane_offset, "lane_change", "straight")
    label = np.where(np.abs(dpsi) > turn_angle, np.where(dpsi > 0, "left", "right"), label)
    return np.where(dist < 2.0, "stationary", label).astype("<U11")


def classify_future(xy, n_observed: int, **thresholds) -> str:
    """``classify_futures`` of one (T, 2) track."""
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2:
        raise ValueError(f"classify_future: need a (T, 2) track, got shape {xy.shape}")
    return str(classify_futures(xy[None], n_observed, **thresholds)[0])


class FocalInfo(NamedTuple):
    track: int            # row of the focal in the TrafficResult
    start: int            # first simulated step of the scene window
    junction: bool        # passes from a lane with >= 2 successors into one of them early in the future
    maneuver: str         # classify_future of its true track


def _ar1_noise(rng, shape, sigma, rho):
    """Stationary AR(1) noise along axis 1: e_0 ~ N(0, s^2), e_t = rho e_{t-1} + s sqrt(1 - rho^2) xi_t."""
    white = rng.standard_normal(shape) * sigma
    white[:, 1:] *= np.sqrt(1.0 - rho ** 2)
    return lfilter([1.0], [1.0, -rho], white, axis=1)


def focal_candidates(result: TrafficResult, start: int, n_observed: int, n_future: int,
                     config: RecordingConfig = RecordingConfig()) -> list:
    """``FocalInfo`` of every vehicle that may be the focal of the window ``[start, start + n_observed +
    n_future)``: on the map throughout, no bus, faster than ``min_focal_speed`` at the present.

    ``junction``: within the first ``decision_within`` future steps it passes from a lane with at least
    two successors into one of them (a route choice the predictor has to make).
    """
    g, end, p = result.graph, start + n_observed + n_future, start + n_observed - 1
    ok = result.active[:, start:end].all(axis=1) & ~result.is_bus & (result.speed[:, p] > config.min_focal_speed)
    rows = np.flatnonzero(ok)
    lanes = result.lane[rows, p:min(end, p + 1 + config.decision_within)]            # C, D + 1
    prev, nxt = lanes[:, :-1], lanes[:, 1:]
    n_succ = (g.successors >= 0).sum(axis=1)
    passes = (g.successors[prev] == nxt[..., None]).any(axis=-1) & (n_succ[prev] >= 2)
    maneuvers = classify_futures(result.positions[rows, start:end], n_observed) if rows.size else []
    return [FocalInfo(int(a), int(start), bool(j), str(m)) for a, j, m in zip(rows, passes.any(axis=1), maneuvers)]


def _pick_focals(candidates: list, n: int, rng, config: RecordingConfig, balance: dict) -> list:
    """Up to ``n`` focals, one scene per vehicle (``plain_scenes_per_run`` if the run has no junction
    decision).

    A pick is a junction decision with chance ``junction_share`` (when the run has any), else another
    candidate. Among junction decisions the kind (turn / straight) is the one behind its share
    ``turn_share`` in the running counts ``balance`` (updated; shared across runs by the caller). If the
    run never offered that kind, the pick is another candidate; if it offered it but it is used up, the
    run gives no more scenes, so straight decisions do not crowd out the rarer turns (the caller
    simulates more runs instead).
    """
    pools = {"turn": [], "straight": [], "other": []}
    for c in candidates:
        key = "other" if not c.junction else ("turn" if c.maneuver in ("left", "right") else "straight")
        pools[key].append(c)
    has_junction = bool(pools["turn"] or pools["straight"])
    had = {key: bool(pool) for key, pool in pools.items()}
    chosen, used = [], set()
    n = n if has_junction else min(n, config.plain_scenes_per_run)
    while len(chosen) < n:
        for key in pools:
            pools[key] = [c for c in pools[key] if c.track not in used]
        key = "other"
        if has_junction and (rng.random() < config.junction_share or not pools["other"]):
            junctions = balance["turn"] + balance["straight"] + 1
            key = "turn" if balance["turn"] < config.turn_share * junctions else "straight"
            if not pools[key] and not had[key]:     # this run never offered that kind: no decision scene
                key = "other"
        if not pools[key]:
            break
        chosen.append(pools[key][int(rng.integers(len(pools[key])))])
        used.add(chosen[-1].track)
        balance[key] += 1
    return chosen


def scenarios_on_map(map_data, rng: np.random.Generator, n_observed: int = 20, n_future: int = 30,
                     n_scenes: int = 1, config: RecordingConfig = RecordingConfig(), graph: LaneGraph | None = None,
                     id_prefix: str = "traffic", city: str = "", with_info: bool = False,
                     traffic: TrafficConfig = TrafficConfig()) -> list:
    """Up to ``n_scenes`` recorded scenes of one traffic run on ``map_data`` (see ``scenarios_on_maps``)."""
    return scenarios_on_maps([map_data], rng, n_observed, n_future, n_scenes, config,
                             None if graph is None else [graph], [id_prefix], [city], with_info, traffic=traffic)[0]


def scenarios_on_maps(maps: list, rng: np.random.Generator, n_observed: int = 20, n_future: int = 30,
                      n_scenes: int = 1, config: RecordingConfig = RecordingConfig(), graphs: list | None = None,
                      id_prefixes: list | None = None, cities: list | None = None, with_info: bool = False,
                      balance: dict | None = None, traffic: TrafficConfig = TrafficConfig()) -> list:
    """One traffic run per map (simulated together) and up to ``n_scenes`` scenes per run, each around a
    different focal vehicle, in windows starting at ``warmup + window_shifts`` (one per scene).
    ``config`` sets the recording, ``traffic`` the simulation (``simulate_traffic_batch``).

    Recording: positions get AR(1) tracking noise, velocities and headings white noise; another
    vehicle is valid while it is on the map and within ``view_radius`` of the focal's true position
    (so agents appear and disappear); the focal is valid throughout. Track categories: focal 3,
    valid throughout 2, valid at the present 1, else 0 (fragment). Returns, per map, a list of
    ``Scenario`` (``(Scenario, FocalInfo)`` pairs with ``with_info``), possibly shorter than
    ``n_scenes`` (see ``_pick_focals``; ``balance``: running counts of the focal kinds, a dict with
    keys turn / straight / other, to keep the turn share across several calls; with a kinematic
    ``config.focal_mix`` also the kinds). With ``traffic.parked_density`` > 0 each run gets parked cars
    (``kinematics.park_vehicles``) and its map their parking bays. The scenes of a map share its
    ``MapData`` object.
    """
    t = n_observed + n_future
    if n_observed < 6 or n_future < 5:
        raise ValueError(f"scenarios_on_maps: need n_observed >= 6 and n_future >= 5, got {n_observed}, {n_future}")
    shifts = sorted({int(w) for w in config.window_shifts} | {0})
    n_steps = config.warmup + max(shifts) + t
    results = simulate_traffic_batch(maps, rng, n_steps, traffic, graphs)
    id_prefixes = ["traffic"] * len(maps) if id_prefixes is None else id_prefixes
    cities = [""] * len(maps) if cities is None else cities
    balance = dict(turn=0, straight=0, other=0) if balance is None else balance
    shares = focal_shares(config.focal_mix)
    out = []
    for map_data, result, prefix, city in zip(maps, results, id_prefixes, cities):     # loop over runs
        if traffic.parked_density > 0:
            result, map_data = park_vehicles(result, map_data, rng, traffic.parked_density)
        if shares is None:
            candidates = [c for w in shifts for c in focal_candidates(result, config.warmup + w, n_observed,
                                                                     n_future, config)]
            chosen = _pick_focals(candidates, n_scenes, rng, config, balance)
        else:
            anyone = replace(config, min_focal_speed=-np.inf)
            candidates = [c for w in shifts for c in focal_candidates(result, config.warmup + w, n_observed,
                                                                     n_future, anyone)]
            chosen = _pick_by_kind(candidates, _kinds(result, candidates, t, traffic.dt), n_scenes, rng, config,
                                   balance, shares)
        out.append(_record(map_data, result, chosen, rng, n_observed, t, config, traffic.dt, prefix, city,
                           with_info))
    return out


def _kinds(result: TrafficResult, candidates: list, t: int, dt: float) -> list:
    """``kinematics.focal_kinds`` of each candidate's true track over its window of ``t`` steps."""
    if not candidates:
        return []
    return focal_kinds(np.stack([result.positions[c.track, c.start:c.start + t] for c in candidates]), dt).tolist()


def _pick_by_kind(candidates: list, kinds: list, n: int, rng, config: RecordingConfig, balance: dict,
                  shares: dict) -> list:
    """Up to ``n`` focals, one scene per vehicle, each of the kind furthest below its share in the
    running counts ``balance`` (keys ``FOCAL_KINDS``, added when missing; shared across runs). A moving
    pick is made by ``_pick_focals`` (junction and turn shares). If the run never offered the kind that
    is due, or it is used up, the run gives no more scenes (the caller simulates more runs), so the
    common kinds do not crowd out the rare ones.
    """
    pools = {k: [c for c, kind in zip(candidates, kinds) if kind == k] for k in FOCAL_KINDS}
    chosen, used = [], set()
    while len(chosen) < n:
        picked = sum(balance.get(k, 0) for k in FOCAL_KINDS) + 1
        kind = max(FOCAL_KINDS, key=lambda k: shares[k] * picked - balance.get(k, 0))
        pool = [c for c in pools[kind] if c.track not in used]
        if not pool:
            break
        pick = (_pick_focals(pool, 1, rng, config, balance) if kind == "moving"
                else [pool[int(rng.integers(len(pool)))]])
        if not pick:
            break
        chosen += pick
        used.add(pick[0].track)
        balance[kind] = balance.get(kind, 0) + 1
    return chosen


def _record(map_data, result, chosen, rng, n_observed, t, config, dt, prefix, city, with_info) -> list:
    """The ``Scenario`` of each chosen focal: noisy tracks of the vehicles in view, in its window."""
    if not chosen:
        return []
    n_agents, n_steps = result.active.shape
    noisy_xy = result.positions + _ar1_noise(rng, (n_agents, n_steps, 2), config.position_noise,
                                             config.noise_correlation)
    headings = result.headings + config.heading_noise * rng.standard_normal((n_agents, n_steps))
    velocities = result.velocities + config.velocity_noise * rng.standard_normal((n_agents, n_steps, 2))
    run_id = f"{int(rng.integers(2 ** 40)):010x}"
    out = []
    for info in chosen:                               # a handful of scenes per run
        f, win = info.track, slice(info.start, info.start + t)
        true_xy = result.positions[:, win]
        near = np.hypot(*(true_xy - true_xy[f][None]).transpose(2, 0, 1)) <= config.view_radius
        valid = result.active[:, win] & near
        keep = np.flatnonzero(valid.any(axis=1))
        v = valid[keep]
        focal = int(np.flatnonzero(keep == f)[0])
        categories = np.where(v.all(axis=1), SCORED_TRACK,
                              np.where(v[:, n_observed - 1], UNSCORED_TRACK, TRACK_FRAGMENT)).astype(np.int64)
        categories[focal] = FOCAL_TRACK
        scenario = Scenario(
            scenario_id=f"{prefix}-{run_id}-{f:03d}", positions=np.where(v[..., None], noisy_xy[keep, win], 0.0),
            valid=v, headings=np.where(v, headings[keep, win], 0.0),
            velocities=np.where(v[..., None], velocities[keep, win], 0.0),
            track_ids=[str(a) for a in keep], object_types=["bus" if result.is_bus[a] else "vehicle" for a in keep],
            track_categories=categories, focal_index=focal, n_observed=int(n_observed),
            timestamps=np.arange(t) * dt, map=map_data, city=city)
        out.append((scenario, info) if with_info else scenario)
    return out
