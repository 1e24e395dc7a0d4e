"""The committed toy scenes regenerate (to round-off: the last bits move with the CPU), they load, and
the barricade closes an unused exit."""
from pathlib import Path

import numpy as np
from matplotlib.path import Path as PolygonPath

from goirl_ref.scene.npz import load_scenario_npz
from goirl_ref.scene.synthetic import LAYOUTS
from goirl_ref.scene.synthetic.toy_data import main, write_toy_data

TOY = Path(__file__).resolve().parents[1] / "toy_data"


def test_regeneration_matches_the_committed_files(tmp_path):
    """Text files byte for byte; every array of every scene with the same key, dtype and shape, integers
    and strings equal, floats within 1e-9 (metres, radians, m/s): the generator's last bits differ
    between CPUs (seen: 6e-14 m between an Intel Xeon and an AMD EPYC), nothing else may."""
    written = write_toy_data(tmp_path)
    names = sorted(p.name for p in written)
    assert names == sorted(p.name for p in TOY.iterdir() if p.is_file())
    for name in names:
        new, old = tmp_path / name, TOY / name
        if new.suffix != ".npz":
            assert new.read_bytes() == old.read_bytes(), f"toy_data/{name} differs"
            continue
        with np.load(new) as a, np.load(old) as b:
            assert sorted(a.files) == sorted(b.files), name
            for key in a.files:
                x, y = a[key], b[key]
                assert (x.dtype, x.shape) == (y.dtype, y.shape), (name, key)
                if x.dtype.kind == "f":
                    np.testing.assert_allclose(x, y, rtol=0, atol=1e-9, err_msg=f"toy_data/{name}: {key}")
                else:
                    np.testing.assert_array_equal(x, y, err_msg=f"toy_data/{name}: {key}")
    assert sum((TOY / n).stat().st_size for n in names) < 2 * 1024 ** 2


def test_toy_scenes_load_and_cover_every_family():
    scenes = {p.stem: load_scenario_npz(p) for p in sorted(TOY.glob("*.npz"))}
    assert len(scenes) == 2 * len(LAYOUTS) + 1
    assert {s.city for s in scenes.values()} == {f"synthetic:{name}" for name in LAYOUTS}
    for name, s in scenes.items():
        assert s.n_observed == 20 and s.n_steps == 50 and s.valid[s.focal_index].all()
        assert len(s.blocked_regions) == (1 if name == "crossing_barricade" else 0)


def test_barricade_blocks_an_exit_lane_but_not_the_ground_truth():
    s = load_scenario_npz(TOY / "crossing_barricade.npz")
    barrier = PolygonPath(s.blocked_regions[0])
    lane_points = np.concatenate([l.centerline for l in s.map.lanes.values() if not l.is_intersection])
    assert barrier.contains_points(lane_points).sum() >= 2                # it sits across a lane
    assert not barrier.contains_points(s.positions[s.focal_index, s.n_observed:]).any()


def test_command_line_writes_into_the_given_folder(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "toy")]) == 0
    assert (tmp_path / "toy" / "README.md").exists()
    assert "python -m goirl_ref.scene.synthetic.toy_data" in (tmp_path / "toy" / "README.md").read_text()
    assert "wrote 15 files" in capsys.readouterr().out
