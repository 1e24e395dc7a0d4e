"""``TrafficConfig``: the settings of the traffic model (``traffic.py``, ``lane_graph.py``), SI units."""
from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass(frozen=True)
class TrafficConfig:
    """Every knob of the traffic model (SI units); the scene recording has ``recording.RecordingConfig``."""
    dt: float = 0.1
    a_lat_max: float = 3.0                 # curvature speed limit v <= sqrt(a_lat_max / kappa)
    density: tuple = (1 / 35, 1 / 14)      # vehicles per metre of lane at the start (range per run)
    approach_boost: float = 3.0            # density factor on lanes leading to a route choice
    v0: tuple = (5.0, 14.5)                # desired speeds of ordinary vehicles
    slow_share: float = 0.1                # slow leaders with desired speed in ``slow_v0``
    slow_v0: tuple = (3.0, 5.0)
    bus_share: float = 0.05                # 11-12 m long, desired speed 5-9 m/s
    stop_share: float = 0.1                # vehicles that stop once, for ``stop_wait`` seconds
    stop_wait: tuple = (1.0, 3.0)          # s, range of the waiting time of a stopping vehicle
    parked_density: float = 0.0            # parked cars per metre beside rightmost lanes (kinematics.py)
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

    @classmethod
    def from_options(cls, **options) -> "TrafficConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"TrafficConfig: unknown option(s) {unknown}; known: {sorted(known)}")
        return cls(**options)
