"""The committed pre-trained checkpoint (``goirl_ref.checkpoint``): it loads as the run's float64 model,
reproduces the toy-split metrics its meta.json records, and a missing, corrupt or mismatched file is a
one-line ValueError naming the file."""
import json
import shutil

import numpy as np
import pytest

from goirl_ref import nn
from goirl_ref.checkpoint import CHECKPOINT_DIR, FILES, _sha256, load_pretrained, toy_metrics, toy_split
from goirl_ref.model import GoIRLConfig

META = json.loads((CHECKPOINT_DIR / "meta.json").read_text())


@pytest.fixture(scope="module")
def pretrained():
    return load_pretrained()


def test_the_checkpoint_is_the_runs_float64_model(pretrained):
    config, params1, params2 = pretrained
    assert config == GoIRLConfig.named("small_da2")
    assert (config.stage1.dtype, config.stage2.dtype) == ("float64", "float64") and META["dtype"] == "float64"
    assert (len(params1), len(params2)) == (238, 95)
    assert sum(v.size for v in params1.values()) == 119106 and sum(v.size for v in params2.values()) == 53943
    assert {v.dtype for v in (*params1.values(), *params2.values())} == {np.dtype(np.float64)}
    assert META["data"]["seed"] == 0 and META["data"]["counts"] == {"train": 2000, "val": 300, "test": 300}
    assert META["kept"]["stage1"]["step"] == 1050 and META["kept"]["stage2_full"]["step"] == 900
    test = META["test_metrics_k6"]                  # the run's results.md row, to its 3 decimals
    assert (round(test["min_fde"], 3), round(test["miss"], 3), round(test["brier_min_fde"], 3)) == (1.808, 0.303, 2.336)


def test_toy_split_metrics_reproduce_the_recorded_ones(pretrained):
    config, params1, params2 = pretrained
    scenes, names = toy_split(config)
    assert names == META["toy_split"]["scenes"] and len(names) == 13
    got = toy_metrics(config, params1, params2, scenes, seed=META["toy_split"]["plan_seed"])
    for key in ("min_fde6", "mr6", "brier_min_fde6"):
        np.testing.assert_allclose(got[key], META["toy_split"][key], rtol=1e-9, atol=0, err_msg=key)
    assert 0.5 < got["min_fde6"] < 3.0 and got["brier_min_fde6"] > got["min_fde6"]   # a trained model's range


def _copy(tmp_path):
    folder = tmp_path / "checkpoint"
    shutil.copytree(CHECKPOINT_DIR, folder)
    return folder


def _rehash(folder):
    """meta.json's sha256 updated to the files as they are (to reach the checks after the hash)."""
    meta = json.loads((folder / "meta.json").read_text())
    meta["sha256"] = {name: _sha256(folder / name) for name in FILES}
    (folder / "meta.json").write_text(json.dumps(meta))


def _one_line_error(folder, match):
    with pytest.raises(ValueError, match=match) as info:
        load_pretrained(folder)
    assert "\n" not in str(info.value)


def test_a_missing_file_is_named(tmp_path):
    folder = _copy(tmp_path)
    (folder / "stage2_full" / "best.npz").unlink()
    _one_line_error(folder, r"stage2_full/best.npz is missing")
    _one_line_error(tmp_path / "nowhere", r"nowhere/meta.json is missing")


def test_a_changed_byte_fails_the_hash(tmp_path):
    folder = _copy(tmp_path)
    path = folder / "stage1" / "best.npz"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    _one_line_error(folder, r"stage1/best.npz does not match its sha256 in meta.json")
    (folder / "meta.json").write_text("{not json")
    _one_line_error(folder, r"meta.json is not a checkpoint meta.json")


def test_a_truncated_archive_with_a_matching_hash_is_unreadable(tmp_path):
    folder = _copy(tmp_path)
    path = folder / "stage2_full" / "best.npz"
    path.write_bytes(path.read_bytes()[:1000])
    _rehash(folder)
    _one_line_error(folder, r"stage2_full/best.npz is not a readable .npz archive")


@pytest.mark.parametrize("change, match", [
    (lambda p: p.pop("reward.head.weight"), r"does not hold the parameters of its config.json \(missing \['reward.head"),
    (lambda p: p.update({"extra": np.zeros(2)}), r"unexpected \['extra'\]"),
    (lambda p: p.update({"reward.head.weight": p["reward.head.weight"][:1, :1]}), r"the config needs float64"),
    (lambda p: p.update({"reward.head.weight": p["reward.head.weight"].astype(np.float32)}),
     r"is float32 .* the config needs float64"),
    (lambda p: p["reward.head.weight"].flat.__setitem__(0, np.nan), r"reward.head.weight holds NaN or inf"),
])
def test_parameters_that_do_not_fit_the_config_are_refused(tmp_path, change, match):
    folder = _copy(tmp_path)
    path = folder / "stage1" / "best.npz"
    params = nn.load_npz(path)
    change(params)
    nn.save_npz(path, params)
    _rehash(folder)
    _one_line_error(folder, match)


def test_a_config_with_another_width_does_not_load_the_parameters(tmp_path):
    folder = _copy(tmp_path)
    raw = json.loads((folder / "config.json").read_text())
    raw["stage1"]["feature"] = 16
    (folder / "config.json").write_text(json.dumps(raw))
    _rehash(folder)
    _one_line_error(folder, r"stage1/best.npz: .* is float64 \(.*\), the config needs float64")
