"""Scenario data model: validation, barricades, time slicing and the pickle-free .npz round trip."""
import zipfile
from dataclasses import replace

import numpy as np
import pytest

from goirl_ref.scene.barricade import block
from goirl_ref.scene.npz import load_scenario_npz, save_scenario_npz
from goirl_ref.scene.scenario import MapData, slice_time, validate_scenario

from helpers import assert_scenarios_equal, make_scenario


# --------------------------------------------------------------------------------------------- validate

def test_toy_scenario_is_valid():
    s = make_scenario()
    assert validate_scenario(s) is s
    assert (s.n_agents, s.n_steps, s.n_future) == (4, 8, 5)


def _lane_with(**changes):
    s = make_scenario()
    s.map.lanes[8] = replace(s.map.lanes[8], **changes)
    return s


BAD_FIELDS = {
    "positions": lambda s: replace(s, positions=s.positions.astype(np.float32)),
    "valid": lambda s: replace(s, valid=s.valid[:, :-1]),
    "headings": lambda s: replace(s, headings=s.headings[:, :, None]),
    "velocities": lambda s: replace(s, velocities=np.where(s.valid[..., None], np.nan, 0.0)),
    "timestamps": lambda s: replace(s, timestamps=s.timestamps[::-1].copy()),
    "track_ids": lambda s: replace(s, track_ids=["a", "a", "b", "AV"]),
    "object_types": lambda s: replace(s, object_types=["vehicle"]),
    "track_categories": lambda s: replace(s, track_categories=np.array([3, 2, 2, 7])),
    "focal_index": lambda s: replace(s, focal_index=4),
    "av_index": lambda s: replace(s, av_index=-1),
    "n_observed": lambda s: replace(s, n_observed=9),
    "centerline": lambda s: _lane_with(centerline=np.array([[0.0, np.inf], [1.0, 0.0]])),
    "successors": lambda s: _lane_with(successors=[1.5]),
    "left_neighbor": lambda s: _lane_with(left_neighbor=-1),
    "map.drivable_areas[0]": lambda s: replace(s, map=MapData(s.map.lanes, [np.zeros((2, 2))])),
    "blocked_regions[0]": lambda s: replace(s, blocked_regions=[np.ones((4, 3))]),
}


@pytest.mark.parametrize("field", list(BAD_FIELDS))
def test_validate_names_the_bad_field(field):
    with pytest.raises(ValueError, match=f"'{field.replace('[', '.').replace(']', '.')}'"):
        validate_scenario(BAD_FIELDS[field](make_scenario()))


def test_validate_nan_position_where_valid_but_not_where_invalid():
    s = make_scenario()
    s.positions[1, 0] = np.nan                     # invalid cell: meaningless, allowed
    validate_scenario(s)
    s.positions[0, 4] = np.nan
    with pytest.raises(ValueError, match=r"'positions'.*agent 0, step 4"):
        validate_scenario(s)


def test_validate_focal_must_be_valid_at_present():
    s = make_scenario()
    with pytest.raises(ValueError, match="'focal_index'.*not valid at the present step 1"):
        validate_scenario(replace(s, focal_index=1, n_observed=2))


# ------------------------------------------------------------------------------------------------ block

def test_block_appends_a_copy_and_leaves_the_original():
    s = make_scenario()
    square = [[0, 0], [2, 0], [2, 2], [0, 2]]
    b = block(s, square)
    assert len(s.blocked_regions) == 1 and len(b.blocked_regions) == 2
    assert b.blocked_regions[-1].dtype == np.float64 and np.array_equal(b.blocked_regions[-1], square)
    assert b.positions is s.positions
    validate_scenario(b)


@pytest.mark.parametrize("polygon, message", [
    ([[0, 0], [1, 0]], "at least 3 points"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], r"shape \(P, 2\)"),
    ([[0, 0], [1, np.nan], [0, 1]], "NaN or inf"),
    ([[0, 0], [1, 1], [2, 2]], "zero area"),
    ([["a", 0], [1, 0], [0, 1]], "array of numbers"),
])
def test_block_rejects_bad_polygons(polygon, message):
    with pytest.raises(ValueError, match=message):
        block(make_scenario(), polygon)


# ------------------------------------------------------------------------------------------- slice_time

def test_slice_time_keeps_the_present_step():
    s = make_scenario()
    c = slice_time(s, 2, 3)
    assert (c.n_observed, c.n_future, c.n_agents) == (2, 3, 4)
    assert np.array_equal(c.positions, s.positions[:, 1:6]) and np.array_equal(c.timestamps, s.timestamps[1:6])
    assert np.array_equal(c.positions[:, c.n_observed - 1], s.positions[:, s.n_observed - 1])
    assert c.positions.base is None and slice_time(s) is not s and np.array_equal(slice_time(s).valid, s.valid)


def test_slice_time_drop_empty_renumbers_indices():
    s = make_scenario()
    s.valid[0, :] = False
    s.valid[0, 2] = True                          # focal only at the present
    s.valid[1, 2:5] = False                       # agent 1 now only valid at steps 5..7
    s = replace(s, focal_index=0)
    c = slice_time(s, 1, 2, drop_empty=True)      # window = steps 2..4
    assert c.track_ids == ["track-0", "track-2", "AV"] and (c.focal_index, c.av_index) == (0, 2)
    assert slice_time(s, 1, 2).n_agents == 4
    validate_scenario(c)


@pytest.mark.parametrize("n_observed, n_future, name", [(4, 1, "n_observed"), (0, 1, "n_observed"),
                                                         (1, 6, "n_future"), (1, -1, "n_future")])
def test_slice_time_rejects_windows_outside_the_scenario(n_observed, n_future, name):
    with pytest.raises(ValueError, match=name):
        slice_time(make_scenario(), n_observed, n_future)


# ------------------------------------------------------------------------------------------------- npz

def test_npz_round_trip_is_exact(tmp_path):
    s = block(make_scenario(), [[1, 1], [3, 1], [2, 4]])
    path = save_scenario_npz(s, tmp_path / "scene.data")
    assert path == tmp_path / "scene.data" and path.is_file()
    with np.load(path, allow_pickle=False) as data:
        assert all(data[k].dtype != object for k in data.files)
        assert data["av_index"] == 3 and data["lane_left_neighbor"].tolist() == [-1, 9, -1]
    assert_scenarios_equal(s, load_scenario_npz(path), exact=True)


def test_npz_round_trip_without_av_lanes_or_regions(tmp_path):
    s = replace(make_scenario(), av_index=None, blocked_regions=[], map=MapData({}, []))
    back = load_scenario_npz(save_scenario_npz(s, tmp_path / "s.npz"))
    assert back.av_index is None and back.map.lanes == {} and back.blocked_regions == []
    assert_scenarios_equal(s, back, exact=True)


def _rewrite(path, out, drop=(), **replace_fields):
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if k not in drop}
    arrays.update(replace_fields)
    np.savez(out, **arrays)
    return out


def test_npz_malformed_files_name_file_and_field(tmp_path):
    good = save_scenario_npz(make_scenario(), tmp_path / "good.npz")
    cases = {
        "file not found": tmp_path / "missing.npz",
        "not a readable .npz": tmp_path / "text.npz",
        "single .npy array": tmp_path / "array.npz",
        "missing field 'positions'": _rewrite(good, tmp_path / "a.npz", drop=("positions",)),
        "field 'valid' must be a 2-d bool": _rewrite(good, tmp_path / "b.npz", valid=np.zeros((4, 8), int)),
        "field 'lane_centerline_offsets'": _rewrite(good, tmp_path / "c.npz",
                                                    lane_centerline_offsets=np.array([0, 3, 2, 8])),
        "field 'focal_index'": _rewrite(good, tmp_path / "d.npz", focal_index=np.array(9)),
        "field 'format'": _rewrite(good, tmp_path / "e.npz", format=np.array("something else")),
    }
    (tmp_path / "text.npz").write_text("this is not an archive")
    np.save(open(tmp_path / "array.npz", "wb"), np.zeros(3))
    for message, path in cases.items():
        with pytest.raises(ValueError, match=message) as info:
            load_scenario_npz(path)
        assert path.name in str(info.value)


def test_npz_truncated_or_corrupt_archive(tmp_path):
    good = save_scenario_npz(make_scenario(), tmp_path / "good.npz")
    raw = good.read_bytes()
    (tmp_path / "truncated.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="truncated.npz: not a readable .npz"):
        load_scenario_npz(tmp_path / "truncated.npz")
    with zipfile.ZipFile(good) as archive:                      # flip bytes inside one member's data
        info = archive.getinfo("positions.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 20
    corrupt = bytearray(raw)
    corrupt[start:start + 8] = bytes(b ^ 0xFF for b in corrupt[start:start + 8])
    (tmp_path / "corrupt.npz").write_bytes(bytes(corrupt))
    with pytest.raises(ValueError, match="corrupt.npz: field 'positions' cannot be read"):
        load_scenario_npz(tmp_path / "corrupt.npz")
