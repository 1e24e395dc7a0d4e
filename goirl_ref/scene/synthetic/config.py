"""Settings of the traffic model (``traffic.py``, ``lane_graph.py``), SI units."""
from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass(frozen=True)
class TrafficConfig:
    """Every knob of the traffic model and of the scene recording (SI units)."""
    dt: float = 0.1
    a_lat_max: float = 3.0                 # curvature speed limit v <= sqrt(a_lat_max / kappa)
    density: tuple = (1 / 35, 1 / 14)      # vehicles per metre of lane at the start (range per run)
    approach_boost: float = 3.0            # density factor on lanes leading to a route choice
    v0: tuple = (5.0, 14.5)                # desired speeds of ordinary vehicles
    slow_share: float = 0.1                # slow leaders with desired speed in ``slow_v0``
    slow_v0: tuple = (3.0, 5.0)
    bus_share: float = 0.05                # 11-12 m long, desired speed 5-9 m/s
    stop_share: float = 0.1                # vehicles that stop once for 1-3 s
    spawn_rate: float = 0.25               # vehicles / s entering at each lane without predecessor
    turn_weight: float = 1.5               # route choice weight of a turning successor (straight: 1)
    lc_every: int = 5                      # steps between lane-change decisions
    lc_threshold: float = 0.2              # m/s^2, MOBIL incentive threshold
    lc_politeness: float = 0.3
    lc_discretionary: float = 0.015        # chance of a safe lane change without incentive, per decision
    lc_duration: float = 3.0               # s, lateral move from one lane centre to the other
    b_safe: float = 4.0                    # m/s^2, the most a lane change may make the new follower brake
    route_length: float = 250.0            # m of lanes chosen ahead at spawn / lane change
    lookahead: float = 100.0               # m, farther leaders are ignored
    merge_distance: float = 30.0           # m, a vehicle about to enter a's lane counts within this distance
    lane_types: tuple = ("VEHICLE", "BUS")
    # scene recording (used by ``recording.scenarios_on_maps``)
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

    @classmethod
    def from_options(cls, **options) -> "TrafficConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"TrafficConfig: unknown option(s) {unknown}; known: {sorted(known)}")
        return cls(**options)
