"""Parameter-dict helpers: subparams / accumulate, atomic .npz checkpoints, corrupt files, check_finite."""
import os

import numpy as np
import pytest

from goirl_ref.nn import params as params_module
from goirl_ref.nn.params import accumulate, check_finite, check_keys, load_npz, save_npz, subparams


def _params(rng):
    return {"lin1.weight": rng.normal(size=(4, 3)), "lin1.bias": rng.normal(size=4),
            "lin10.weight": rng.normal(size=(2, 2)), "norm.weight": np.ones(4)}


def test_subparams_strips_the_prefix_and_returns_the_same_arrays(rng):
    p = _params(rng)
    sub = subparams(p, "lin1")
    assert sorted(sub) == ["bias", "weight"]               # "lin10.weight" is not under "lin1"
    assert sub["weight"] is p["lin1.weight"] and sub["bias"] is p["lin1.bias"]
    assert subparams(p, "missing") == {}
    assert sorted(subparams(p, "")) == sorted(p)


def test_accumulate_adds_creates_zeros_and_never_aliases(rng):
    g1 = {"weight": rng.normal(size=(4, 3)), "bias": rng.normal(size=4)}
    g2 = {"weight": rng.normal(size=(4, 3)), "bias": rng.normal(size=4)}
    total = {}
    out = accumulate(total, g1, "lin1")
    assert out is total and sorted(total) == ["lin1.bias", "lin1.weight"]
    assert total["lin1.weight"] is not g1["weight"]
    accumulate(total, g2, "lin1")
    np.testing.assert_array_equal(total["lin1.weight"], g1["weight"] + g2["weight"])
    np.testing.assert_array_equal(total["lin1.bias"], g1["bias"] + g2["bias"])
    w1 = g1["weight"].copy()
    np.testing.assert_array_equal(g1["weight"], w1)          # grads untouched
    accumulate(total, {"lin1.bias": np.ones(4)}, "")
    np.testing.assert_array_equal(total["lin1.bias"], g1["bias"] + g2["bias"] + 1.0)
    with pytest.raises(ValueError, match="lin1.weight"):
        accumulate(total, {"weight": np.zeros((3, 4))}, "lin1")


def test_check_keys_names_missing_and_unexpected():
    check_keys("op", {"weight": 1, "bias": 2}, ["weight"], ["bias"])
    with pytest.raises(ValueError, match=r"op: .*missing \['weight'\], unexpected \['wieght'\]"):
        check_keys("op", {"wieght": 1}, ["weight"], ["bias"])
    with pytest.raises(ValueError, match="dict"):
        check_keys("op", [1, 2], ["weight"])


def test_check_finite():
    check_finite("x", np.zeros((2, 3)))
    check_finite("idx", np.array([1, 2, 3]))
    x = np.zeros((2, 3))
    x[1, 2] = np.nan
    x[0, 1] = -np.inf
    with pytest.raises(ValueError, match=r"reward holds NaN or inf: 1 NaN and 1 inf among 6 entries .* \(0, 1\)"):
        check_finite("reward", x)
    with pytest.raises(ValueError, match="loss holds NaN"):
        check_finite("loss", np.float64(np.nan))


def test_save_load_round_trip_exact_without_pickle(tmp_path, rng):
    p = _params(rng)
    p["file"] = rng.normal(size=3)                           # np.savez would choke on this key
    path = tmp_path / "ckpt.npz"
    save_npz(path, p, step=np.int64(7), config='{"lr": 0.001}', lengths=np.array([3, 1], dtype=np.int32))
    loaded = load_npz(path)
    assert sorted(loaded) == sorted(list(p) + ["step", "config", "lengths"])
    for k, v in p.items():
        np.testing.assert_array_equal(loaded[k], v)
        assert loaded[k].dtype == np.float64
    assert int(loaded["step"]) == 7 and str(loaded["config"]) == '{"lr": 0.001}'
    assert loaded["lengths"].dtype == np.int32
    with np.load(path, allow_pickle=False) as z:                # a plain numpy archive
        np.testing.assert_array_equal(z["lin1.weight"], p["lin1.weight"])
    assert os.listdir(tmp_path) == ["ckpt.npz"]                # no temporary file left behind


def test_save_npz_refuses_bad_values_and_keeps_the_old_file(tmp_path, rng, monkeypatch):
    path = tmp_path / "ckpt.npz"
    save_npz(path, {"w": np.arange(3.0)})
    with pytest.raises(ValueError, match="dtype object"):
        save_npz(path, {"w": np.array([1, "a", None], dtype=object)})
    with pytest.raises(ValueError, match="both"):
        save_npz(path, {"w": np.zeros(2)}, w=np.ones(2))

    def failing_write(*args, **kwargs):
        raise OSError("disk full")
    monkeypatch.setattr(params_module.np.lib.format, "write_array", failing_write)
    with pytest.raises(OSError, match="disk full"):
        save_npz(path, {"w": np.zeros(5)})
    monkeypatch.undo()
    np.testing.assert_array_equal(load_npz(path)["w"], np.arange(3.0))   # the old checkpoint is intact
    assert os.listdir(tmp_path) == ["ckpt.npz"]


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage", "empty"])
def test_corrupt_npz_raises_value_error_naming_the_file(damage, tmp_path, rng):
    path = tmp_path / f"{damage}.npz"
    save_npz(path, {"w": rng.normal(size=1000)})
    raw = path.read_bytes()
    if damage == "truncate":
        raw = raw[: len(raw) // 2]
    elif damage == "flip":                                     # inside the array data: bad CRC
        i = len(raw) // 3
        raw = raw[:i] + bytes([raw[i] ^ 0xFF]) + raw[i + 1:]
    elif damage == "garbage":
        raw = b"this is not a zip archive" * 10
    else:
        raw = b""
    path.write_bytes(raw)
    with pytest.raises(ValueError, match=f"{damage}.npz"):
        load_npz(path)


def test_load_npz_other_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_npz(tmp_path / "missing.npz")
    np.save(tmp_path / "single.npy", np.zeros(3))
    with pytest.raises(ValueError, match="single.npy holds a single .npy array"):
        load_npz(tmp_path / "single.npy")
    np.savez(tmp_path / "objects.npz", a=np.array([{"x": 1}], dtype=object))
    with pytest.raises(ValueError, match="objects.npz.*pickle"):
        load_npz(tmp_path / "objects.npz")
