"""GoIRL wired together: preprocessing -> stage 1 -> MaxEnt policy -> plans -> stage 2 (Sec. 3.2).

    scenes (SceneInputs)  --encoder.collate-->  Stage1Batch
      --stage1_forward-->  C_A, C_fine, C_coarse, R, R_goal                 (Sec. 3.3)
      --irl.soft_value_iteration-->  pi(a|s)                                 (Sec. 3.4, Alg. 1)
      --irl.sample_plans-->  L plans from the agent's coarse cell             (the paper's "MCMC")
      --decoder.stage2_forward-->  K trajectories Y, probabilities P         (Sec. 3.5)

Training has two stages (Sec. 3.6): ``stage1_loss`` trains the encoders and the reward head with the
MaxEnt objective (``stage1_validation`` scores it); ``stage2_loss_and_grads`` freezes them (no gradient
leaves the decoder) and trains the decoder with ``L_P + L_T + L_G + 3 L_cls``.

The behaviour-cloning counterpart (the same stage-1 encoder with a regression head) lives in
``goirl_ref.baselines``.

This is the only module that knows every stage.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from goirl_ref.decoder.stage2 import (Stage2Config, Stage2Inputs, init_stage2, stage2_backward, stage2_forward,
                                      stage2_loss_from_outputs)
from goirl_ref.encoder.stage1 import (PAPER, SMALL, Stage1Batch, Stage1Config, collate, init_stage1,
                                      stage1_backward, stage1_forward)
from goirl_ref.irl import expected_svf, maxent_nll, plan_log_prob, sample_plans, soft_value_iteration
from goirl_ref.nn import check_finite
from goirl_ref.scene.preprocess import PreprocessConfig

# The decoder at a size that trains in minutes on 2 cores (DESIGN: documented small default); the
# paper's widths are ``Stage2Config()``'s defaults (decoder GRU 128, refinement 128).
STAGE2_SMALL = Stage2Config(d_state_coarse=16, d_state_reward=8, d_state_loc=8, plan_hidden=16,
                            decoder_hidden=32, attention_dim=16, phi_hidden=32, d_loc=32, d_refine=64,
                            n_res_blocks=1, n_plans_train=32, n_plans_eval=600)
STAGE2_PAPER = Stage2Config()

ABLATIONS = {                     # the switches of the paper's Table 4
    "full": {},
    "no_refine": {"refine": False},
    "no_bezier": {"bezier": False},
    "no_recurrent": {"recurrent": False},
    "no_p_mcmc": {"use_p_mcmc": False},
}


@dataclass(frozen=True)
class GoIRLConfig:
    """Everything that fixes a model: preprocessing, stage 1, stage 2, and the BC head width."""
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    stage1: Stage1Config = SMALL
    stage2: Stage2Config = STAGE2_SMALL
    bc_hidden: int = 64

    @classmethod
    def named(cls, name: str, ablation: str = "full") -> "GoIRLConfig":
        if name not in ("small", "paper"):
            raise ValueError(f"GoIRLConfig.named: unknown config {name!r} (small, paper)")
        if ablation not in ABLATIONS:
            raise ValueError(f"GoIRLConfig.named: unknown ablation {ablation!r} ({', '.join(ABLATIONS)})")
        s1, s2 = (SMALL, STAGE2_SMALL) if name == "small" else (PAPER, STAGE2_PAPER)
        return cls(stage1=s1, stage2=replace(s2, **ABLATIONS[ablation]), bc_hidden=64 if name == "small" else 128)

    def with_ablation(self, ablation: str) -> "GoIRLConfig":
        return replace(self, stage2=replace(self.stage2, **ABLATIONS[ablation]))

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)

    @classmethod
    def from_json(cls, text: str) -> "GoIRLConfig":
        raw = json.loads(text)

        def build(kind, values):
            names = {f.name for f in fields(kind)}
            unknown = set(values) - names
            if unknown:
                raise ValueError(f"GoIRLConfig.from_json: unknown {kind.__name__} fields {sorted(unknown)}")
            return kind(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})

        try:
            return cls(preprocess=build(PreprocessConfig, raw["preprocess"]), stage1=build(Stage1Config, raw["stage1"]),
                       stage2=build(Stage2Config, raw["stage2"]), bc_hidden=int(raw["bc_hidden"]))
        except KeyError as exc:
            raise ValueError(f"GoIRLConfig.from_json: missing field {exc}") from exc


def focal_history(scenes) -> np.ndarray:
    """(B, T_obs, 2) focal history in each scene's agent frame (row 0 of ``agent_history``)."""
    return np.stack([np.asarray(s.agent_history[0], dtype=np.float64) for s in scenes])


def focal_future(scenes, t_f: int):
    """(B, t_f, 2) ground truth and (B,) bool: True where all t_f future steps are observed."""
    fut = np.stack([np.asarray(s.focal_future[:t_f], dtype=np.float64) for s in scenes])
    ok = np.array([len(s.focal_future_valid) >= t_f and bool(np.all(s.focal_future_valid[:t_f])) for s in scenes])
    if fut.shape[1] != t_f:
        raise ValueError(f"focal_future: scenes hold {fut.shape[1]} future steps, the decoder needs t_f={t_f}")
    return fut, ok


# ---------------------------------------------------------------------------------------- stage 1

def stage1_loss(params, batch: Stage1Batch, config: Stage1Config = SMALL):
    """Mean MaxEnt NLL over the batch, its gradient for every parameter, and the forward outputs.

    ``loss = (1/B) sum_b nll_b``; ``maxent_nll`` gives ``d nll_b / dR_b = E[mu_b] - mu_D,b`` (Eq. 3) and
    the same for ``R_goal``; divided by B they enter ``stage1_backward``.

    Returns: (loss float, grads dict with the keys of params, outputs dict).
    """
    outputs, cache = stage1_forward(params, batch, config)
    nll, d_reward, d_goal = maxent_nll(outputs.reward, outputs.goal_reward, batch.demo_cells,
                                       batch.demo_lengths, config.n_iters, config.horizon,
                                       time_dependent=config.time_dependent)
    B = batch.n_scenes
    grads = stage1_backward({"reward": d_reward / B, "goal_reward": d_goal / B}, cache)
    loss = float(np.mean(nll))
    check_finite("stage 1 loss", np.asarray(loss))
    return loss, grads, outputs


def stage1_validation(params, batches, config: Stage1Config = SMALL) -> dict:
    """Mean NLL and goal accuracy over mini-batches (forward only).

    ``goal_mass_within_1``: the share of ``goal_svf`` (the plan-end distribution) within one coarse
    cell (Chebyshev distance <= 1, a 3 x 3 block) of the demonstration's final cell, averaged over
    scenes. Returns {"nll", "goal_mass_within_1", "n_scenes"}.
    """
    nll_all, mass_all = [], []
    for batch in batches:                                      # mini-batches, not scenes
        outputs, _ = stage1_forward(params, batch, config)
        vi = soft_value_iteration(outputs.reward, outputs.goal_reward, config.n_iters,
                                  time_dependent=config.time_dependent)
        nll_all.append(-plan_log_prob(vi, batch.demo_cells, batch.demo_lengths, config.horizon))
        _, goal_svf = expected_svf(vi.policy, batch.demo_cells[:, 0], config.horizon)
        end = batch.demo_cells[np.arange(batch.n_scenes), batch.demo_lengths - 1]        # B, 2
        rows = np.arange(goal_svf.shape[1])[None, :, None]
        cols = np.arange(goal_svf.shape[2])[None, None, :]
        near = (np.abs(rows - end[:, 0, None, None]) <= 1) & (np.abs(cols - end[:, 1, None, None]) <= 1)
        mass_all.append((goal_svf * near).sum(axis=(1, 2)))
    if not nll_all:
        raise ValueError("stage1_validation: got no batches")
    nll, mass = np.concatenate(nll_all), np.concatenate(mass_all)
    return {"nll": float(nll.mean()), "goal_mass_within_1": float(mass.mean()), "n_scenes": int(nll.size)}


# ------------------------------------------------------------------------------------------ GoIRL

STAGE1_KEYS = ("target_feature", "C_fine", "C_coarse", "reward", "goal_reward")


def stage1_outputs(params1: dict, scenes, config: GoIRLConfig) -> dict:
    """The frozen stage-1 outputs stage 2 reads, for a list of SceneInputs (one forward pass).

    Returns a dict of batched arrays: ``target_feature`` (B, F), ``C_fine`` (B, F_d, 100, 100),
    ``C_coarse`` (B, F_c, 25, 25), ``reward`` / ``goal_reward`` (B, 25, 25), and ``start`` (B, 2) the
    agent's coarse cell (``demo_cells[:, 0]``), ``history`` (B, T_obs, 2)."""
    batch = collate(scenes)
    outputs1, _ = stage1_forward(params1, batch, config.stage1)
    out = {k: getattr(outputs1, k) for k in STAGE1_KEYS}
    out["start"] = batch.demo_cells[:, 0]
    out["history"] = focal_history(scenes)
    return out


def sample_from_policy(s1out: dict, config: GoIRLConfig, rng, n_plans: int):
    """MaxEnt policy from the stage-1 rewards and ``n_plans`` plans from each agent's coarse cell.

    Returns (SoftValueIteration, plan_cells (B, L, H, 2), plan_lengths (B, L))."""
    s1 = config.stage1
    vi = soft_value_iteration(s1out["reward"], s1out["goal_reward"], s1.n_iters, time_dependent=s1.time_dependent)
    cells, lengths = sample_plans(vi.policy, s1out["start"], s1.horizon, n_plans, rng)
    return vi, cells, lengths


def stage2_inputs(s1out: dict, plan_cells, plan_lengths, grids) -> Stage2Inputs:
    """``grids`` = (coarse_grid, fine_grid) of the scenes (identical for every scene of a config)."""
    return Stage2Inputs(plan_cells, plan_lengths, s1out["C_coarse"], s1out["reward"], s1out["C_fine"],
                        s1out["target_feature"], s1out["history"], grids[0], grids[1])


def stage2_loss_and_grads(params2: dict, s1out: dict, gt, grids, config: GoIRLConfig, rng):
    """One stage-2 training step on frozen stage-1 outputs (``stage1_outputs``; no gradient leaves
    the decoder). Plans: ``config.stage2.n_plans_train`` per scene, fewer than at evaluation, since
    the decoder back-propagates through every plan.

    Returns (loss, parts dict, grads with the keys of params2)."""
    _, cells, lengths = sample_from_policy(s1out, config, rng, config.stage2.n_plans_train)
    outputs2, cache2 = stage2_forward(params2, stage2_inputs(s1out, cells, lengths, grids), config.stage2, rng)
    loss, parts, d_outputs = stage2_loss_from_outputs(outputs2, gt, config.stage2)
    grads, _ = stage2_backward(d_outputs, cache2)
    return loss, parts, grads


def predict_from_stage1(params2: dict, s1out: dict, grids, config: GoIRLConfig, rng, n_plans: int | None = None):
    """K trajectories (agent frame) and fused probabilities from frozen stage-1 outputs.

    Returns (trajectories (B, K, t_f, 2), p (B, K), extras: policy, plans and the Stage2Outputs)."""
    n_plans = config.stage2.n_plans_eval if n_plans is None else n_plans
    vi, cells, lengths = sample_from_policy(s1out, config, rng, n_plans)
    outputs2, _ = stage2_forward(params2, stage2_inputs(s1out, cells, lengths, grids), config.stage2)
    extras = {"policy": vi.policy, "plan_cells": cells, "plan_lengths": lengths, "stage2": outputs2}
    return outputs2.trajectories, outputs2.p, extras


def predict(params1: dict, params2: dict, scenes, config: GoIRLConfig, rng, n_plans: int | None = None):
    """End-to-end inference for a list of SceneInputs: ``stage1_outputs`` then ``predict_from_stage1``."""
    s1out = stage1_outputs(params1, scenes, config)
    traj, p, extras = predict_from_stage1(params2, s1out, (scenes[0].coarse_grid, scenes[0].fine_grid), config,
                                          rng, n_plans)
    extras["stage1"] = s1out
    return traj, p, extras


def init_goirl(rng, config: GoIRLConfig):
    """Fresh (params1, params2)."""
    params1 = init_stage1(rng, config.stage1)
    s1 = config.stage1
    params2 = init_stage2(rng, config.stage2, s1.feature, s1.reward_channels, s1.da_feature)
    return params1, params2
