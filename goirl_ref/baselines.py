"""Training-free baselines on the same data and metrics as GoIRL: constant velocity and nearest
neighbour (the behaviour-cloning baselines are in ``goirl_ref.bc``).

Constant velocity and nearest neighbour work in the agent-centric frame of ``scene.preprocess``
(present position at the origin, heading along +x) on the focal agent's history ``(N, T_obs, 2)``
with its validity ``(N, T_obs)``, and return ``(pred (N, K, t_f, 2), prob (N, K))`` for
``metrics.forecasting_metrics``.
"""
from __future__ import annotations

import numpy as np
from sklearn.neighbors import NearestNeighbors

DT = 0.1  # seconds between steps (10 Hz, Argoverse)


def _check_history(history, valid):
    history = np.asarray(history, dtype=np.float64)
    if history.ndim != 3 or history.shape[-1] != 2 or history.shape[1] < 2:
        raise ValueError(f"baselines: history must be (N, T_obs >= 2, 2), got {history.shape}")
    valid = np.ones(history.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    if valid.shape != history.shape[:2]:
        raise ValueError(f"baselines: valid must be {history.shape[:2]}, got {valid.shape}")
    if not np.all(valid[:, -1]):
        raise ValueError("baselines: the present step (last history step) must be valid for every agent")
    if not np.all(np.isfinite(history[valid])):
        raise ValueError("baselines: history holds NaN or inf at valid steps")
    return history, valid


def last_velocity(history, valid=None, window: int = 5):
    """Mean velocity (m/s) over the last ``window`` valid steps: (N, 2); zero if only one valid step.

    Uses the displacement between the present and the earliest valid step within the window."""
    history, valid = _check_history(history, valid)
    n, t_obs, _ = history.shape
    window = min(window, t_obs - 1)
    steps = np.arange(t_obs - 1 - window, t_obs - 1)                  # candidate earlier steps
    ok = valid[:, steps]                                             # N,window
    first = np.where(ok.any(axis=1), steps[np.argmax(ok, axis=1)], t_obs - 1)
    span = (t_obs - 1 - first) * DT
    disp = history[:, -1] - history[np.arange(n), first]
    vel = np.zeros((n, 2))
    moving = span > 0
    vel[moving] = disp[moving] / span[moving, None]
    return vel


def constant_velocity(history, t_f: int, valid=None):
    """K = 1: extrapolate the last observed velocity. Returns (pred (N, 1, t_f, 2), prob (N, 1))."""
    history, valid = _check_history(history, valid)
    vel = last_velocity(history, valid)
    t = DT * np.arange(1, t_f + 1)
    pred = history[:, -1, None, :] + t[None, :, None] * vel[:, None, :]
    return pred[:, None], np.ones((history.shape[0], 1))


def constant_velocity_multimodal(history, t_f: int, valid=None,
                                 speed_factors=(1.0, 0.75, 1.25, 1.0, 1.0, 0.5),
                                 yaw_rates=(0.0, 0.0, 0.0, 0.25, -0.25, 0.0)):
    """K modes by varying the speed (factor) and the yaw rate (rad/s) of a constant-turn-rate model.

    Mode j moves with speed ``factor_j * |v|`` and turns at ``yaw_rate_j`` starting from the current
    heading of ``v``; mode 0 is plain constant velocity and gets the highest probability.
    """
    history, valid = _check_history(history, valid)
    vel = last_velocity(history, valid)
    speed = np.linalg.norm(vel, axis=1)                               # N
    heading = np.arctan2(vel[:, 1], vel[:, 0])                        # N
    factors = np.asarray(speed_factors, dtype=np.float64)             # K
    rates = np.asarray(yaw_rates, dtype=np.float64)                   # K
    if factors.shape != rates.shape:
        raise ValueError("constant_velocity_multimodal: speed_factors and yaw_rates differ in length")
    t = DT * np.arange(1, t_f + 1)                                    # t_f
    yaw = heading[:, None, None] + rates[None, :, None] * t[None, None, :]          # N,K,t_f
    step = (factors[None, :, None] * speed[:, None, None]) * DT                      # N,K,1
    xy = np.cumsum(step[..., None] * np.stack([np.cos(yaw), np.sin(yaw)], -1), axis=2)  # N,K,t_f,2
    pred = history[:, None, None, -1, :] + xy
    prob = np.tile(np.where(np.arange(len(factors)) == 0, 2.0, 1.0), (history.shape[0], 1))
    return pred, prob / prob.sum(axis=1, keepdims=True)


class NearestNeighbour:
    """Retrieve the futures of the training scenes whose focal history is closest.

    Feature: the history positions of the last ``n_steps`` steps (agent frame, invalid steps filled by
    constant-velocity back-extrapolation) flattened; Euclidean distance. The ``k`` nearest training
    futures are the modes, with probabilities proportional to ``1 / (distance + 0.1)``.
    """

    def __init__(self, n_steps: int = 10):
        self.n_steps = n_steps

    def _features(self, history, valid):
        history, valid = _check_history(history, valid)
        vel = last_velocity(history, valid)
        t_obs = history.shape[1]
        back = history[:, -1:, :] - DT * (t_obs - 1 - np.arange(t_obs))[None, :, None] * vel[:, None, :]
        filled = np.where(valid[..., None], history, back)
        return filled[:, -self.n_steps:].reshape(len(filled), -1)

    def fit(self, history, future, valid=None):
        future = np.asarray(future, dtype=np.float64)
        if future.ndim != 3 or future.shape[0] != np.asarray(history).shape[0]:
            raise ValueError(f"NearestNeighbour.fit: future must be (N, t_f, 2), got {future.shape}")
        self.futures_ = future
        self.index_ = NearestNeighbors().fit(self._features(history, valid))
        return self

    def predict(self, history, t_f: int, k: int = 6, valid=None):
        if self.futures_.shape[1] < t_f:
            raise ValueError(f"NearestNeighbour: training futures have {self.futures_.shape[1]} < {t_f} steps")
        k = min(k, len(self.futures_))
        dist, idx = self.index_.kneighbors(self._features(history, valid), n_neighbors=k)
        pred = self.futures_[idx, :t_f]                                # N,k,t_f,2
        weight = 1.0 / (dist + 0.1)
        return pred, weight / weight.sum(axis=1, keepdims=True)

