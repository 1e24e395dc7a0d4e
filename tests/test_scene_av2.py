"""Argoverse 2 reader / writer: the real sample scenario (toy_data/argoverse2), round trips of a
hand-built scene, and clear errors on malformed files."""
import json
from dataclasses import replace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from goirl_ref.scene.av2 import NUM_CENTERLINE_INTERP_PTS, load_map, load_scenario, save_map, save_scenario
from goirl_ref.scene.av2_toy_data import SAMPLE_SCENARIO_DIR, SAMPLE_SCENARIO_ID as SAMPLE_ID
from goirl_ref.scene.geometry import resample_polyline_by_count
from goirl_ref.scene.npz import load_scenario_npz, save_scenario_npz
from goirl_ref.scene.scenario import MapData, validate_scenario
from helpers import assert_scenarios_equal, make_scenario


@pytest.fixture
def sample():
    folder = SAMPLE_SCENARIO_DIR
    table = pq.read_table(folder / f"scenario_{SAMPLE_ID}.parquet").to_pydict()
    raw_map = json.loads((folder / f"log_map_archive_{SAMPLE_ID}.json").read_text())
    return folder, table, raw_map


# ------------------------------------------------------------------------------------------ real sample

def test_sample_full_horizon_matches_the_parquet(sample):
    folder, table, _ = sample
    s = load_scenario(folder, n_observed=50, n_future=60)
    first_seen = list(dict.fromkeys(table["track_id"]))
    assert (s.n_agents, s.n_steps, s.n_observed, s.n_future) == (58, 110, 50, 60) and len(first_seen) == 58
    assert s.track_ids == first_seen
    assert s.track_ids[s.focal_index] == table["focal_track_id"][0] == "138951" and s.focal_index == 1
    assert s.av_index is not None and s.track_ids[s.av_index] == "AV" and s.av_index == 57
    assert s.track_categories[s.focal_index] == 3 and s.track_categories[s.av_index] == 1
    assert s.object_types[s.focal_index] == "vehicle" and s.city == "austin" and s.scenario_id == SAMPLE_ID
    assert s.valid.sum() == len(table["track_id"]) == 2434
    assert s.valid[s.focal_index].all() and s.valid[s.av_index].all()
    agent = np.array([s.track_ids.index(t) for t in table["track_id"]])
    step = np.array(table["timestep"])
    assert np.array_equal(s.positions[agent, step], np.stack([table["position_x"], table["position_y"]], 1))
    assert np.array_equal(s.headings[agent, step], table["heading"])
    assert np.array_equal(s.velocities[agent, step, 1], table["velocity_y"])
    row = 1234                                                # one row, spelled out
    assert s.positions[s.track_ids.index(table["track_id"][row]), table["timestep"][row], 0] == table["position_x"][row]
    assert np.allclose(np.diff(s.timestamps), 0.1, atol=1e-6)
    assert s.timestamps[0] == table["start_timestamp"][0] / 1e9
    validate_scenario(s)
    assert_scenarios_equal(s, load_scenario(folder, None, None), exact=True)


def test_sample_av1_window_is_steps_30_to_79(sample):
    folder, table, _ = sample
    full = load_scenario(folder, 50, 60)
    s = load_scenario(folder)                                  # default 20 / 30
    step = np.array(table["timestep"])
    in_window = list(dict.fromkeys(np.array(table["track_id"])[(step >= 30) & (step < 80)]))
    assert (s.n_steps, s.n_observed, s.n_agents) == (50, 20, len(in_window)) and len(in_window) == 41
    assert s.track_ids == in_window
    keep = [full.track_ids.index(t) for t in s.track_ids]
    assert np.array_equal(s.positions, full.positions[keep, 30:80]) and np.array_equal(s.valid, full.valid[keep, 30:80])
    assert np.array_equal(s.positions[s.focal_index, 19], full.positions[full.focal_index, 49])
    assert s.track_ids[s.av_index] == "AV" and np.array_equal(s.timestamps, full.timestamps[30:80])


def test_sample_map(sample):
    folder, _, raw = sample
    m = load_map(folder / f"log_map_archive_{SAMPLE_ID}.json")
    assert len(m.lanes) == len(raw["lane_segments"]) == 71 and len(m.drivable_areas) == 2
    assert all(isinstance(k, int) for k in m.lanes)
    for lane_id, lane in m.lanes.items():
        raw_lane = raw["lane_segments"][str(lane_id)]
        assert np.array_equal(lane.centerline, [[p["x"], p["y"]] for p in raw_lane["centerline"]])
        assert lane.left_boundary.shape == lane.right_boundary.shape == lane.centerline.shape
        raw_left = raw_lane["left_lane_boundary"]                # resampled, but the ends are kept
        assert np.allclose(lane.left_boundary[[0, -1]], [[p["x"], p["y"]] for p in (raw_left[0], raw_left[-1])])
        assert (lane.successors, lane.left_neighbor) == (raw_lane["successors"], raw_lane["left_neighbor_id"])
    dangling = sum(i not in m.lanes for lane in m.lanes.values() for i in lane.successors + lane.predecessors)
    assert dangling == 17
    raw_area = next(iter(raw["drivable_areas"].values()))["area_boundary"]
    assert np.array_equal(m.drivable_areas[0], [[p["x"], p["y"]] for p in raw_area])


def test_sample_round_trips_through_writer_and_npz(sample, tmp_path):
    folder, _, _ = sample
    s = load_scenario(folder, None, None)
    save_scenario(s, tmp_path / "av2")
    assert_scenarios_equal(s, load_scenario(tmp_path / "av2", None, None), exact=False)
    assert_scenarios_equal(s, load_scenario_npz(save_scenario_npz(s, tmp_path / "s.npz")), exact=True)


# ------------------------------------------------------------------------------------ hand-built scenes

def test_writer_reader_round_trip(tmp_path):
    s = make_scenario()
    parquet_path, json_path = save_scenario(s, tmp_path / "scene")
    assert parquet_path.name == "scenario_toy-scene-1.parquet" and json_path.name == "log_map_archive_toy-scene-1.json"
    table = pq.read_table(parquet_path)
    assert table.num_rows == s.valid.sum() and table.column("object_category").type == pa.int64()
    back = load_scenario(tmp_path / "scene", n_observed=3, n_future=5)
    assert_scenarios_equal(s, back, exact=False)
    assert back.map.lanes[8].successors == [999]                   # dangling id kept
    short = load_scenario(tmp_path / "scene", n_observed=2, n_future=1)
    assert short.track_ids == ["track-0", "track-1", "track-2", "AV"] and short.n_steps == 3
    assert np.array_equal(short.positions, s.positions[:, 1:4])


def test_writer_drops_agents_without_valid_steps(tmp_path):
    s = make_scenario()
    s.valid[2] = False
    save_scenario(s, tmp_path)
    back = load_scenario(tmp_path, None, None)
    assert back.track_ids == ["track-0", "track-1", "AV"] and back.av_index == 2


def test_centerline_derived_from_boundaries_when_absent(tmp_path):
    path = save_map(make_scenario().map, tmp_path / "map.json")
    raw = json.loads(path.read_text())
    for lane in raw["lane_segments"].values():
        del lane["centerline"]
    path.write_text(json.dumps(raw))
    lanes = load_map(path).lanes
    lane = lanes[9]
    assert lane.centerline.shape == lane.left_boundary.shape == (NUM_CENTERLINE_INTERP_PTS, 2)
    left = np.array([[19.0, 1.0], [24.0, 6.0], [26.0, 12.5]])
    right = np.array([[21.0, -1.0], [26.0, 4.0], [28.0, 11.5]])
    assert np.allclose(lane.centerline, 0.5 * (resample_polyline_by_count(left, 10)
                                               + resample_polyline_by_count(right, 10)), atol=1e-12)
    assert np.allclose(lanes[7].centerline[:, 0], np.linspace(0, 20, 10)) and np.allclose(lanes[7].centerline[:, 1], 0)


def test_resample_polyline_by_arc_length():
    line = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [4.0, 0.0]])
    assert np.allclose(resample_polyline_by_count(line, 5), [[0, 0], [1, 0], [2, 0], [3, 0], [4, 0]])
    corner = resample_polyline_by_count(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]]), 5)
    assert np.allclose(corner, [[0, 0], [1, 0], [2, 0], [2, 1], [2, 2]])
    assert np.array_equal(resample_polyline_by_count(np.array([[1.0, 2.0], [1.0, 2.0]]), 3), [[1, 2]] * 3)


@pytest.mark.parametrize("change, message", [
    (lambda s: replace(s, track_ids=["track-0", "track-1", "track-2", "ego"]), "'av_index'"),
    (lambda s: replace(s, timestamps=s.timestamps ** 2), "uniformly spaced"),
    (lambda s: replace(s, scenario_id="a/b"), "file name"),
    (lambda s: replace(s, map=MapData({}, [])), "without lanes"),
])
def test_writer_rejects_what_av2_cannot_hold(tmp_path, change, message):
    with pytest.raises(ValueError, match=message):
        save_scenario(change(make_scenario()), tmp_path)


# ------------------------------------------------------------------------------------- malformed files

def _edit_table(folder, edit):
    path = next(folder.glob("scenario_*.parquet"))
    pq.write_table(edit(pq.read_table(path)), path)


def _set(table, name, values):
    return table.set_column(table.column_names.index(name), name, values)


def _edit_map(folder, edit):
    path = next(folder.glob("log_map_archive_*.json"))
    raw = json.loads(path.read_text())
    edit(raw)
    path.write_text(json.dumps(raw))


def _first_lane(raw):
    return next(iter(raw["lane_segments"].values()))


PARQUET = "scenario_toy-scene-1.parquet"
MAP = "log_map_archive_toy-scene-1.json"
MALFORMED = {
    "missing column 'heading'": (PARQUET, lambda f: _edit_table(f, lambda t: t.drop_columns(["heading"]))),
    "column 'position_x' has type string": (PARQUET, lambda f: _edit_table(
        f, lambda t: _set(t, "position_x", t.column("position_x").cast(pa.string())))),
    "column 'timestep' has type double": (PARQUET, lambda f: _edit_table(
        f, lambda t: _set(t, "timestep", t.column("timestep").cast(pa.float64())))),
    r"column 'position_y' is NaN/inf on 1 rows \(first: track 'track-0', timestep 4\)": (PARQUET, lambda f: _edit_table(
        f, lambda t: _set(t, "position_y",
                          pa.array(np.where(np.arange(t.num_rows) == 4, np.nan, t.column("position_y")))))),
    "column 'velocity_x' has 1 null": (PARQUET, lambda f: _edit_table(
        f, lambda t: _set(t, "velocity_x", pa.array([None] + t.column("velocity_x").to_pylist()[1:], pa.float64())))),
    "'focal_track_id': track 'nobody' has no rows": (PARQUET, lambda f: _edit_table(
        f, lambda t: _set(t, "focal_track_id", pa.array(["nobody"] * t.num_rows)))),
    "two rows for one timestep": (PARQUET, lambda f: _edit_table(f, lambda t: pa.concat_tables([t, t.slice(3, 1)]))),
    "column 'observed' must be True exactly": (PARQUET, lambda f: _edit_table(
        f, lambda t: _set(t, "observed", pa.array(np.arange(t.num_rows) == 7)))),
    r"column 'timestep' must lie in \[0": (PARQUET, lambda f: _edit_table(
        f, lambda t: _set(t, "timestep", pa.array(np.array(t.column("timestep")) + 1)))),
    "column 'object_type' changes within a track": (PARQUET, lambda f: _edit_table(
        f, lambda t: _set(t, "object_type", pa.array(["bus"] + t.column("object_type").to_pylist()[1:])))),
    "column 'city' must hold one value": (PARQUET, lambda f: _edit_table(
        f, lambda t: _set(t, "city", pa.array(["x"] + t.column("city").to_pylist()[1:])))),
    "no rows": (PARQUET, lambda f: _edit_table(f, lambda t: t.slice(0, 0))),
    "not a readable parquet file": (PARQUET, lambda f: (f / PARQUET).write_text("observed,track_id\n1,2\n")),
    r"scene: expected one file scenario_\*.parquet, found no": (PARQUET, lambda f: (f / PARQUET).unlink()),
    "'lane_segments' is empty": (MAP, lambda f: _edit_map(f, lambda m: m.update(lane_segments={}))),
    "missing key 'drivable_areas'": (MAP, lambda f: _edit_map(f, lambda m: m.pop("drivable_areas"))),
    r"lane_segments\['7'\]: missing key 'successors'": (MAP, lambda f: _edit_map(
        f, lambda m: _first_lane(m).pop("successors"))),
    "'left_lane_boundary' must be a list": (MAP, lambda f: _edit_map(
        f, lambda m: _first_lane(m)["left_lane_boundary"][0].pop("y"))),
    "'is_intersection' must be true or false": (MAP, lambda f: _edit_map(
        f, lambda m: _first_lane(m).update(is_intersection="no"))),
    r"drivable_areas\['0'\]: missing key 'area_boundary'": (MAP, lambda f: _edit_map(
        f, lambda m: m["drivable_areas"]["0"].pop("area_boundary"))),
    "not a valid JSON": (MAP, lambda f: (f / MAP).write_text("{\"lane_segments\": ")),
    r"scene: expected one file log_map_archive_\*.json, found no": (MAP, lambda f: (f / MAP).unlink()),
}


@pytest.mark.parametrize("message", list(MALFORMED))
def test_malformed_input_names_file_and_field(tmp_path, message):
    file_name, corrupt = MALFORMED[message]
    folder = tmp_path / "scene"
    save_scenario(make_scenario(), folder)
    corrupt(folder)
    with pytest.raises(ValueError, match=message) as info:
        load_scenario(folder, 3, 5)
    assert file_name in str(info.value) or "found no" in str(info.value)   # a missing file names its pattern


def test_missing_folder_and_too_long_window(tmp_path):
    with pytest.raises(ValueError, match="scenario folder not found"):
        load_scenario(tmp_path / "nowhere")
    save_scenario(make_scenario(), tmp_path)
    with pytest.raises(ValueError, match=f"{PARQUET}: n_observed = 4 but the file has 3 observed steps"):
        load_scenario(tmp_path, 4, 5)
    with pytest.raises(ValueError, match=f"{PARQUET}: n_future = 30 but the file has 5 future steps"):
        load_scenario(tmp_path, 3, 30)
    with pytest.raises(ValueError, match="map file not found"):
        load_map(tmp_path / "missing.json")
