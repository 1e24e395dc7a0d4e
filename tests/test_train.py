"""The training loop: resuming after an interrupt gives bit-identical results; bad states fail clearly."""
import json

import numpy as np
import pytest

from goirl_ref.nn import AdamW
from goirl_ref.train import epoch_order, load_checkpoint, train_loop

TARGETS = np.random.default_rng(1).normal(size=(40, 3)) + [3.0, -2.0, 1.0]


def _problem():
    params = {"w": np.zeros(3), "b": np.zeros(1)}

    def loss_and_grads(p, idx):
        resid = TARGETS[idx] - p["w"] - p["b"]                       # least squares to a mean
        return float(0.5 * np.mean(np.sum(resid ** 2, 1))), {
            "w": -resid.mean(0), "b": -resid.sum(1, keepdims=True).mean(0)}

    return params, loss_and_grads, lambda step: epoch_order(len(TARGETS), step, 8, seed=3)


def test_epoch_order_is_a_permutation_per_epoch():
    idx = np.concatenate([epoch_order(40, s, 8, seed=0) for s in range(5)])
    assert sorted(idx) == list(range(40))
    assert not np.array_equal(epoch_order(40, 0, 8, 0), epoch_order(40, 5, 8, 0))


def test_resume_after_interrupt_is_bit_identical(tmp_path):
    params, f, batches = _problem()
    full = train_loop(f, batches, params, AdamW(params, lr=0.5), 12, tmp_path / "full",
                      checkpoint_every=4, progress=False)

    params2, f2, _ = _problem()
    calls = {"n": 0}

    def crashing(p, b):
        calls["n"] += 1
        if calls["n"] == 7:                                           # dies inside step 7
            raise KeyboardInterrupt
        return f2(p, b)

    with pytest.raises(KeyboardInterrupt):
        train_loop(crashing, batches, params2, AdamW(params2, lr=0.5), 12, tmp_path / "resumed",
                   checkpoint_every=4, progress=False)
    # the checkpoint holds the 4 steps completed before the last checkpoint
    step, losses = load_checkpoint(tmp_path / "resumed" / "checkpoint.npz", {k: v.copy() for k, v in params2.items()},
                                   AdamW({k: v.copy() for k, v in params2.items()}))
    assert step == 4 and len(losses) == 4
    params3, f3, _ = _problem()
    resumed = train_loop(f3, batches, params3, AdamW(params3, lr=0.5), 12, tmp_path / "resumed",
                         checkpoint_every=4, progress=False)
    assert resumed["losses"] == full["losses"]                       # exact, not approximate
    np.testing.assert_array_equal(params3["w"], params["w"])
    assert full["losses"][-1] < 0.5 * full["losses"][0]
    assert json.loads((tmp_path / "full" / "log.json").read_text())["step"] == 12


def test_nan_loss_stops_before_the_update(tmp_path):
    params, f, batches = _problem()

    def nan_at_3(p, b):
        loss, g = f(p, b)
        return (np.nan if nan_at_3.calls == 3 else loss), g
    nan_at_3.calls = 0

    def counted(p, b):
        nan_at_3.calls += 1
        return nan_at_3(p, b)

    with pytest.raises(ValueError, match="loss is nan at step 2"):
        train_loop(counted, batches, params, AdamW(params, lr=0.1), 10, tmp_path, checkpoint_every=1,
                   progress=False)
    step, _ = load_checkpoint(tmp_path / "checkpoint.npz", params, AdamW(params))
    assert step == 2


def test_corrupt_or_mismatched_checkpoint_raises(tmp_path):
    params, f, batches = _problem()
    (tmp_path / "checkpoint.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        train_loop(f, batches, params, AdamW(params), 2, tmp_path, progress=False)
    other = tmp_path / "other"
    train_loop(f, batches, params, AdamW(params), 2, other, progress=False)
    bad = {"w": np.zeros(4), "b": np.zeros(1)}
    with pytest.raises(ValueError, match="shape"):
        load_checkpoint(other / "checkpoint.npz", bad, AdamW(bad))


def test_side_by_side_returns_both_results_and_raises_the_beside_error():
    import os
    from goirl_ref.parallel import side_by_side
    here, there = side_by_side(lambda: ("main", os.getpid()), lambda: ("beside", os.getpid(), np.arange(3.0)))
    assert here == ("main", os.getpid())
    assert there[0] == "beside" and there[1] != os.getpid()      # the beside job ran in another process
    np.testing.assert_array_equal(there[2], [0.0, 1.0, 2.0])

    def bad():
        raise ValueError("bad input: field x")

    with pytest.raises(ValueError, match="bad input: field x") as info:
        side_by_side(lambda: 1, bad)
    assert "in the beside job's process" in str(info.value.__cause__)
    with pytest.raises(KeyError):                                 # the main job's error wins, child stopped
        side_by_side(lambda: {}["k"], lambda: 2)
