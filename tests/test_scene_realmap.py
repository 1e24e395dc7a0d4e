"""The ``real_map`` layout (``scene/synthetic/real_maps.py``): traffic on crops of the vendored Argoverse 2
maps gives valid scenes on the drivable area and the lane graph, dead-end lanes stop vehicles, the share
mixes real maps into the layout mix (0 changes nothing), ``generate --real-maps`` records them, and bad
input is a one-line ValueError."""
import json

import numpy as np
import pytest
from matplotlib.path import Path as PolygonPath

from goirl_ref.__main__ import main
from goirl_ref.scene.av2 import load_map
from goirl_ref.scene.av2_toy_data import AV2_TOY_DIR, EGO_LOG_ID, SAMPLE_SCENARIO_DIR
from goirl_ref.scene.preprocess import preprocess
from goirl_ref.scene.provenance import content_fingerprint
from goirl_ref.scene.scenario import FOCAL_TRACK, validate_scenario
from goirl_ref.scene.synthetic import build_lane_graph, make_scenarios, simulate_traffic
from goirl_ref.scene.synthetic.dataset import generate_dataset, load_generated_split
from goirl_ref.scene.synthetic.real_maps import (CROP_HALF, crop_map, find_map_files, load_real_maps, make_real_map,
                                                 real_lane_graph)

MAP_FILES = find_map_files(AV2_TOY_DIR)                       # the sample scenario's map and two sensor logs
EGO_MAP = next(f for f in MAP_FILES if EGO_LOG_ID in f.name)  # the one with dead-end lanes
ON_AREA_TOLERANCE = 0.3   # m: AR(1) tracking noise (std 0.05 m) and lane ends lying on the area's edge


def _distance_to_area(points, polygons):
    """(M,) distance of each point to the union of the polygons (0 inside)."""
    inside = np.zeros(len(points), dtype=bool)
    dist = np.full(len(points), np.inf)
    for poly in polygons:
        inside |= PolygonPath(poly).contains_points(points)
        a, ab = poly, np.roll(poly, -1, axis=0) - poly                                   # edges a -> a + ab
        t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab ** 2).sum(-1), 1e-12), 0, 1)
        nearest = a[None] + t[..., None] * ab[None]                                      # M, E, 2
        dist = np.minimum(dist, np.hypot(*(points[:, None] - nearest).transpose(2, 0, 1)).min(axis=1))
    return np.where(inside, 0.0, dist)


def _distance_to_lanes(points, graph):
    return np.hypot(*(points[:, None] - graph.points[None]).transpose(2, 0, 1)).min(axis=1)


@pytest.fixture(scope="module")
def real_maps():
    return {f.name: load_real_maps(f) for f in MAP_FILES}


@pytest.mark.parametrize("name", [f.name for f in MAP_FILES])
def test_scenes_on_a_real_map_lie_on_its_drivable_area_and_lanes(real_maps, name):
    maps = real_maps[name]
    scenes = make_scenarios(np.random.default_rng(3), 6, layout="real_map", real_maps=maps, runs_per_batch=3)
    assert len(scenes) == 6
    for s in scenes:
        validate_scenario(s)
        assert s.city == "synthetic:real_map" and s.scenario_id.startswith("syn-real_map-")
        assert s.valid[s.focal_index].all() and s.track_categories[s.focal_index] == FOCAL_TRACK
        assert s.n_agents >= 2
        # every recorded vehicle position on the map's own drivable area (the file's polygons)
        off = _distance_to_area(s.positions[s.valid], maps[0].drivable_areas)
        assert off.max() < ON_AREA_TOLERANCE, (s.scenario_id, off.max())
        # the focal future follows the lane graph: centred on lanes, at most half a lane off mid lane-change
        near = _distance_to_lanes(s.positions[s.focal_index, s.n_observed:], real_lane_graph(s.map))
        assert np.median(near) < 0.4 and near.max() < 2.0, (s.scenario_id, np.median(near), near.max())
        travelled = np.hypot(*(s.positions[s.focal_index, -1] - s.positions[s.focal_index, s.n_observed - 1]))
        assert travelled > 5.0                         # a moving focal (min_focal_speed 2 m/s over 3 s)


def test_real_map_scenes_preprocess(real_maps):
    maps = real_maps[EGO_MAP.name]
    for s in make_scenarios(np.random.default_rng(5), 3, layout="real_map", real_maps=maps, runs_per_batch=1):
        inputs = preprocess(s)
        assert np.allclose(inputs.agent_positions[0], 0.0) and len(inputs.lane_ids) > 0
        assert inputs.focal_future_valid.all() and inputs.demo_length >= 2
        assert np.isfinite(inputs.lane_nodes).all() and len(inputs.da_nodes) > 0


def test_crop_keeps_the_lanes_in_the_square_whole_and_their_drivable_areas(real_maps):
    full = real_maps[EGO_MAP.name][0]
    centre = np.asarray(next(iter(full.lanes.values())).centerline[0])
    crop = crop_map(full, centre, 40.0)
    inside = {k for k, l in full.lanes.items() if (np.abs(l.centerline - centre).max(axis=1) <= 40.0).any()}
    assert set(crop.lanes) == inside and 0 < len(inside) < len(full.lanes)
    assert all(crop.lanes[k] is full.lanes[k] for k in inside)                      # whole, links untouched
    assert 0 < len(crop.drivable_areas) <= len(full.drivable_areas)
    points = np.concatenate([l.centerline for l in crop.lanes.values()])
    assert _distance_to_area(points, crop.drivable_areas).max() < 0.05
    # a random crop is centred on a drivable lane and about the size of a synthetic layout
    crop = make_real_map(np.random.default_rng(0), [full])
    points = np.concatenate([l.centerline for l in crop.lanes.values()])
    assert np.ptp(points, axis=0).max() > CROP_HALF and any(l.lane_type == "VEHICLE" for l in crop.lanes.values())


def test_vehicles_stop_at_dead_ends_and_leave_at_open_lane_ends(real_maps):
    full = real_maps[EGO_MAP.name][0]
    graph = real_lane_graph(full)
    raw = json.loads(EGO_MAP.read_text())["lane_segments"].values()
    ends = {l["id"] for l in raw if l["lane_type"] in ("VEHICLE", "BUS") and l["successors"] == []}
    assert set(graph.ids[graph.dead_end]) == ends and len(ends) == 5
    assert not build_lane_graph(full).dead_end.any()             # the synthetic convention: none
    runs = {stop: simulate_traffic(full, np.random.default_rng(0), 300, graph=build_lane_graph(
        full, stop_at_dead_ends=stop)) for stop in (True, False)}
    for stop, r in runs.items():
        n_steps = r.active.shape[1]
        last = n_steps - 1 - np.argmax(r.active[:, ::-1], axis=1)
        lane, s_lane = r.lane[np.arange(len(last)), last], r.s_lane[np.arange(len(last)), last]
        left = last < n_steps - 1
        at_dead_end = graph.dead_end[lane]
        if stop:     # nobody leaves from a dead end; those on one stay behind its end
            assert at_dead_end.sum() >= 5 and not (left & at_dead_end).any()
            assert np.all(s_lane[at_dead_end] + 0.5 * r.length[at_dead_end] <= graph.length[lane[at_dead_end]] - 1.0)
        else:        # the same lanes as open ends: vehicles vanish there
            assert (left & at_dead_end).sum() >= 5
        # vehicles that left did so at the end of a lane without successor in the graph
        open_end = (graph.successors[lane] < 0).all(axis=1)
        assert left.sum() >= 20 and np.all(open_end[left])
        assert np.all(graph.length[lane[left]] - s_lane[left] < 2.0)


def test_share_zero_changes_nothing_and_a_share_mixes_real_maps(real_maps):
    maps = [m for name in sorted(real_maps) for m in real_maps[name]]
    plain = make_scenarios(np.random.default_rng(7), 6, runs_per_batch=3)
    zero = make_scenarios(np.random.default_rng(7), 6, runs_per_batch=3, real_maps=maps, real_map_share=0.0)
    assert content_fingerprint(zero) == content_fingerprint(plain)
    assert [s.scenario_id for s in zero] == [s.scenario_id for s in plain]
    mixed = make_scenarios(np.random.default_rng(7), 12, runs_per_batch=4, real_maps=maps, real_map_share=0.5)
    cities = {s.city for s in mixed}
    assert "synthetic:real_map" in cities and len(cities) >= 2
    everything = make_scenarios(np.random.default_rng(7), 4, runs_per_batch=2, real_maps=maps, real_map_share=1.0)
    assert {s.city for s in everything} == {"synthetic:real_map"}


def test_generate_records_the_real_maps_in_the_manifest(tmp_path, capsys):
    manifest = generate_dataset(tmp_path / "mixed", 4, 0, 0, progress=False, chunk_size=4, report=False,
                                real_maps=SAMPLE_SCENARIO_DIR, real_map_share=1.0)
    record = manifest["settings"]["real_maps"]
    assert record["share"] == 1.0 and record["crop_half"] == CROP_HALF
    assert [f["file"] for f in record["files"]] == [MAP_FILES[0].name] and len(record["files"][0]["sha256"]) == 16
    scenes = list(load_generated_split(tmp_path / "mixed" / "train"))
    assert len(scenes) == 4 and {s.city for s in scenes} == {"synthetic:real_map"}
    plain = generate_dataset(tmp_path / "plain", 2, 0, 0, progress=False, chunk_size=2, report=False,
                             real_maps=SAMPLE_SCENARIO_DIR, real_map_share=0.0)
    assert "real_maps" not in plain["settings"]
    # the command line: a share without maps is one line on stderr, status 2
    assert main(["generate", "--out", str(tmp_path / "cli"), "--real-map-share", "0.5"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "real_map_share > 0 needs real_maps" in err


def test_bad_real_map_input_is_a_one_line_value_error(tmp_path, real_maps):
    def raises(match, call, *args, **kw):
        with pytest.raises(ValueError, match=match) as err:
            call(*args, **kw)
        assert "\n" not in str(err.value)

    raises("neither a map archive file nor a folder", load_real_maps, tmp_path / "missing.json")
    raises("no log_map_archive_", load_real_maps, tmp_path)
    no_lanes = tmp_path / "log_map_archive_empty.json"
    no_lanes.write_text(json.dumps(dict(lane_segments={}, drivable_areas={}, pedestrian_crossings={})))
    raises("'lane_segments' is empty", load_real_maps, no_lanes)
    raw = json.loads(MAP_FILES[0].read_text())
    bikes = {k: {**v, "lane_type": "BIKE"} for k, v in raw["lane_segments"].items()}
    only_bikes = tmp_path / "bikes" / "log_map_archive_bikes.json"
    only_bikes.parent.mkdir()
    only_bikes.write_text(json.dumps({**raw, "lane_segments": bikes}))
    raises("has no drivable lane", load_real_maps, only_bikes.parent)
    maps = real_maps[MAP_FILES[0].name]
    raises("needs real_maps", make_scenarios, np.random.default_rng(0), 1, real_map_share=0.5)
    raises("needs real_maps", make_scenarios, np.random.default_rng(0), 1, layout="real_map")
    raises(r"real_map_share must be in \[0, 1\]", make_scenarios, np.random.default_rng(0), 1, real_maps=maps,
           real_map_share=1.5)
    raises("no lane within", crop_map, maps[0], (0.0, 0.0))
    raises(r"real_map_share must be in \[0, 1\]", generate_dataset, tmp_path / "d", 1, 0, 0, real_maps=no_lanes,
           real_map_share=-0.1)
    assert load_map(MAP_FILES[0]).lanes                       # the vendored file itself reads
