"""Baselines on the same data and metrics as GoIRL: constant velocity, nearest neighbour, and
behaviour cloning (BC: the same stage-1 encoder with a regression head).

Constant velocity and nearest neighbour work in the agent-centric frame of ``scene.preprocess``
(present position at the origin, heading along +x) on the focal agent's history ``(N, T_obs, 2)``
with its validity ``(N, T_obs)``, and return ``(pred (N, K, t_f, 2), prob (N, K))`` for
``metrics.forecasting_metrics``.

BC is the paper's counterpart of GoIRL: the *same* stage-1 encoder (``encoder.stage1``) with a
LaneGCN-style regression head (K trajectories + scores), trained end to end with the decoder's WTA loss
without the proposal term (``decoder.loss.wta_loss``: ``L_T + L_G + gamma L_cls``) and the same manual
backprop. It sees the drivable area through the encoder (DA nodes fused into lanes and agents) but has
no planning step, which is what the barricade experiment probes.
"""
from __future__ import annotations

import numpy as np
from sklearn.neighbors import NearestNeighbors

from goirl_ref import nn
from goirl_ref.decoder.loss import wta_loss
from goirl_ref.encoder.stage1 import collate, init_stage1, stage1_backward, stage1_forward
from goirl_ref.model import focal_future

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


# ------------------------------------------------------------------------------- behaviour cloning

def init_bc(rng, config) -> dict:
    """BC parameters: ``encoder.*`` (a stage-1 encoder) and ``head.*`` (LaneGCN-style regression head:
    a residual block, a linear layer to K * t_f * 2 coordinates and a linear layer to K scores).
    ``config``: a ``model.GoIRLConfig`` (reads ``stage1``, ``stage2.n_modes``, ``stage2.t_f``, ``bc_hidden``)."""
    s1, s2 = config.stage1, config.stage2
    params = {f"encoder.{k}": v for k, v in init_stage1(rng, s1).items()}
    parts = {"block": nn.init_residual_block(rng, s1.feature, config.bc_hidden),
             "reg": nn.init_linear(rng, config.bc_hidden, s2.n_modes * s2.t_f * 2),
             "cls": nn.init_linear(rng, config.bc_hidden, s2.n_modes)}
    params.update({f"head.{name}.{k}": v for name, sub in parts.items() for k, v in sub.items()})
    return params


def bc_forward(params: dict, scenes, config):
    """BC forward: (trajectories (B, K, t_f, 2) in metres, p_cls (B, K)), cache.

    ``h = LinearRes(C_A[target])``; ``Y = reshape(W_reg h + b_reg)``; ``P_cls = softmax(W_cls h + b_cls)``."""
    s2 = config.stage2
    batch = collate(scenes)
    outputs1, c_enc = stage1_forward(nn.subparams(params, "encoder"), batch, config.stage1)
    h, c_block = nn.residual_block_forward(outputs1.target_feature, nn.subparams(params, "head.block"))
    flat, c_reg = nn.linear_forward(h, nn.subparams(params, "head.reg"))
    logits, c_cls = nn.linear_forward(h, nn.subparams(params, "head.cls"))
    p_cls, c_soft = nn.softmax_forward(logits)
    trajectories = flat.reshape(len(scenes), s2.n_modes, s2.t_f, 2)
    return (trajectories, p_cls), (c_enc, c_block, c_reg, c_cls, c_soft)


def bc_loss_and_grads(params: dict, scenes, config):
    """WTA loss ``L_T + L_G + 3 L_cls`` (Eq. 12 without the proposal term, ``decoder.loss.wta_loss``)
    and its gradient for every BC parameter (head and encoder).

    Backward: ``dY``, ``dP_cls`` from ``wta_loss`` -> softmax -> the two linear layers -> residual
    block -> ``stage1_backward`` of ``target_feature``. Returns (loss, parts, grads)."""
    s2 = config.stage2
    (traj, p_cls), (c_enc, c_block, c_reg, c_cls, c_soft) = bc_forward(params, scenes, config)
    gt, ok = focal_future(scenes, s2.t_f)
    if not np.all(ok):
        raise ValueError("bc_loss_and_grads: every training scene needs a fully observed focal future")
    loss, parts, d = wta_loss(traj, gt, s2, p_cls=p_cls)
    dlogits = nn.softmax_backward(d["p_cls"], c_soft)
    grads = {}
    dh_reg, g = nn.linear_backward(d["trajectories"].reshape(len(scenes), -1), c_reg)
    nn.accumulate(grads, g, "head.reg")
    dh_cls, g = nn.linear_backward(dlogits, c_cls)
    nn.accumulate(grads, g, "head.cls")
    dfeat, g = nn.residual_block_backward(dh_reg + dh_cls, c_block)
    nn.accumulate(grads, g, "head.block")
    nn.accumulate(grads, stage1_backward({"target_feature": dfeat}, c_enc), "encoder")
    return loss, parts, grads


def bc_predict(params: dict, scenes, config):
    """BC inference: (trajectories (B, K, t_f, 2), p_cls (B, K))."""
    (traj, p_cls), _ = bc_forward(params, scenes, config)
    return traj, p_cls
