"""Argoverse 2 sensor logs -> forecasting scenarios: the SE(3) transform by hand, the two real logs
(toy_data/argoverse2/sensor_logs), the AV2 writer / reader round trip, the CLI, and clear errors."""
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.feather as feather
import pytest
from matplotlib.path import Path as PolygonPath

from goirl_ref.__main__ import main
from goirl_ref.experiments import load_split_scenarios as load_split
from goirl_ref.scene.av2 import AV_TRACK_ID, load_map, load_scenario, save_scenario
from goirl_ref.scene.av2_sensor import (
    ego_to_city, interpolate_poses, load_sensor_log, quat_to_rotation, read_log_tracks, track_velocities,
    window_timestamps,
)
from goirl_ref.scene.av2_toy_data import EGO_LOG_ID as EGO_LOG, PLAIN_LOG_ID as PLAIN_LOG, SENSOR_LOGS_DIR
from goirl_ref.scene.scenario import FOCAL_TRACK, UNSCORED_TRACK
from helpers import assert_scenarios_equal

WINDOWS = {EGO_LOG: 678, PLAIN_LOG: 308}               # 20 + 30 steps, stride 10


def _log(log_id) -> Path:
    return SENSOR_LOGS_DIR / log_id


def _yaw_quat(yaw):
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


# ------------------------------------------------------------------------------------------ geometry

def test_ego_to_city_hand_computed():
    # ego at (10, 20, 1) turned 90 deg left; an object 1 m ahead and 2 m left, turned 30 deg in the ego frame
    centre, heading = ego_to_city(_yaw_quat(np.pi / 2), np.array([10.0, 20.0, 1.0]), _yaw_quat(np.pi / 6),
                                  np.array([1.0, 2.0, 0.5]))
    assert np.allclose(centre, [8.0, 21.0, 1.5], rtol=0, atol=1e-12)      # R_z(90) (1, 2, .5) = (-2, 1, .5)
    assert np.isclose(heading, 2 * np.pi / 3, rtol=0, atol=1e-12)        # 90 + 30 deg
    # ego rolled 180 deg about x (q = (0, 1, 0, 0), R = diag(1, -1, -1)): y and z flip, a yaw of 30 becomes -30
    centre, heading = ego_to_city(np.array([0.0, 1.0, 0.0, 0.0]), np.array([1.0, 1.0, 1.0]), _yaw_quat(np.pi / 6),
                                  np.array([1.0, 2.0, 3.0]))
    assert np.allclose(quat_to_rotation(np.array([0.0, 1.0, 0.0, 0.0])), np.diag([1.0, -1.0, -1.0]), atol=1e-15)
    assert np.allclose(centre, [2.0, -1.0, -2.0], rtol=0, atol=1e-12)
    assert np.isclose(heading, -np.pi / 6, rtol=0, atol=1e-12)


def test_interpolate_poses_slerp_and_exact_at_pose_times():
    times = np.array([1_000, 2_000], dtype=np.int64)
    q = np.stack([_yaw_quat(0.0), _yaw_quat(np.pi / 2)])
    t = np.array([[0.0, 0.0, 0.0], [4.0, -2.0, 1.0]])
    q_out, t_out = interpolate_poses(times, q, t, np.array([1_000, 1_250, 1_500, 2_000]))
    assert np.allclose(q_out, np.stack([_yaw_quat(a) for a in (0.0, np.pi / 8, np.pi / 4, np.pi / 2)]), atol=1e-12)
    assert np.allclose(t_out, [[0, 0, 0], [1.0, -0.5, 0.25], [2.0, -1.0, 0.5], [4.0, -2.0, 1.0]], atol=1e-12)
    assert np.array_equal(q_out[0], q[0]) and np.array_equal(t_out[[0, 3]], t)


def test_track_velocities_backward_differences():
    positions = np.zeros((1, 5, 2))
    positions[0, :, 0] = [0.0, 1.0, 3.0, 0.0, 10.0]
    valid = np.array([[True, True, True, False, True]])
    v = track_velocities(positions, valid, np.array([0, 100, 300, 400, 500]) * 1_000_000)
    assert np.allclose(v[0, :, 0], [10.0, 10.0, 10.0, 0.0, 0.0]) and np.all(v[..., 1] == 0)


def test_window_timestamps_are_a_fixed_point_of_the_av2_storage():
    t = window_timestamps(315975581059920000, 50)
    assert np.allclose(np.diff(t), 0.1, rtol=0, atol=1e-6) and t[0] == 315975581059920000 / 1e9
    assert np.array_equal(np.linspace(t[0] * 1e9, t[-1] * 1e9, 50) / 1e9, t)


# ------------------------------------------------------------------------------------------ real logs

@pytest.mark.parametrize("log_id", [EGO_LOG, PLAIN_LOG])
def test_real_log_positions_lie_on_the_drivable_area(log_id):
    log = read_log_tracks(_log(log_id))
    areas = [PolygonPath(p) for p in load_map(log["map_path"]).drivable_areas]

    def inside(xy):
        return np.any([a.contains_points(xy) for a in areas], axis=0)

    assert log["track_ids"][0] == AV_TRACK_ID and log["track_ids"].count(AV_TRACK_ID) == 1
    av = log["positions"][0][log["valid"][0]]
    assert len(av) == 156 and inside(av).all()                               # every ego position
    speed = np.linalg.norm(log["velocities"], axis=-1)
    vehicles = np.isin(log["object_types"], ("vehicle", "bus"))[:, None] & log["valid"] & (speed > 3.0)
    fraction = inside(log["positions"][vehicles]).mean()
    assert vehicles.sum() > 500 and fraction >= 0.9, (vehicles.sum(), fraction)


def test_ego_rows_and_poses_give_one_av_track():
    ego = read_log_tracks(_log(EGO_LOG))
    assert "27c6325e-81c4-458a-8e45-628550c80da3" not in ego["track_ids"]    # the EGO_VEHICLE uuid became "AV"
    plain = read_log_tracks(_log(PLAIN_LOG))
    pose = feather.read_table(_log(PLAIN_LOG) / "city_SE3_egovehicle.feather").to_pydict()
    rows = np.searchsorted(np.array(pose["timestamp_ns"]), plain["sweep_times"])
    assert np.array_equal(np.array(pose["timestamp_ns"])[rows], plain["sweep_times"])   # sweeps hit pose times
    assert np.allclose(plain["positions"][0], np.stack([pose["tx_m"], pose["ty_m"]], 1)[rows], rtol=0, atol=1e-12)
    assert plain["valid"][0].all() and plain["city"] == ego["city"] == "pittsburgh"


@pytest.mark.parametrize("log_id", [EGO_LOG, PLAIN_LOG])
def test_window_count_and_focal_tracks(log_id):
    scenarios = load_sensor_log(_log(log_id))
    assert len(scenarios) == WINDOWS[log_id]
    for s in scenarios[::37]:
        assert (s.n_observed, s.n_future) == (20, 30) and s.valid[s.focal_index].all()
        assert s.object_types[s.focal_index] in ("vehicle", "bus") and s.track_ids[s.av_index] == AV_TRACK_ID
        assert s.track_categories[s.focal_index] == FOCAL_TRACK and s.track_categories[s.av_index] == UNSCORED_TRACK
        assert s.scenario_id.startswith(f"{log_id}_") and s.track_ids[s.focal_index] in s.scenario_id
        assert np.allclose(np.diff(s.timestamps), 0.1, rtol=0, atol=1e-6)
        assert not {"static", "construction"} & set(s.object_types)
    assert len({s.scenario_id for s in scenarios}) == len(scenarios)
    assert len(load_sensor_log(_log(log_id), stride=50)) < len(scenarios) / 2


def test_window_survives_the_av2_writer_and_reader_exactly(tmp_path):
    scenarios = load_sensor_log(_log(EGO_LOG))
    s = scenarios[len(scenarios) // 2]
    save_scenario(s, tmp_path / s.scenario_id)
    assert_scenarios_equal(s, load_scenario(tmp_path / s.scenario_id), exact=True)


def test_convert_cli_writes_what_av2_dir_reads(tmp_path, capsys):
    assert main(["convert-sensor-logs", str(_log(PLAIN_LOG)), str(tmp_path / "out"), "--stride", "200"]) == 0
    assert "25 windows" in capsys.readouterr().out
    back = load_split(None, "test", av2_dir=tmp_path / "out")
    expected = {s.scenario_id: s for s in load_sensor_log(_log(PLAIN_LOG), stride=200)}
    assert len(back) == len(expected) == 25
    for s in back[:3]:
        assert_scenarios_equal(expected[s.scenario_id], s, exact=True)


# ------------------------------------------------------------------------------------------ bad input

def _edit(folder: Path, name: str, change):
    path = folder / name
    table = feather.read_table(path)
    feather.write_feather(change(table), path)


def _set(table, column, fn):
    values = np.array(table.column(column).to_pylist())
    return table.set_column(table.column_names.index(column), column, pa.array(fn(values)))


def _scale_row(column, row, factor):
    def fn(t):
        for c in ("qw", "qx", "qy", "qz") if column == "q" else (column,):
            t = _set(t, c, lambda v: np.where(np.arange(len(v)) == row, v * factor, v))
        return t
    return fn


ANN, POSE = "annotations.feather", "city_SE3_egovehicle.feather"
CORRUPTIONS = {
    "missing pose file": (lambda f: (f / POSE).unlink(), f"{POSE}: file not found"),
    "missing annotations": (lambda f: (f / ANN).unlink(), "expected one of annotations.feather or"),
    "missing map": (lambda f: shutil.rmtree(f / "map"), "expected one file log_map_archive_*.json, found 0"),
    "missing column": (lambda f: _edit(f, ANN, lambda t: t.drop(["qz"])), f"{ANN}: missing column 'qz'"),
    "missing pose column": (lambda f: _edit(f, POSE, lambda t: t.drop(["ty_m"])), f"{POSE}: missing column 'ty_m'"),
    "wrong type": (lambda f: _edit(f, POSE, lambda t: _set(t, "timestamp_ns", lambda v: v.astype(float))),
                   f"{POSE}: column 'timestamp_ns' has type double, expected int"),
    "null": (lambda f: _edit(f, ANN, lambda t: t.set_column(1, "track_uuid", pa.array(
        [None] + t.column("track_uuid").to_pylist()[1:], pa.string()))), f"{ANN}: column 'track_uuid' has 1 null"),
    "non-unit pose quaternion": (lambda f: _edit(f, POSE, _scale_row("q", 7, 1.01)),
                                 f"{POSE}: columns 'qw, qx, qy, qz' are not a unit quaternion on 1 rows (first: row 7"),
    "non-unit box quaternion": (lambda f: _edit(f, ANN, _scale_row("q", 3, 0.5)),
                                f"{ANN}: columns 'qw, qx, qy, qz' are not a unit quaternion on 1 rows (first: row 3"),
    "NaN": (lambda f: _edit(f, ANN, _scale_row("tx_m", 11, np.nan)), f"{ANN}: column 'tx_m' is NaN/inf on 1 rows"),
    "inf": (lambda f: _edit(f, POSE, _scale_row("ty_m", 5, np.inf)), f"{POSE}: column 'ty_m' is NaN/inf on 1 rows"),
    "times outside the pose range": (lambda f: _edit(f, POSE, lambda t: t.slice(0, 242)),   # sweeps 0..120
                                     f"{ANN}: column 'timestamp_ns': 35 sweep times lie outside the pose range"),
    "duplicate pose times": (lambda f: _edit(f, POSE, lambda t: pa.concat_tables([t, t.slice(9, 1)])),
                             f"{POSE}: column 'timestamp_ns' has duplicate pose timestamps"),
    "duplicate track timestamp": (lambda f: _edit(f, ANN, lambda t: pa.concat_tables([t, t.slice(100, 1)])),
                                  "columns 'track_uuid', 'timestamp_ns': track"),
    "dropped sweep": (lambda f: _edit(f, ANN, lambda t: t.filter(pc.not_equal(
        t.column("timestamp_ns"), np.unique(t.column("timestamp_ns").to_numpy())[60]))),
        "sweeps must be 0.1 +- 0.01 s apart (10 Hz); sweep 60 is 0.2"),
    "unknown category": (lambda f: _edit(f, ANN, lambda t: _set(t, "category", lambda v: np.where(
        np.arange(len(v)) == 4, "SPACESHIP", v))), f"{ANN}: column 'category': unknown categories ['SPACESHIP']"),
    "category changes": (lambda f: _edit(f, ANN, lambda t: _set(t, "category", lambda v: np.where(
        (v == "BUS") & (np.arange(len(v)) == np.flatnonzero(v == "BUS")[-1]), "TRUCK", v))),
        f"{ANN}: column 'category' changes within track"),
}


@pytest.fixture(scope="module")
def plain_copy_source():
    return _log(PLAIN_LOG)


@pytest.mark.parametrize("case", list(CORRUPTIONS))
def test_corrupted_logs_raise_clear_errors(case, plain_copy_source, tmp_path):
    folder = tmp_path / PLAIN_LOG
    shutil.copytree(plain_copy_source, folder)
    for path in folder.rglob("*"):
        path.chmod(0o644 if path.is_file() else 0o755)
    corrupt, message = CORRUPTIONS[case]
    corrupt(folder)
    with pytest.raises(ValueError) as err:
        load_sensor_log(folder)
    assert message in str(err.value) and str(folder) in str(err.value), str(err.value)


def test_bad_window_arguments():
    with pytest.raises(ValueError, match="stride must be an int >= 1"):
        load_sensor_log("nowhere", stride=0)
    with pytest.raises(ValueError, match="the log has 156 sweeps, a window needs 200"):
        load_sensor_log(_log(PLAIN_LOG), n_observed=100, n_future=100)
