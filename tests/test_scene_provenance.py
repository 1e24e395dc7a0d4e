"""Dataset provenance: code and content fingerprints in the manifest, stale data refused by every command."""
import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from types import ModuleType

import pytest

try:                                                   # numpy >= 2
    from numpy._core import _multiarray_umath
except ImportError:                                    # pragma: no cover - numpy 1.x
    from numpy.core import _multiarray_umath

from goirl_ref.__main__ import main
from goirl_ref.scene import provenance
from goirl_ref.scene.synthetic.dataset import generate_dataset, load_generated_split as load_split
from goirl_ref.scene.synthetic import make_scenarios

REPO = Path(__file__).resolve().parents[1]
SMALL = dict(n_train=12, n_val=0, n_test=0, seed=11, chunk_size=12, progress=False, report=False)
CHILD = """
import json, sys
try:
    from numpy._core._multiarray_umath import __cpu_features__
except ImportError:
    from numpy.core._multiarray_umath import __cpu_features__
from goirl_ref.scene.synthetic.dataset import generate_dataset
manifest = generate_dataset(sys.argv[1], **json.loads(sys.argv[2]))
print(json.dumps(dict(fingerprints=manifest["content_fingerprints"], code=manifest["code_fingerprint"],
                      feature_on=__cpu_features__[sys.argv[3]])))
"""


@pytest.fixture(scope="module")
def small_split(tmp_path_factory):
    out = tmp_path_factory.mktemp("small")
    return out, generate_dataset(out, **SMALL)


def _tiny(out, **kw):
    return generate_dataset(out, **{**SMALL, "n_train": 4, "chunk_size": 4, **kw})


def _highest_dispatched_group():
    """The highest x86 feature group numpy dispatches to on this CPU (what NPY_DISABLE_CPU_FEATURES may
    switch off), or None."""
    features = _multiarray_umath.__cpu_features__
    for group in ("X86_V4", "X86_V3"):
        if features.get(group) and group in _multiarray_umath.__cpu_dispatch__:
            return group
    return None


def test_fingerprint_is_the_same_with_the_widest_simd_paths_disabled(small_split, tmp_path):
    out, manifest = small_split
    group = _highest_dispatched_group()
    if group is None:
        pytest.skip("numpy dispatches to no x86 feature group above its baseline on this machine")
    fingerprint = manifest["content_fingerprints"]["train"]
    assert fingerprint == provenance.content_fingerprint(load_split(out / "train"))   # the files, hashed again
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": group, "PYTHONPATH": path}     # for the child only
    res = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path / "again"), json.dumps(SMALL), group],
                         capture_output=True, text=True, env=env, cwd=REPO)
    assert res.returncode == 0, res.stderr
    child = json.loads(res.stdout.strip().splitlines()[-1])
    assert child["feature_on"] is False                     # the child really ran without those paths
    assert child["code"] == manifest["code_fingerprint"]
    assert child["fingerprints"] == {"train": fingerprint}


def test_fingerprint_sees_1e3_but_not_1e9_or_the_sign_of_zero(small_split):
    scene = next(load_split(small_split[0] / "train"))
    f = scene.focal_index

    def moved(dx, field="positions", value=12.25):
        array = getattr(scene, field).copy()
        array[f, 0, 0] = value + dx
        return provenance.content_fingerprint([replace(scene, **{field: array})])

    base = moved(0.0)
    assert moved(1e-9) == base and moved(-1e-9) == base
    assert moved(1e-3) != base and moved(1e-6) != base
    assert moved(0.0, value=-0.0) == moved(0.0, value=0.0)
    assert moved(1e-3, field="velocities") != moved(0.0, field="velocities")
    lane = next(iter(scene.map.lanes.values()))
    shifted = {**scene.map.lanes, lane.id: replace(lane, centerline=lane.centerline + 1e-3)}
    assert provenance.content_fingerprint([replace(scene, map=replace(scene.map, lanes=shifted))]) != moved(
        0.0, value=scene.positions[f, 0, 0])
    assert provenance.content_fingerprint([scene, scene]) != provenance.content_fingerprint([scene])


def test_code_fingerprint_covers_the_scene_making_modules_found_by_import(tmp_path):
    names = [m.__name__ for m in provenance.generator_modules()]
    for module in (generate_dataset, make_scenarios, load_split):
        assert module.__module__ in names
    assert any(n.endswith(".traffic") for n in names) and any(n.endswith(".recording") for n in names)
    assert any(n.endswith(".scenario") for n in names) and provenance.__name__ not in names
    unix, windows = tmp_path / "unix.py", tmp_path / "windows.py"
    unix.write_bytes(b"x = 1\ny = 2\n")
    windows.write_bytes(b"x = 1\r\ny = 2\r\n")

    def fingerprint(path):
        module = ModuleType("goirl_ref.fake")
        module.__file__ = str(path)
        return provenance.code_fingerprint([module])
    assert fingerprint(unix) == fingerprint(windows)
    unix.write_bytes(b"x = 1\ny = 3\n")
    assert fingerprint(unix) != fingerprint(windows)


def test_generate_refuses_other_settings_other_code_and_passes_with_allow_stale(tmp_path):
    manifest = _tiny(tmp_path)
    assert manifest["code_fingerprint"] == provenance.code_fingerprint() and "stale" not in manifest
    assert _tiny(tmp_path)["skipped"] == 4                                # same settings, same code: resumes
    with pytest.raises(provenance.StaleDataError, match=r"other settings \(seed: 11 there, 12 now\)"):
        _tiny(tmp_path, seed=12)
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "code_fingerprint": "0" * 16}))
    with pytest.raises(ValueError, match="other generator code .fingerprint 0{16} there.*--allow-stale"):
        _tiny(tmp_path)
    resumed = _tiny(tmp_path, allow_stale=True)
    assert resumed["stale"] and "0" * 16 in resumed["stale"][0]
    with pytest.raises(provenance.StaleDataError, match="resumed with --allow-stale"):
        _tiny(tmp_path)                                                   # the mark stays
    old = {k: v for k, v in json.loads(path.read_text()).items() if k not in ("code_fingerprint", "stale")}
    path.write_text(json.dumps(old))                                      # a manifest of an older goirl-ref
    with pytest.raises(provenance.StaleDataError, match="not recorded"):
        _tiny(tmp_path)


def test_commands_refuse_a_stale_folder_with_a_clear_message(tmp_path, capsys):
    data = tmp_path / "data"
    _tiny(data)
    assert provenance.check_data(data) == []                              # made by this code: passes
    path = data / "manifest.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "code_fingerprint": "f" * 16}))
    for command in (["train", "--stage", "1"], ["run"], ["evaluate"], ["generate", "--n-train", "4"]):
        where = ["--out", str(data)] if command[0] == "generate" else ["--data", str(data), "--run", str(tmp_path / "r")]
        assert main([*command, *where]) == 2, command
        err = capsys.readouterr().err
        assert err.startswith(f"goirl_ref {command[0]}: error: ") and "f" * 16 in err and "--allow-stale" in err, command
        assert "Traceback" not in err
    assert not (tmp_path / "r").exists()                                  # refused before anything was written
    found = provenance.check_data(data, allow_stale=True)
    assert len(found) == 1 and "other generator code" in found[0]
    assert "warning:" in capsys.readouterr().err
    path.write_text(json.dumps({**json.loads(path.read_text()), "code_fingerprint": provenance.code_fingerprint(),
                                "complete": False}))
    with pytest.raises(provenance.StaleDataError, match="did not finish"):
        provenance.check_data(data)
    path.unlink()                                                         # no manifest (hand-made / real data)
    assert provenance.check_data(data) == []
    path.write_text("{not json")
    with pytest.raises(ValueError, match="manifest.json: not a readable dataset manifest"):
        provenance.check_data(data)
    assert provenance.check_data(data, av2_dir=tmp_path) == []           # real data (--av2-dir): not checked
