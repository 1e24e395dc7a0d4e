"""The realism report: focal-agent statistics of synthetic scenes, and the same beside real logs.

No paper equation here: data checks. ``realism_report`` summarises one set of scenes (a split folder
or any iterable of ``Scenario``); ``realism_comparison`` puts a synthetic set and real Argoverse 2
sensor-log windows (``real_windows``, read with ``av2_sensor.load_sensor_log``) side by side as a
markdown table and a PNG of overlaid histograms, computed by the same code (``focal_samples``).

Per focal agent, from its recorded track (every step valid):

* speed: 0.2-s central differences of positions; acceleration: differences of those speeds over 0.4 s;
* yaw rate: 0.2-s central differences of the unwrapped recorded headings (rad/s);
* distance: path length over the window, summed over 1-s chords (tracking noise adds little);
* kind: ``kinematics.focal_kinds`` (moving / slow / starting / stopping / stationary), whose
  ``stationary`` share is the share of windows whose focal never exceeds 0.5 m/s;
* where a stationary focal stands (``placement``): its present position's distance to the nearest
  lane centreline (in a lane: < ``IN_LANE`` m; beside it: < ``AWAY`` m; away from the lanes beyond),
  whether it is on the drivable area, and whether it stands across the nearest lane's direction
  (heading more than 30 degrees off it, either way round). ``kinematics.park_vehicles`` takes its lot
  shares from these numbers on the real logs.

``realism_distance`` folds two sets' samples into one number (smaller: closer), the criterion by
which ``benchmarks/mix_realism.py`` chooses the kinematic mix's traffic settings.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from matplotlib.path import Path as PolygonPath

from goirl_ref.scene.av2_toy_data import SENSOR_LOGS_DIR
from goirl_ref.scene.npz import load_generated_split
from goirl_ref.scene.scenario import Scenario
from goirl_ref.scene.synthetic.kinematics import FOCAL_KINDS, focal_kinds
from goirl_ref.scene.synthetic.recording import MANEUVERS, classify_futures

# the real logs read by ``real_windows`` (one log folder per subfolder): the two vendored Argoverse 2 logs
REAL_LOGS_DIR = SENSOR_LOGS_DIR
# (sample, axis label, range) of each histogram of ``plot_comparison``; values outside go to the end bins
HISTOGRAMS = (("speed", "speed (m/s)", (0.0, 16.0)),
              ("acceleration", "acceleration (m/s^2)", (-5.0, 5.0)),
              ("yaw_rate", "yaw rate (rad/s)", (-1.0, 1.0)),
              ("distance", "distance over the window (m)", (0.0, 70.0)))


IN_LANE, AWAY = 1.5, 4.0      # m from the nearest lane centreline: in a lane / beside it / away from the lanes
ACROSS = np.pi / 6            # rad off the nearest lane's direction (either way round): standing across it
PLACEMENTS = ("in lane", "beside a lane", "away from the lanes", "off the drivable area", "across the lane")


def placement(s: Scenario) -> dict:
    """Where ``s``'s focal stands at the present: ``lane_distance`` (m, to the nearest centreline vertex),
    ``on_drivable`` (inside a drivable-area polygon) and ``across`` (heading more than ``ACROSS`` off the
    direction of the nearest centreline segment, modulo pi). A map without lanes: distance inf, not across."""
    f, p = s.focal_index, s.n_observed - 1
    xy, heading = s.positions[f, p], s.headings[f, p]
    distance, direction = np.inf, heading
    for lane in s.map.lanes.values():
        c = np.asarray(lane.centerline, dtype=np.float64)
        d = np.hypot(*(c - xy).T)
        i = int(np.argmin(d))
        if d[i] < distance and len(c) > 1:
            j = min(i, len(c) - 2)
            distance, direction = float(d[i]), float(np.arctan2(*(c[j + 1] - c[j])[::-1]))
    off = abs((heading - direction + np.pi / 2) % np.pi - np.pi / 2)
    on = any(PolygonPath(np.asarray(poly)).contains_point(xy) for poly in s.map.drivable_areas)
    return dict(lane_distance=distance, on_drivable=bool(on), across=bool(off > ACROSS))


def placement_shares(samples: dict) -> dict:
    """``PLACEMENTS`` shares over the stationary focal windows of ``focal_samples`` (None without any)."""
    stationary = samples["kind"] == "stationary"
    if not stationary.any():
        return None
    d = samples["lane_distance"][stationary]
    return {"in lane": float(np.mean(d < IN_LANE)), "beside a lane": float(np.mean((d >= IN_LANE) & (d < AWAY))),
            "away from the lanes": float(np.mean(d >= AWAY)),
            "off the drivable area": float(np.mean(~samples["on_drivable"][stationary])),
            "across the lane": float(np.mean(samples["across"][stationary]))}


def real_windows(log_dir=REAL_LOGS_DIR, n_observed: int = 20, n_future: int = 30, stride: int = 10) -> list:
    """Every focal window of every sensor log under ``log_dir`` (``av2_sensor.load_sensor_log``)."""
    from goirl_ref.scene.av2_sensor import load_sensor_log, log_folders     # read only for reports
    return [s for folder in log_folders(log_dir) for s in load_sensor_log(folder, n_observed, n_future, stride)]


def _focal_track(s: Scenario):
    f = s.focal_index
    if not s.valid[f].all():
        raise ValueError(f"realism report: scenario {s.scenario_id}: the focal track is not valid at every step")
    return s.positions[f], s.headings[f], s.timestamps


def focal_samples(scenes) -> dict:
    """One pass over ``scenes``: per-step samples (``speed``, ``acceleration``, ``yaw_rate``) and
    per-scene values (``distance``, ``kind``, ``maneuver``, ``layout``, constant-velocity ``ade`` /
    ``fde``, ``n_agents``, ``n_present``), as numpy arrays."""
    out = {k: [] for k in ("speed", "acceleration", "yaw_rate", "distance", "kind", "maneuver", "layout", "ade",
                           "fde", "n_agents", "n_present", "lane_distance", "on_drivable", "across")}
    for s in scenes:
        xy, heading, t = _focal_track(s)
        p, f = s.n_observed - 1, s.focal_index
        speed = np.hypot(*(xy[2:] - xy[:-2]).T) / (t[2:] - t[:-2])                # at steps 1..T-2
        out["speed"].append(speed)
        out["acceleration"].append((speed[4:] - speed[:-4]) / (t[5:-1] - t[1:-5]))  # at steps 3..T-4
        psi = np.unwrap(heading)
        out["yaw_rate"].append((psi[2:] - psi[:-2]) / (t[2:] - t[:-2]))
        dt = float(np.median(np.diff(t)))
        chords = xy[::max(int(round(1.0 / dt)), 1)]
        chords = np.vstack([chords, xy[-1:]])
        out["distance"].append(float(np.hypot(*np.diff(chords, axis=0).T).sum()))
        out["kind"].append(str(focal_kinds(xy[None], dt)[0]))
        out["maneuver"].append(str(classify_futures(xy[None], s.n_observed)[0]))
        out["layout"].append(s.city)
        horizon = t[s.n_observed:] - t[p]
        prediction = xy[p] + horizon[:, None] * s.velocities[f, p]
        error = np.hypot(*(prediction - xy[s.n_observed:]).T)
        out["ade"].append(error.mean())
        out["fde"].append(error[-1])
        out["n_agents"].append(s.n_agents)
        out["n_present"].append(int(s.valid[:, p].sum()))
        for k, v in placement(s).items():
            out[k].append(v)
    if not out["kind"]:
        raise ValueError("realism_report: no scenes")
    for k in ("speed", "acceleration", "yaw_rate"):
        out[k] = np.concatenate(out[k])
    return {k: np.asarray(v) for k, v in out.items()}


def _percentiles(x) -> dict:
    return dict(zip(("p5", "p50", "p95"), np.percentile(x, [5, 50, 95]).round(3).tolist()))


def summarize(samples: dict) -> dict:
    """The report dict of ``focal_samples`` (see ``realism_report``)."""
    n = len(samples["kind"])
    layouts, counts = np.unique(samples["layout"], return_counts=True)
    return dict(
        n_scenes=n, speed=_percentiles(samples["speed"]), acceleration=_percentiles(samples["acceleration"]),
        yaw_rate=_percentiles(samples["yaw_rate"]), distance=_percentiles(samples["distance"]),
        kinds={k: round(float(np.mean(samples["kind"] == k)), 4) for k in FOCAL_KINDS},
        stationary_placement={k: round(v, 4) for k, v in (placement_shares(samples) or {}).items()},
        maneuvers={m: round(float(np.mean(samples["maneuver"] == m)), 4) for m in MANEUVERS},
        layouts={str(k): int(c) for k, c in zip(layouts, counts)},
        agents=dict(mean_per_scene=round(float(np.mean(samples["n_agents"])), 2),
                    mean_valid_at_present=round(float(np.mean(samples["n_present"])), 2)),
        constant_velocity=dict(min_ade=round(float(np.mean(samples["ade"])), 4),
                               min_fde=round(float(np.mean(samples["fde"])), 4),
                               miss_rate=round(float(np.mean(samples["fde"] > 2.0)), 4)))


def realism_report(split_dir_or_scenarios) -> dict:
    """Summary numbers of a split folder (or an iterable of ``Scenario``, focal valid throughout).

    Returns a dict with ``n_scenes``; ``speed`` / ``acceleration`` / ``yaw_rate`` 5/50/95 percentiles
    of the focal agents over all their steps (m/s, m/s^2, rad/s) and ``distance`` percentiles over
    scenes (m; see the module docstring); ``kinds`` shares of ``kinematics.FOCAL_KINDS`` (``stationary``:
    the stationary share); ``stationary_placement`` the ``PLACEMENTS`` shares of the stationary focals
    (``placement``; empty without any); ``maneuvers`` shares of the ground-truth futures (``classify_futures``);
    ``layouts`` counts (from ``city``); ``agents`` mean agents per scene and valid at the present;
    ``constant_velocity`` minADE / minFDE @1 and miss rate (FDE > 2 m) of extrapolating the focal's
    recorded velocity at the present step.
    """
    scenes = (load_generated_split(split_dir_or_scenarios) if isinstance(split_dir_or_scenarios, (str, Path))
              else split_dir_or_scenarios)
    return summarize(focal_samples(scenes))


# the per-step / per-window samples ``realism_distance`` compares as distributions, and the shares
DISTANCE_SAMPLES = ("speed", "acceleration", "distance")
DISTANCE_SHARES = ("kinds", "stationary_placement", "maneuvers")


def realism_distance(synthetic: dict, real: dict) -> dict:
    """How far a synthetic set's ``focal_samples`` lie from a real set's: one term per quantity, and their sum.

    For each of ``DISTANCE_SAMPLES`` the 1-Wasserstein distance between the two samples divided by the
    real sample's standard deviation (scale-free); for each of ``DISTANCE_SHARES`` the total-variation
    distance between the two share vectors, ``0.5 * sum |p - q|`` (in [0, 1]; the placement shares are
    five overlapping yes/no shares, so there it is the mean absolute difference). The yaw rate is left
    out: it is set by the recording's heading noise, not by the traffic. Returns ``{term: value,
    "total": sum}``.
    """
    from scipy.stats import wasserstein_distance
    out = {}
    for name in DISTANCE_SAMPLES:
        a, b = np.asarray(synthetic[name], np.float64), np.asarray(real[name], np.float64)
        if not (np.isfinite(a).all() and np.isfinite(b).all()) or b.std() == 0:
            raise ValueError(f"realism_distance: {name}: samples must be finite and the real one not constant")
        out[name] = float(wasserstein_distance(a, b) / b.std())
    kinds = [np.array([np.mean(s["kind"] == k) for k in FOCAL_KINDS]) for s in (synthetic, real)]
    maneuvers = [np.array([np.mean(s["maneuver"] == m) for m in MANEUVERS]) for s in (synthetic, real)]
    out["kinds"] = float(0.5 * np.abs(kinds[0] - kinds[1]).sum())
    placements = [placement_shares(s) for s in (synthetic, real)]
    if placements[1] is None:
        raise ValueError("realism_distance: the real set has no stationary focal")
    out["stationary_placement"] = (1.0 if placements[0] is None else
                                   float(np.mean([abs(placements[0][k] - placements[1][k]) for k in PLACEMENTS])))
    out["maneuvers"] = float(0.5 * np.abs(maneuvers[0] - maneuvers[1]).sum())
    out["total"] = float(sum(out.values()))
    return out


def _rows(report: dict) -> list:
    """(quantity, value) rows of a report, in a fixed order."""
    rows = [("scenes", report["n_scenes"])]
    for name, unit in (("speed", "m/s"), ("acceleration", "m/s^2"), ("yaw_rate", "rad/s"), ("distance", "m")):
        rows += [(f"focal {name} {k} ({unit})", v) for k, v in report[name].items()]
    rows += [(f"kind {k}", v) for k, v in report["kinds"].items()]
    rows += [(f"stationary focals: {k}", v) for k, v in report.get("stationary_placement", {}).items()]
    rows += [(f"share {m}", v) for m, v in report["maneuvers"].items()]
    rows += [(f"layout {k}", v) for k, v in report["layouts"].items()]
    rows += [(f"agents {k}", v) for k, v in report["agents"].items()]
    rows += [(f"constant velocity {k}", v) for k, v in report["constant_velocity"].items()]
    return rows


def report_markdown(report: dict) -> str:
    """The report as a markdown table (one row per number)."""
    return "| quantity | value |\n|---|---|\n" + "".join(f"| {k} | {v} |\n" for k, v in _rows(report))


def comparison_markdown(synthetic: dict, real: dict) -> str:
    """Two reports side by side (rows of either; "-" where one has none, e.g. a layout)."""
    a, b = dict(_rows(synthetic)), dict(_rows(real))
    keys = list(dict.fromkeys([*a, *b]))
    return ("| quantity | synthetic | real logs |\n|---|---|---|\n"
            + "".join(f"| {k} | {a.get(k, '-')} | {b.get(k, '-')} |\n" for k in keys))


def write_report(report: dict, out_dir) -> None:
    """``realism_report.json`` / ``.md`` of one report in ``out_dir``."""
    out_dir = Path(out_dir)
    (out_dir / "realism_report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out_dir / "realism_report.md").write_text("# Realism report\n\n" + report_markdown(report))


def plot_comparison(synthetic: dict, real: dict, path) -> None:
    """PNG of overlaid, density-normalised histograms of ``focal_samples`` of both sets, and the kind
    shares as bars. ``matplotlib.figure.Figure`` directly: no pyplot state, no display backend."""
    from matplotlib.figure import Figure
    fig = Figure(figsize=(15, 3.2))
    axes = fig.subplots(1, len(HISTOGRAMS) + 1)
    for ax, (name, label, (low, high)) in zip(axes, HISTOGRAMS):
        bins = np.linspace(low, high, 41)
        for samples, colour, who in ((synthetic, "#1f77b4", "synthetic"), (real, "#d62728", "real logs")):
            ax.hist(np.clip(samples[name], low, high), bins=bins, density=True, alpha=0.5, color=colour, label=who)
        ax.set_xlabel(label)
    axes[0].legend()
    x = np.arange(len(FOCAL_KINDS))
    for shift, samples, colour in ((-0.2, synthetic, "#1f77b4"), (0.2, real, "#d62728")):
        axes[-1].bar(x + shift, [np.mean(samples["kind"] == k) for k in FOCAL_KINDS], 0.4, color=colour, alpha=0.7)
    axes[-1].set_xticks(x, FOCAL_KINDS, rotation=30)
    axes[-1].set_ylabel("share of windows")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def realism_comparison(synthetic_scenes, real_scenes, out_dir) -> dict:
    """Synthetic scenes (a split folder or Scenarios) beside real ones (e.g. ``real_windows()``):
    writes ``realism_comparison.json`` / ``.md`` / ``.png`` into ``out_dir`` and returns
    ``dict(synthetic=report, real=report)``."""
    if isinstance(synthetic_scenes, (str, Path)):
        synthetic_scenes = load_generated_split(synthetic_scenes)
    synthetic, real = focal_samples(synthetic_scenes), focal_samples(real_scenes)
    reports = dict(synthetic=summarize(synthetic), real=summarize(real))
    out_dir = Path(out_dir)
    (out_dir / "realism_comparison.json").write_text(json.dumps(reports, indent=2) + "\n")
    (out_dir / "realism_comparison.md").write_text(
        "# Realism: synthetic split and real logs\n\n" + comparison_markdown(reports["synthetic"], reports["real"])
        + "\n![histograms](realism_comparison.png)\n")
    plot_comparison(synthetic, real, out_dir / "realism_comparison.png")
    return reports
