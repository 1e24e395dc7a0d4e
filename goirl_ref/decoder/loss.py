"""The winner-takes-all training loss of GoIRL's decoder (Sec. 3.6, Eq. 12; App. A.2, Eqs. 15-17).

    k* = argmin_k ||Y_{k, t_f} - y^GT_{t_f}||                         (winner: min FDE of refined modes)
    L = L_reg^P + alpha L_reg^T + beta L_reg^G + gamma L_cls,          Eq. (12), alpha = beta = 1, gamma = 3
    L_reg^P = (1/t_f) sum_t Huber(||\\bar Y_{k*,t} - y^GT_t||)          (the winning cluster mean)
    L_reg^T = (1/t_f) sum_t Huber(||Y_{k*,t} - y^GT_t||),    L_reg^G = Huber(||Y_{k*,t_f} - y^GT_{t_f}||)
    L_cls = 1/(K-1) sum_{k != k*} max(P_cls(k) - P_cls(k*) + 0.2, 0)   Eq. (17)

Backward: the winner is a discrete choice of the forward pass (no gradient); each term's gradient
(``nn.huber_distance_backward``, ``nn.hinge_backward`` with upstream ``1/B`` for the batch mean) lands
on row ``k*`` of the modes / trajectories and on every entry of ``P_cls``.

One function serves GoIRL's stage 2 (``modes`` = the cluster means, ``p_cls`` = the refinement's
classification, or None with ``refine=False``) and the behaviour-cloning baseline (no proposal
term: ``modes=None``, so ``L = L_T + L_G + gamma L_cls``).
"""
from __future__ import annotations

import numpy as np

from goirl_ref import nn



def wta_loss(trajectories, gt, config, *, modes=None, p_cls=None):
    """Eq. (12) averaged over the B scenes, and its gradient.

    Inputs:
        trajectories: (B, K, t_f, 2) refined modes ``Y`` (the winner is picked on them).
        gt: (B, t_f, 2) ground-truth futures ``y^GT``.
        config: anything with ``alpha``, ``beta``, ``gamma``, ``margin`` (``decoder.Stage2Config``).
        modes: (B, K, t_f, 2) cluster means ``\\bar Y`` for ``L_reg^P``, or None (no proposal term).
        p_cls: (B, K) classification probabilities for ``L_cls``, or None (``L_cls = 0``).
    Returns:
        (loss float, parts, d_outputs). ``parts``: floats ``trajectory``, ``goal``, ``cls``, ``total``
        (batch means, before the alpha / beta / gamma weights), ``proposal`` when ``modes`` is given,
        and ``winner`` (B,) int. ``d_outputs``: ``trajectories`` and, where given, ``modes`` and
        ``p_cls`` gradients of the loss (the dict ``decoder.stage2_backward`` takes).
    """
    c = config
    gt = np.asarray(gt, dtype=trajectories.dtype)        # the outputs' float type (Stage2Config.dtype)
    b_, k_, t_f, _ = trajectories.shape
    if gt.shape != (b_, t_f, 2):
        raise ValueError(f"stage2_loss: gt must be (B={b_}, t_f={t_f}, 2), got {gt.shape}")
    nn.check_finite("stage2_loss gt", gt)
    fde = np.linalg.norm(trajectories[:, :, -1] - gt[:, None, -1], axis=-1)             # B, K
    winner = np.argmin(fde, axis=1)
    rows = np.arange(b_)
    ones = np.full(b_, 1.0 / b_, dtype=gt.dtype)
    parts, d_outputs = {}, {}
    if modes is not None:
        l_p, c_p = nn.huber_distance_forward(modes[rows, winner], gt)                   # B
        dmodes = np.zeros_like(modes)
        dmodes[rows, winner] = nn.huber_distance_backward(ones, c_p)
        d_outputs["modes"] = dmodes
        parts["proposal"] = float(l_p.mean())
    l_t, c_t = nn.huber_distance_forward(trajectories[rows, winner], gt)
    l_g, c_g = nn.huber_distance_forward(trajectories[rows, winner][:, -1:], gt[:, -1:])
    dtraj = np.zeros_like(trajectories)
    dtraj[rows, winner] = c.alpha * nn.huber_distance_backward(ones, c_t)
    dtraj[rows, winner, -1:] += c.beta * nn.huber_distance_backward(ones, c_g)
    d_outputs["trajectories"] = dtraj
    l_cls = 0.0
    if p_cls is not None:
        hinge, c_h = nn.hinge_forward(p_cls, winner, margin=c.margin)
        l_cls = float(hinge.mean())
        d_outputs["p_cls"] = c.gamma * nn.hinge_backward(ones, c_h)
    parts.update(trajectory=float(l_t.mean()), goal=float(l_g.mean()), cls=l_cls)
    loss = parts.get("proposal", 0.0) + c.alpha * parts["trajectory"] + c.beta * parts["goal"] + c.gamma * l_cls
    parts.update(total=loss, winner=winner)
    return loss, parts, d_outputs


def stage2_loss_from_outputs(outputs, gt, config):
    """Eq. (12) of a ``stage2_forward``'s ``Stage2Outputs`` -> (loss, parts, d_outputs for ``stage2_backward``):
    ``wta_loss`` with ``modes = outputs.modes`` and ``p_cls = outputs.p_cls`` (None with refine=False)."""
    return wta_loss(outputs.trajectories, np.asarray(gt, dtype=outputs.trajectories.dtype), config,
                    modes=outputs.modes, p_cls=outputs.p_cls)
