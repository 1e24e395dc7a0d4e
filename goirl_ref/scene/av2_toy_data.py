"""The real Argoverse 2 files committed in ``toy_data/argoverse2/``, and how they were cut down from the originals.

Argoverse 2 data by Argo AI, CC BY-NC-SA 4.0 (``toy_data/argoverse2/LICENSE``; the code is not under that
licence). The paths point into the repository checkout (``toy_data/`` is not part of an installed
package). Layout::

    toy_data/argoverse2/scenario/<id>/scenario_<id>.parquet          read by scene.av2.load_scenario
    toy_data/argoverse2/scenario/<id>/log_map_archive_<id>.json
    toy_data/argoverse2/sensor_logs/<log>/annotations[_with_ego].feather   read by scene.av2_sensor
    toy_data/argoverse2/sensor_logs/<log>/city_SE3_egovehicle.feather
    toy_data/argoverse2/sensor_logs/<log>/map/log_map_archive_<log>____<city>.json

Trimming, to what the readers use (``trim_sensor_log``): the annotation files keep the columns of
``av2_sensor.ANNOTATION_COLUMNS`` (the box sizes and ``num_interior_pts`` go); the pose files keep
every column but only the pose rows that ``av2_sensor.interpolate_poses`` uses, the two around each
sweep time (``used_pose_rows``), so every reader output is bitwise the same as on the full files. Both
are rewritten as feather V2 with the originals' lz4 compression, the same dtypes and the same row order
(without the pandas schema metadata, which named the dropped columns). The scenario parquet and all
map JSONs are copied unchanged: the official ``av2`` loaders need their unread fields (``map_id``,
``slice_id``, every point's ``z``, lane mark types, the pedestrian-crossings key), and the rest
(the crossings themselves) is about 1 per cent of a map.

    python -m goirl_ref.scene.av2_toy_data SAMPLE_DIR LOGS_DIR [--out DIR]   # rewrite the copy
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np
import pyarrow.feather as feather

from .av2_sensor import ANNOTATION_FILES, ANNOTATION_COLUMNS, POSE_FILE

AV2_TOY_DIR = Path(__file__).resolve().parents[2] / "toy_data" / "argoverse2"
SCENARIO_ROOT = AV2_TOY_DIR / "scenario"
SAMPLE_SCENARIO_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SAMPLE_SCENARIO_DIR = SCENARIO_ROOT / SAMPLE_SCENARIO_ID       # one motion-forecasting scenario, Austin
SENSOR_LOGS_DIR = AV2_TOY_DIR / "sensor_logs"
EGO_LOG_ID = "3bffdcff-c3a7-38b6-a0f2-64196d130958"            # annotations_with_ego.feather (EGO_VEHICLE rows)
PLAIN_LOG_ID = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"          # annotations.feather, the ego from its poses
FEATHER_COMPRESSION = "lz4"                                    # as the original files


def used_pose_rows(pose_times, sweep_times) -> np.ndarray:
    """Sorted indices of the pose rows ``interpolate_poses`` reads: rows i and i + 1 around each sweep.

    Inputs: pose_times (P,) int ns, strictly increasing; sweep_times (S,) int ns inside the pose range.
    ``i = clip(searchsorted(pose_times, t, "right") - 1, 0, P - 2)``, the interpolation's own bracket;
    keeping both ends of every bracket gives each sweep the same bracket in the kept rows.
    """
    pose_times = np.asarray(pose_times, dtype=np.int64)
    if len(pose_times) == 1:
        return np.zeros(1, dtype=np.int64)
    i = np.clip(np.searchsorted(pose_times, np.asarray(sweep_times, dtype=np.int64), side="right") - 1,
                0, len(pose_times) - 2)
    return np.unique(np.concatenate([i, i + 1]))


def trim_sensor_log(src, dst) -> list:
    """Write the trimmed copy of sensor log ``src`` into ``dst`` (see the module docstring); returns the paths.

    The pose rows are taken in file order (the reader sorts them by time itself).
    """
    src, dst = Path(src), Path(dst)
    names = [n for n in ANNOTATION_FILES if (src / n).is_file()]
    maps = sorted((src / "map").glob("log_map_archive_*.json"))
    if len(names) != 1 or not (src / POSE_FILE).is_file() or len(maps) != 1:
        raise ValueError(f"{src}: not a sensor log (needs one of {' or '.join(ANNOTATION_FILES)}, {POSE_FILE} "
                         f"and one map/log_map_archive_*.json)")
    annotations = feather.read_table(src / names[0]).select(list(ANNOTATION_COLUMNS))
    pose = feather.read_table(src / POSE_FILE)
    pose_times = pose.column("timestamp_ns").to_numpy()
    order = np.argsort(pose_times, kind="stable")
    used = order[used_pose_rows(pose_times[order], np.unique(annotations.column("timestamp_ns").to_numpy()))]
    (dst / "map").mkdir(parents=True, exist_ok=True)
    out = [dst / names[0], dst / POSE_FILE, dst / "map" / maps[0].name]
    feather.write_feather(annotations.replace_schema_metadata(None), out[0], compression=FEATHER_COMPRESSION)
    feather.write_feather(pose.take(np.sort(used)).replace_schema_metadata(None), out[1],
                          compression=FEATHER_COMPRESSION)
    shutil.copyfile(maps[0], out[2])
    return out


def write_av2_toy_data(sample_dir, logs_dir, out_dir=AV2_TOY_DIR) -> list:
    """Copy the scenario folder ``sample_dir`` and trim every log under ``logs_dir`` into ``out_dir``.

    Writes ``out_dir/scenario/<id>/`` (both files unchanged) and ``out_dir/sensor_logs/<log>/``;
    ``LICENSE`` and ``README.md`` of ``out_dir`` are left as they are. Returns the written paths.
    """
    sample_dir, logs_dir, out_dir = Path(sample_dir), Path(logs_dir), Path(out_dir)
    files = sorted(sample_dir.glob("scenario_*.parquet")) + sorted(sample_dir.glob("log_map_archive_*.json"))
    if len(files) != 2:
        raise ValueError(f"{sample_dir}: expected one scenario_*.parquet and one log_map_archive_*.json")
    scenario_dst = out_dir / "scenario" / sample_dir.name
    scenario_dst.mkdir(parents=True, exist_ok=True)
    paths = [Path(shutil.copyfile(f, scenario_dst / f.name)) for f in files]
    logs = sorted(p for p in logs_dir.iterdir() if (p / POSE_FILE).is_file()) if logs_dir.is_dir() else []
    if not logs:
        raise ValueError(f"{logs_dir}: no sensor log (a folder with {POSE_FILE}) in it")
    for log in logs:
        paths += trim_sensor_log(log, out_dir / "sensor_logs" / log.name)
    return paths


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m goirl_ref.scene.av2_toy_data",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("sample_dir", help="one AV2 motion-forecasting scenario folder")
    parser.add_argument("logs_dir", help="a folder of AV2 sensor logs")
    parser.add_argument("--out", default=str(AV2_TOY_DIR), help="output folder (default: toy_data/argoverse2)")
    args = parser.parse_args(argv)
    paths = write_av2_toy_data(args.sample_dir, args.logs_dir, args.out)
    total = sum(p.stat().st_size for p in paths)
    print(f"wrote {len(paths)} files, {total / 1024:.0f} KiB, to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
