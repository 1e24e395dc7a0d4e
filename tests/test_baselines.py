import numpy as np
import pytest

from goirl_ref.baselines import (NearestNeighbour, constant_velocity, constant_velocity_multimodal,
                                 last_velocity)


def _history(v=(10.0, 0.0), t_obs=20):
    t = 0.1 * (np.arange(t_obs) - (t_obs - 1))
    return (t[:, None] * np.asarray(v))[None]            # present at the origin


def test_constant_velocity_extrapolates_exactly():
    pred, prob = constant_velocity(_history((10.0, 2.0)), t_f=30)
    assert pred.shape == (1, 1, 30, 2) and prob.shape == (1, 1)
    np.testing.assert_allclose(pred[0, 0, -1], [30.0, 6.0], rtol=1e-12)
    np.testing.assert_allclose(pred[0, 0, 0], [1.0, 0.2], rtol=1e-12)


def test_last_velocity_skips_invalid_steps():
    h = _history((5.0, 0.0))
    valid = np.ones(h.shape[:2], bool)
    valid[0, -6:-1] = False                              # only the present inside the window
    np.testing.assert_allclose(last_velocity(h, valid), [[0.0, 0.0]])
    valid[0, -3] = True
    np.testing.assert_allclose(last_velocity(h, valid), [[5.0, 0.0]], rtol=1e-12)


def test_multimodal_cv_modes():
    pred, prob = constant_velocity_multimodal(_history((10.0, 0.0)), t_f=30)
    assert pred.shape == (1, 6, 30, 2)
    np.testing.assert_allclose(prob.sum(1), 1.0)
    assert prob[0, 0] == prob.max()
    np.testing.assert_allclose(pred[0, 0, -1], [30.0, 0.0], atol=1e-9)      # plain CV
    np.testing.assert_allclose(pred[0, 2, -1], [37.5, 0.0], atol=1e-9)      # 1.25 x speed
    assert pred[0, 3, -1, 1] > 1.0 and pred[0, 4, -1, 1] < -1.0             # left / right turns
    # constant speed along the arc: every step has length 10 m/s * 0.1 s
    steps = np.linalg.norm(np.diff(pred[0, 3], axis=0), axis=-1)
    np.testing.assert_allclose(steps, 1.0, rtol=1e-12)


def test_nearest_neighbour_retrieves_the_matching_future():
    rng = np.random.default_rng(0)
    speeds = rng.uniform(2, 15, size=50)
    hist = np.concatenate([_history((s, 0.0)) for s in speeds])
    fut = np.stack([np.stack([s * 0.1 * np.arange(1, 31), np.zeros(30)], -1) for s in speeds])
    nn = NearestNeighbour().fit(hist, fut)
    pred, prob = nn.predict(_history((speeds[7], 0.0)), t_f=30, k=3)
    assert pred.shape == (1, 3, 30, 2)
    np.testing.assert_allclose(pred[0, 0], fut[7])
    np.testing.assert_allclose(prob.sum(), 1.0)
    assert prob[0, 0] == prob.max()


def test_bad_history_raises():
    with pytest.raises(ValueError, match="history"):
        constant_velocity(np.zeros((3, 1, 2)), 30)
    h = _history()
    h[0, 3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        constant_velocity(h, 30)
    valid = np.ones(h.shape[:2], bool)
    valid[0, -1] = False
    with pytest.raises(ValueError, match="present"):
        constant_velocity(_history(), 30, valid=valid)
