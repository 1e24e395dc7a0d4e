"""The committed Argoverse 2 files (toy_data/argoverse2): the readers give on them the numbers recorded on
the untrimmed originals, trimming them again changes nothing, the pose-row rule by hand, the licence."""
import filecmp

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest

from goirl_ref.scene.av2 import load_scenario
from goirl_ref.scene.av2_sensor import ANNOTATION_COLUMNS, interpolate_poses, read_log_tracks
from goirl_ref.scene.av2_toy_data import (
    AV2_TOY_DIR, EGO_LOG_ID, PLAIN_LOG_ID, SAMPLE_SCENARIO_DIR, SENSOR_LOGS_DIR, trim_sensor_log, used_pose_rows,
    write_av2_toy_data,
)


def _fingerprint(x):
    """(sum |x|, sum x w) over a float array, w = 1.0, 1.1, ..., 1.9 repeating: order- and sign-sensitive."""
    x = np.asarray(x, dtype=np.float64).ravel()
    return np.abs(x).sum(), x @ (1.0 + (np.arange(len(x)) % 10) / 10)


# reader outputs on the original files (av2-api test data), before trimming
SCENARIO_FINGERPRINTS = {
    "positions": (4344799.356964604, 3478762.826976343), "headings": (3306.968943411941, 4330.93013521726),
    "velocities": (3494.17294670756, 3489.0018091457414), "timestamps": (34758522140.05369, 50399857112.15285),
    "lanes": (4469665.448987612, 3698674.778691947), "drivable_areas": (467546.56999999995, 383617.661),
}
LOG_FINGERPRINTS = {   # (tracks, observed cells, sweeps, first and last sweep ns); positions, headings, velocities
    EGO_LOG_ID: ((116, 12342, 156, 315975581059920000, 315975596559887000),
                 (92838729.77655545, 133024052.13266371), (18064.898395419692, -1291.4619287129494),
                 (24575.569923527328, 19023.867834996152)),
    PLAIN_LOG_ID: ((147, 12234, 156, 315973157959879000, 315973173459753000),
                   (20690723.52822683, 29238150.696456604), (18001.87535885176, -9623.709549369793),
                   (14379.18789857515, 12714.499805858768)),
}


def test_sample_scenario_reads_as_the_original():
    s = load_scenario(SAMPLE_SCENARIO_DIR, None, None)
    lanes = np.concatenate([np.concatenate([l.centerline, l.left_boundary, l.right_boundary])
                            for l in s.map.lanes.values()])
    got = {"positions": s.positions[s.valid], "headings": s.headings[s.valid], "velocities": s.velocities[s.valid],
           "timestamps": s.timestamps, "lanes": lanes, "drivable_areas": np.concatenate(s.map.drivable_areas)}
    for name, expected in SCENARIO_FINGERPRINTS.items():
        np.testing.assert_allclose(_fingerprint(got[name]), expected, rtol=1e-12, atol=0, err_msg=name)


@pytest.mark.parametrize("log_id", [EGO_LOG_ID, PLAIN_LOG_ID])
def test_trimmed_sensor_logs_read_as_the_originals(log_id):
    log = read_log_tracks(SENSOR_LOGS_DIR / log_id)
    counts, *floats = LOG_FINGERPRINTS[log_id]
    valid, sweeps = log["valid"], log["sweep_times"]
    assert (len(log["track_ids"]), valid.sum(), len(sweeps), sweeps[0], sweeps[-1]) == counts
    for name, expected in zip(("positions", "headings", "velocities"), floats):
        np.testing.assert_allclose(_fingerprint(log[name][valid]), expected, rtol=1e-12, atol=0, err_msg=name)


@pytest.mark.parametrize("log_id", [EGO_LOG_ID, PLAIN_LOG_ID])
def test_trimmed_files_hold_only_what_the_reader_reads(log_id):
    folder = SENSOR_LOGS_DIR / log_id
    annotations = feather.read_table(next(folder.glob("annotations*.feather")))
    assert annotations.column_names == list(ANNOTATION_COLUMNS)
    assert annotations.schema.field("timestamp_ns").type == pa.int64() and annotations.schema.metadata is None
    pose = feather.read_table(folder / "city_SE3_egovehicle.feather")
    sweeps = np.unique(annotations.column("timestamp_ns").to_numpy())
    assert pose.num_rows == 2 * len(sweeps) == 312                 # every sweep is a pose time, plus the next pose
    assert np.array_equal(used_pose_rows(pose.column("timestamp_ns").to_numpy(), sweeps), np.arange(312))


def test_trimming_the_committed_copy_again_changes_nothing(tmp_path):
    written = write_av2_toy_data(SAMPLE_SCENARIO_DIR, SENSOR_LOGS_DIR, tmp_path)
    committed = sorted(p.relative_to(AV2_TOY_DIR) for p in AV2_TOY_DIR.rglob("*") if p.is_file()
                       and p.name not in ("LICENSE", "README.md"))
    assert sorted(p.relative_to(tmp_path) for p in written) == committed and len(committed) == 8
    for rel in committed:      # feather: the same table (its bytes may move with the pyarrow / lz4 version)
        new, old = tmp_path / rel, AV2_TOY_DIR / rel
        if rel.suffix == ".feather":
            assert feather.read_table(new).equals(feather.read_table(old), check_metadata=True), rel
        else:
            assert filecmp.cmp(new, old, shallow=False), rel
    assert sum((AV2_TOY_DIR / rel).stat().st_size for rel in committed) < 2 * 1024 ** 2


def test_used_pose_rows_by_hand_and_interpolation_unchanged():
    pose_times = np.array([0, 10, 20, 30, 40, 50], dtype=np.int64)
    assert used_pose_rows(pose_times, [10, 25, 50]).tolist() == [1, 2, 3, 4, 5]    # 50 = last pose: bracket 4, 5
    assert used_pose_rows(pose_times[:1], [0]).tolist() == [0]
    rng = np.random.default_rng(0)
    pose_times = np.sort(rng.choice(10_000, 60, replace=False)).astype(np.int64)
    q = rng.normal(size=(60, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    t = rng.normal(size=(60, 3))
    sweeps = np.sort(rng.integers(pose_times[0], pose_times[-1] + 1, 7))
    keep = used_pose_rows(pose_times, sweeps)
    assert len(keep) <= 14
    for full, kept in zip(interpolate_poses(pose_times, q, t, sweeps),
                          interpolate_poses(pose_times[keep], q[keep], t[keep], sweeps)):
        assert np.array_equal(full, kept)


def test_trim_names_a_folder_that_is_not_a_log(tmp_path):
    with pytest.raises(ValueError, match="not a sensor log"):
        trim_sensor_log(tmp_path, tmp_path / "out")
    with pytest.raises(ValueError, match="no sensor log"):
        write_av2_toy_data(SAMPLE_SCENARIO_DIR, tmp_path, tmp_path / "out")


def test_licence_and_readme_name_the_data_and_every_file():
    licence = (AV2_TOY_DIR / "LICENSE").read_text()
    for phrase in ("Argo AI", "CC BY-NC-SA 4.0", "https://creativecommons.org/licenses/by-nc-sa/4.0/", "modif"):
        assert phrase in licence, phrase
    readme = (AV2_TOY_DIR / "README.md").read_text()
    for path in AV2_TOY_DIR.rglob("*"):
        if path.is_file() and path.name not in ("LICENSE", "README.md"):
            assert path.name in readme, path.name
