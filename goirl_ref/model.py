"""GoIRL wired together: preprocessing -> stage 1 -> MaxEnt policy -> plans -> stage 2 (Sec. 3.2).

    scenes (SceneInputs)  --encoder.collate-->  Stage1Batch
      --stage1_forward-->  C_A, C_fine, C_coarse, R, R_goal                 (Sec. 3.3)
      --irl.soft_value_iteration-->  pi(a|s)                                 (Sec. 3.4, Alg. 1)
      --irl.sample_plans-->  L plans from the agent's coarse cell             (the paper's "MCMC")
      --decoder.stage2_forward-->  K trajectories Y, probabilities P         (Sec. 3.5)

Training has two stages (Sec. 3.6): ``stage1_loss`` trains the encoders and the reward head with the
MaxEnt objective (``stage1_validation`` scores it); ``stage2_loss_and_grads`` keeps everything the reward
depends on fixed and trains the decoder with ``L_P + L_T + L_G + 3 L_cls`` (Eq. 12) from stage 1's
target-agent feature. ``decode_demonstration`` is the plan-faithfulness diagnostic: how far from the
truth does the decoder end when handed the demonstration plan itself?

The behaviour-cloning counterparts (a stage-1 encoder with a regression head, and a head on the frozen
stage 1's grid features) live in ``goirl_ref.bc``.

This is the only module that knows every stage.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from goirl_ref.decoder.stage2 import (Stage2Config, Stage2Inputs, init_stage2, stage2_backward, stage2_forward,
                                      stage2_loss_from_outputs)
from goirl_ref.decoder.inference import stage2_predict
from goirl_ref.encoder.stage1 import (PAPER, SMALL, Stage1Batch, Stage1Config, collate, init_stage1,
                                      stage1_backward, stage1_forward)
from goirl_ref.irl import expected_svf, maxent_nll, plan_log_prob, sample_plans, soft_value_iteration
from goirl_ref.nn import check_finite
from goirl_ref.scene.preprocess import PreprocessConfig

# The decoder at a size that trains in minutes on 2 cores (docs/choices.md, "Departures from the paper"); the
# paper's widths are ``Stage2Config()``'s defaults (decoder GRU 128, refinement 128).
STAGE2_SMALL = Stage2Config(d_state_coarse=16, d_state_reward=8, d_state_loc=8, plan_hidden=16,
                            decoder_hidden=32, attention_dim=16, phi_hidden=32, d_loc=32, d_refine=64,
                            n_res_blocks=1, n_plans_train=32, n_plans_eval=600)
STAGE2_PAPER = Stage2Config()

# The paper's decoder exactly: none of the miniature's levers (``Stage2Config`` docstring).
PAPER_SWITCHES = {"plan_anchor": False}

ABLATIONS = {
    "full": {},                                        # the miniature's defaults
    "paper": PAPER_SWITCHES,                           # the paper's decoder (with --config paper: its widths too)
    "no_refine": {"refine": False},                    # Table 4 of the paper ...
    "no_bezier": {"bezier": False},
    "no_recurrent": {"recurrent": False},
    "no_p_mcmc": {"use_p_mcmc": False},
    "no_plan_anchor": {"plan_anchor": False},          # ... and one row per miniature lever
}


# The 2-m drivable-area lattice (App. A.1 uses 1 m): a quarter of the DA nodes, a stage-1 step about
# 4 x faster; the adaptor reaches 1.5 m so every 1-m fine cell on the road still finds a node (a cell
# centre lies up to 1.41 m from the nearest 2-m node). ``GoIRLConfig.named("small_da2")``; the ``coarse_da``
# variant of docs/studies.md. The default of ``train`` / ``run`` and the demo's model: spent on 3 x the
# stage-1 steps it is better on validation in every seed (docs/choices.md, "Drivable-area lattice").
COARSE_DA = {"da_resolution": 2.0, "adaptor_max_distance": 1.5}
CONFIG_NAMES = ("small", "paper", "small_da2")
RUN_CONFIG = "small_da2"     # `train` / `run` / `evaluate` of a folder without config.json

# Fields that run folders' config.json may hold but the configs do not have, with the value the code
# always computes with: a file holding that value is the same model and loads; any other value names a
# model this code cannot rebuild, and ``GoIRLConfig.from_json`` refuses it.
RETIRED_FIELDS = {"stage1": {"occupancy_channel": False, "barricade_augment": 0.0, "da_edge_norm": False},
                  "stage2": {"zero_init_refine": False, "proposal_wta": False, "train_agent_fusion": False,
                             "demo_plan_weight": 0.0, "demo_refine_weight": 0.0}}


def drop_retired_fields(raw: dict) -> dict:
    """A parsed config.json without the ``RETIRED_FIELDS`` (a copy; the input is not changed).
    Raises a one-line ValueError naming the first retired field that holds another value."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    for section, retired in RETIRED_FIELDS.items():
        values = out.get(section, {})
        for name, used in retired.items():
            if name in values and values.pop(name) != used:
                raise ValueError(f"GoIRLConfig.from_json: {section}.{name} = {raw[section][name]!r}: a model "
                                 f"trained with a switch this code does not have (it loads only at {used!r})")
    return out


@dataclass(frozen=True)
class GoIRLConfig:
    """Everything that fixes a model: preprocessing, stage 1, stage 2, and the BC head width."""
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    stage1: Stage1Config = SMALL
    stage2: Stage2Config = STAGE2_SMALL
    bc_hidden: int = 64

    @classmethod
    def named(cls, name: str, ablation: str = "full") -> "GoIRLConfig":
        if name not in CONFIG_NAMES:
            raise ValueError(f"GoIRLConfig.named: unknown config {name!r} ({', '.join(CONFIG_NAMES)})")
        if ablation not in ABLATIONS:
            raise ValueError(f"GoIRLConfig.named: unknown ablation {ablation!r} ({', '.join(ABLATIONS)})")
        s1, s2 = (PAPER, STAGE2_PAPER) if name == "paper" else (SMALL, STAGE2_SMALL)
        preprocess = PreprocessConfig(**(COARSE_DA if name == "small_da2" else {}))
        return cls(preprocess=preprocess, stage1=s1, stage2=replace(s2, **ABLATIONS[ablation]),
                   bc_hidden=128 if name == "paper" else 64)

    def with_ablation(self, ablation: str) -> "GoIRLConfig":
        return replace(self, stage2=replace(self.stage2, **ABLATIONS[ablation]))

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)

    @classmethod
    def from_json(cls, text: str) -> "GoIRLConfig":
        raw = drop_retired_fields(json.loads(text))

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
    agent's coarse cell (``demo_cells[:, 0]``), ``history`` (B, T_obs, 2), the demonstration plan
    ``demo_cells`` (B, H, 2) / ``demo_lengths`` (B,)."""
    batch = collate(scenes)
    outputs1, _ = stage1_forward(params1, batch, config.stage1)
    out = {k: getattr(outputs1, k) for k in STAGE1_KEYS}
    out["start"] = batch.demo_cells[:, 0]
    out["history"] = focal_history(scenes)
    out["demo_cells"], out["demo_lengths"] = batch.demo_cells, batch.demo_lengths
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
    """One stage-2 training step on frozen stage-1 outputs (``stage1_outputs``; no gradient reaches
    anything the reward depends on). Plans: ``config.stage2.n_plans_train`` per scene, fewer than at
    evaluation, since the decoder back-propagates through every plan.

    Returns (loss, parts dict, grads with the keys of params2)."""
    _, cells, lengths = sample_from_policy(s1out, config, rng, config.stage2.n_plans_train)
    inputs = stage2_inputs(s1out, cells, lengths, grids)
    outputs2, cache2 = stage2_forward(params2, inputs, config.stage2, rng, training=True)
    loss, parts, d_outputs = stage2_loss_from_outputs(outputs2, gt, config.stage2)
    grads, _ = stage2_backward(d_outputs, cache2)
    return loss, parts, grads


def predict_from_stage1(params2: dict, s1out: dict, grids, config: GoIRLConfig, rng, n_plans: int | None = None):
    """K trajectories (agent frame) and fused probabilities from frozen stage-1 outputs.

    Returns (trajectories (B, K, t_f, 2), p (B, K), extras: policy, plans and the Stage2Outputs)."""
    n_plans = config.stage2.n_plans_eval if n_plans is None else n_plans
    vi, cells, lengths = sample_from_policy(s1out, config, rng, n_plans)
    outputs2 = stage2_predict(params2, stage2_inputs(s1out, cells, lengths, grids), config.stage2)
    extras = {"policy": vi.policy, "plan_cells": cells, "plan_lengths": lengths, "stage2": outputs2}
    return outputs2.trajectories, outputs2.p, extras


def decode_demonstration(params2: dict, s1out: dict, grids, config: GoIRLConfig):
    """Plan faithfulness: decode the demonstration plan itself, handed to stage 2 as all of its plans
    (L = K copies, so K-means sees one distinct proposal and every mode is that plan's trajectory).

    Returns (trajectories (B, t_f, 2) the refined decoded demonstration, proposals (B, t_f, 2) before
    refinement). Its FDE to the ground truth (``demonstration_fde``) is how closely the decoder follows
    a plan known to be right; the demonstration's last cell centre lies within half a diagonal cell
    (2.8 m on the 4-m grid) of the true endpoint when the future stays on the grid."""
    k = config.stage2.n_modes
    cells = np.repeat(s1out["demo_cells"][:, None], k, axis=1)
    lengths = np.repeat(s1out["demo_lengths"][:, None], k, axis=1)
    outputs2 = stage2_predict(params2, stage2_inputs(s1out, cells, lengths, grids), config.stage2)
    return outputs2.trajectories[:, 0], outputs2.proposals[:, 0]


def demonstration_fde(params2: dict, s1out: dict, gt, grids, config: GoIRLConfig) -> dict:
    """Mean FDE (m) to the ground truth ``gt`` (B, t_f, 2) of the decoded demonstration plan:
    ``demo_fde`` (refined), ``demo_fde_proposal`` (before refinement) and ``demo_plan_end`` (the
    demonstration's last cell centre, what a perfectly plan-following decoder could reach)."""
    traj, prop = decode_demonstration(params2, s1out, grids, config)
    last = s1out["demo_cells"][np.arange(len(gt)), s1out["demo_lengths"] - 1]
    end = grids[0].center_of(last)
    return {"demo_fde": float(np.linalg.norm(traj[:, -1] - gt[:, -1], axis=-1).mean()),
            "demo_fde_proposal": float(np.linalg.norm(prop[:, -1] - gt[:, -1], axis=-1).mean()),
            "demo_plan_end": float(np.linalg.norm(end - gt[:, -1], axis=-1).mean())}


def predict(params1: dict, params2: dict, scenes, config: GoIRLConfig, rng, n_plans: int | None = None):
    """End-to-end inference for a list of SceneInputs: ``stage1_outputs`` then ``predict_from_stage1``."""
    s1out = stage1_outputs(params1, scenes, config)
    traj, p, extras = predict_from_stage1(params2, s1out, (scenes[0].coarse_grid, scenes[0].fine_grid), config,
                                          rng, n_plans)
    extras["stage1"] = s1out
    return traj, p, extras


def init_goirl(rng, config: GoIRLConfig):
    """Fresh (params1, params2)."""
    return init_stage1(rng, config.stage1), init_stage2_for(rng, config)


def init_stage2_for(rng, config: GoIRLConfig) -> dict:
    """Fresh decoder parameters (``init_stage2``) at the widths of ``config``'s stage 1."""
    s1 = config.stage1
    return init_stage2(rng, config.stage2, s1.feature, s1.reward_channels, s1.da_feature)
