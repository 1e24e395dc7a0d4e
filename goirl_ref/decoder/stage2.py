"""Stage 2 of GoIRL: the hierarchical trajectory decoder and its backward (Sec. 3.5-3.6).

    plans (B, L, H, 2) --plan_encoder--> E(tau) --proposal--> proposals (B, L, t_f, 2)
      --cluster (K-means)--> modes \\bar Y (B, K, t_f, 2), P_mcmc --refine--> Y, P_cls --Eq. 11--> P

Loss: Eq. (12), ``L = L_reg^P + alpha L_reg^T + beta L_reg^G + gamma L_cls`` (WTA Huber + hinge), in
``decoder.loss``; ``stage2_loss`` below runs forward, loss and backward in one call.

The winner and the K-means assignment are discrete choices of the forward pass (no gradient); the
backward runs through everything else: refinement -> cluster means -> member proposals -> Bezier
control points -> GRU decoder + attention -> BiGRU -> state MLPs.

Ablations (``Stage2Config``, Table 4): ``refine=False`` drops the whole fine-scale module (no offsets,
no classification head): ``Y = \\bar Y``, ``P = P_mcmc``, ``L_cls = 0`` and the loss keeps its form
(``L_reg^T``, ``L_reg^G`` on ``Y = \\bar Y``); ``use_p_mcmc=False`` reports ``P = P_cls``; at least one
probability source must stay on. ``bezier`` / ``recurrent``: see ``decoder.proposal``.

``stage2_forward`` and ``stage2_backward`` read as the paper's path, top to bottom (backward: bottom
to top), one commented step per equation. The miniature's levers (``Stage2Config``, docs/choices.md
"The decoder levers") enter through one helper at the end of the module, its call marked
``# lever ...``: ``_anchor_plans`` (``plan_anchor``); with ``model.ABLATIONS["paper"]``
it returns None and the decoder is the paper's. ``_kmeans_assignments`` reads ``predict_cluster_on``
(what K-means sees at prediction).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple, Optional

import numpy as np

from goirl_ref import nn
from goirl_ref.decoder.anchor import plan_anchors
from goirl_ref.decoder.cluster import CLUSTER_ON, cluster_mean_backward, cluster_mean_forward, kmeans_assign
from goirl_ref.decoder.loss import stage2_loss_from_outputs
from goirl_ref.decoder.plan_encoder import init_plan_encoder, plan_encoder_backward, plan_encoder_forward
from goirl_ref.decoder.proposal import init_proposal, n_points_of, proposal_backward, proposal_forward
from goirl_ref.decoder.refine import (fuse_probabilities_backward, fuse_probabilities_forward, init_refine,
                                      refine_backward, refine_forward)


@dataclass(frozen=True)
class Stage2Config:
    """Stage-2 settings. Paper values: n = 5, K = 6 (Argoverse), t_f = 30 (3 s at 10 Hz), L = 600.

    ``n_plans_train`` (L during training, 64: the decoder back-propagates through every plan, so a
    smaller L keeps a CPU step fast) and ``n_plans_eval`` (L = 600, the paper's setting, for
    ``predict``) tell the caller how many plans to sample; the forward uses whatever L it gets.
    ``t_obs`` = history length (Argoverse 1: 20 observed steps, the last one the present position),
    needed by the location embedding of the complete trajectory. ``position_scale`` (metres): grid
    half-width, divides every metric coordinate fed into a network (cell centres, previous control
    point, complete trajectory); network outputs (control points, offsets) are in metres.

    Switches the paper does not have (the miniature's levers, each a row of the ablation table;
    ``model.ABLATIONS["paper"]`` turns them all off; docs/choices.md gives the measured effect):

    * ``plan_anchor``: every emitted point is the plan's polyline at its arc-length fraction plus a
      learned, zero-initialised residual (``decoder.anchor``), so the trajectory starts out *on* its plan.
    * ``predict_cluster_on``: what K-means clusters when predicting (``"trajectory"``: the flattened
      proposals; ``"endpoint"``: their final points; ``decoder.cluster``). Training always clusters
      the trajectories (``stage2_forward(training=True)``), so this switch needs no retraining.

    ``dtype`` ("float64" or "float32"): the compute type of the forward and backward. The parameters
    and the float inputs are cast to it once at the top of ``stage2_forward``, every op keeps it, and the
    gradients come back in it (``nn.AdamW`` keeps float64 master weights). K-means always clusters a
    float64 copy (its choice is discrete). float64 is the default and what every gradient check runs.
    """
    n_bezier: int = 5
    n_modes: int = 6
    t_f: int = 30
    t_obs: int = 20
    n_plans_train: int = 64
    n_plans_eval: int = 600
    refine: bool = True
    bezier: bool = True
    recurrent: bool = True
    use_p_mcmc: bool = True
    d_state_coarse: int = 32          # f_1 output width
    d_state_reward: int = 16          # f_2
    d_state_loc: int = 16             # f_3
    plan_hidden: int = 64             # BiGRU width per direction: E(tau) has 2 * plan_hidden features
    decoder_hidden: int = 128         # GRU cell of the proposal decoder (width of h_0)
    attention_dim: int = 64
    phi_hidden: int = 64
    d_loc: int = 64                   # refinement location embedding
    d_refine: int = 128               # refinement residual blocks
    n_res_blocks: int = 2
    position_scale: float = 50.0
    margin: float = 0.2
    alpha: float = 1.0
    beta: float = 1.0
    gamma: float = 3.0
    kmeans_seed: int = 0
    plan_anchor: bool = True
    predict_cluster_on: str = "trajectory"
    dtype: str = "float64"

    def __post_init__(self):
        object.__setattr__(self, "dtype", nn.check_dtype("Stage2Config.dtype", self.dtype).name)
        for name in ("n_bezier", "n_modes", "t_f", "t_obs", "n_plans_train", "n_plans_eval", "d_state_coarse",
                     "d_state_reward", "d_state_loc", "plan_hidden", "decoder_hidden", "attention_dim",
                     "phi_hidden", "d_loc", "d_refine", "n_res_blocks"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"Stage2Config.{name} must be a positive int, got {getattr(self, name)!r}")
        if self.n_modes < 2:
            raise ValueError(f"Stage2Config.n_modes must be >= 2 (the hinge loss compares modes), got {self.n_modes}")
        if min(self.n_plans_train, self.n_plans_eval) < self.n_modes:
            raise ValueError("Stage2Config: n_plans_train and n_plans_eval must be >= n_modes")
        if not self.refine and not self.use_p_mcmc:
            raise ValueError("Stage2Config: refine=False and use_p_mcmc=False leave no probability source")
        if self.predict_cluster_on not in CLUSTER_ON:
            raise ValueError(f"Stage2Config.predict_cluster_on must be one of {CLUSTER_ON}, got "
                             f"{self.predict_cluster_on!r}")
        if not self.position_scale > 0:
            raise ValueError(f"Stage2Config.position_scale must be > 0, got {self.position_scale}")


FLOAT_INPUTS = ("coarse_features", "reward", "fine_features", "agent_feature", "history")  # cast to dtype


class Stage2Inputs(NamedTuple):
    plan_cells: np.ndarray        # (B, L, H, 2) int coarse cells, irl.sample_plans
    plan_lengths: np.ndarray      # (B, L) int
    coarse_features: np.ndarray   # (B, F_c, H_c, W_c) C_coarse
    reward: np.ndarray            # (B, H_c, W_c) R
    fine_features: np.ndarray     # (B, F_d, H_f, W_f) C_fine
    agent_feature: np.ndarray     # (B, F) fused target-agent feature
    history: np.ndarray           # (B, T_obs, 2) focal history, agent frame
    coarse_grid: object           # irl.grid.Grid of the coarse maps
    fine_grid: object             # irl.grid.Grid of the fine map


class Stage2Outputs(NamedTuple):
    proposals: np.ndarray         # (B, L, t_f, 2)
    points: np.ndarray            # (B, L, n+1, 2) control points (or (B, L, t_f, 2) with bezier=False)
    assignments: np.ndarray       # (B, L) int cluster of each proposal
    modes: np.ndarray             # (B, K, t_f, 2) cluster means \bar Y
    p_mcmc: np.ndarray            # (B, K)
    offsets: np.ndarray           # (B, K, t_f, 2) (zeros with refine=False)
    trajectories: np.ndarray      # (B, K, t_f, 2) Y = \bar Y + Delta Y
    p_cls: Optional[np.ndarray]   # (B, K), None with refine=False
    p: np.ndarray                 # (B, K) fused probabilities, Eq. (11)


class Stage2Cache(NamedTuple):
    plan_encoder: tuple
    proposal: tuple
    cluster: tuple
    refine: tuple                 # () with refine=False
    fusion: tuple                 # () unless refine and use_p_mcmc
    config: Stage2Config


def init_stage2(rng, config: Stage2Config, f_agent, f_coarse, f_fine):
    """Fresh parameters, flat dotted keys ``plan_encoder.*``, ``proposal.*`` and (refine) ``refine.*``
    (see ``init_plan_encoder``, ``init_proposal``, ``init_refine``)."""
    c = config
    parts = [("plan_encoder", init_plan_encoder(rng, f_coarse, c.d_state_coarse, c.d_state_reward,
                                                c.d_state_loc, c.plan_hidden)),
             ("proposal", init_proposal(rng, f_agent, 2 * c.plan_hidden, c.decoder_hidden, c.attention_dim,
                                        c.phi_hidden, n_points_of(c.n_bezier, c.t_f, c.bezier), c.recurrent,
                                        anchored=c.plan_anchor))]
    if c.refine:
        parts.append(("refine", init_refine(rng, f_fine, f_agent, c.t_obs + c.t_f, c.t_f, c.d_loc, c.d_refine,
                                            c.n_res_blocks)))
    return {f"{name}.{k}": v for name, sub in parts for k, v in sub.items()}


@lru_cache(maxsize=32)
def _param_shapes(config, f_agent, f_coarse, f_fine):
    return {k: v.shape for k, v in init_stage2(np.random.default_rng(0), config, f_agent, f_coarse, f_fine).items()}


def check_inputs(params, inputs: Stage2Inputs, config: Stage2Config):
    """Shapes, dtypes, finiteness and parameter keys; raises ValueError naming the field."""
    if not isinstance(inputs, Stage2Inputs):
        raise ValueError(f"stage2: inputs must be a Stage2Inputs, got {type(inputs).__name__}")
    b_ = np.shape(inputs.plan_cells)[0] if np.ndim(inputs.plan_cells) else 0
    expect = {"coarse_features": 4, "reward": 3, "fine_features": 4, "agent_feature": 2, "history": 3}
    for name, ndim in expect.items():
        a = np.asarray(getattr(inputs, name))
        if a.ndim != ndim or a.shape[0] != b_ or a.dtype.kind != "f":
            raise ValueError(f"stage2: inputs.{name} must be a float {ndim}-D array with B={b_} first, "
                             f"got {a.dtype} {a.shape}")
        nn.check_finite(f"stage2 inputs.{name}", a)
    if np.shape(inputs.history)[1:] != (config.t_obs, 2):
        raise ValueError(f"stage2: inputs.history must be (B, t_obs={config.t_obs}, 2), got {np.shape(inputs.history)}")
    if np.shape(inputs.plan_cells)[1:2] and np.shape(inputs.plan_cells)[1] < config.n_modes:
        raise ValueError(f"stage2: need L >= K={config.n_modes} plans per scene, got {np.shape(inputs.plan_cells)}")
    shapes = _param_shapes(config, np.shape(inputs.agent_feature)[1], np.shape(inputs.coarse_features)[1],
                           np.shape(inputs.fine_features)[1])
    got = {k: np.shape(v) for k, v in params.items()}
    if got != shapes:
        missing = sorted(set(shapes) - set(got))
        extra = sorted(set(got) - set(shapes))
        wrong = sorted(k for k in set(shapes) & set(got) if shapes[k] != got[k])
        raise ValueError(f"stage2: params do not fit config + input widths: missing {missing[:5]}, "
                         f"unexpected {extra[:5]}, wrong shape {wrong[:5]}")


def stage2_forward(params, inputs: Stage2Inputs, config: Stage2Config, rng=None, assignments=None,
                   training: bool = False):
    """Sec. 3.5, plans -> K trajectories with probabilities: Eq. (5) plan features ``E(tau)``, Eq. (6)-(9)
    GRU + attention control points and Bezier proposals, K-means modes ``\\bar Y`` with ``P_mcmc``,
    Eq. (10) refinement ``Y = \\bar Y + Delta Y`` with ``P_cls``, Eq. (11) fused ``P``.
    Backward: ``stage2_backward``.

    ``rng`` (np.random.Generator or None): draws each scene's K-means ``random_state``; None uses
    ``config.kmeans_seed`` for every scene (deterministic, what ``predict`` does). ``assignments``
    (B, L) int: skip K-means and use this clustering (the torch twin reuses the NumPy one).
    ``training``: K-means clusters the flattened proposals (the training step's clustering);
    otherwise what ``config.predict_cluster_on`` says.
    Returns (Stage2Outputs, Stage2Cache).
    """
    check_inputs(params, inputs, config)
    c = config
    params, inputs = _cast(params, inputs, np.dtype(c.dtype))
    n_points = n_points_of(c.n_bezier, c.t_f, c.bezier)
    cells, lengths = np.asarray(inputs.plan_cells), np.asarray(inputs.plan_lengths)
    # Eq. (5): e(s_i) = [f_1(C_coarse(s_i)), f_2(R(s_i)), f_3(I(s_i))] along each plan, BiGRU -> E(tau)
    (plan_features, _, mask), c_pe = plan_encoder_forward(
        cells, lengths, inputs.coarse_features, inputs.reward, inputs.coarse_grid,
        nn.subparams(params, "plan_encoder"), c.position_scale)
    anchors = _anchor_plans(cells, lengths, inputs.coarse_grid, n_points, c)   # lever plan_anchor (docs/choices.md)
    # Eq. (6)-(9): h_0 from the agent feature, GRU + soft attention -> p_0..p_n, proposal = B(t_s / t_f)
    (proposals, points), c_prop = proposal_forward(
        plan_features, mask, inputs.agent_feature, nn.subparams(params, "proposal"),
        n_points=n_points, t_f=c.t_f, bezier=c.bezier, recurrent=c.recurrent,
        position_scale=c.position_scale, anchors=anchors)
    nn.check_finite("stage2 proposals", proposals)
    # K-means of the L proposals -> K modes \bar Y (cluster means), P_mcmc (each cluster's share of L);
    # at prediction the lever predict_cluster_on picks what K-means sees (docs/choices.md, "Decoder")
    if assignments is None:
        assignments = _kmeans_assignments(proposals, c, rng, training)
    (modes, p_mcmc), c_cl = cluster_mean_forward(proposals, assignments, c.n_modes)
    # Eq. (10)-(11): offsets Delta Y and P_cls from C_fine along [X, \bar Y_k]; P ~ P_cls P_mcmc
    (trajectories, offsets, p_cls, p), c_ref, c_fuse = _refine_and_fuse(modes, p_mcmc, inputs, params, c)
    nn.check_finite("stage2 trajectories", trajectories)
    outputs = Stage2Outputs(proposals, points, np.asarray(assignments), modes, p_mcmc, offsets, trajectories,
                            p_cls, p)
    return outputs, Stage2Cache(c_pe, c_prop, c_cl, c_ref, c_fuse, c)


def _cast(params, inputs: Stage2Inputs, dt):
    """``Stage2Config.dtype``: the parameters and the float inputs in the compute type (no copy when
    they already are)."""
    params = nn.cast_params(params, dt)
    return params, inputs._replace(**{k: np.asarray(getattr(inputs, k), dtype=dt) for k in FLOAT_INPUTS})


def _kmeans_assignments(proposals, config: Stage2Config, rng, training: bool):
    """(B, L) cluster of each proposal (``decoder.cluster.kmeans_assign``), one seed per scene drawn
    from ``rng`` (or ``config.kmeans_seed``). Training clusters the flattened trajectories; prediction
    clusters what the lever ``predict_cluster_on`` says (docs/choices.md, "Decoder")."""
    c = config
    seeds = c.kmeans_seed if rng is None else rng.integers(0, 2**31 - 1, size=proposals.shape[0])
    return kmeans_assign(proposals, c.n_modes, seeds, on="trajectory" if training else c.predict_cluster_on)


def _refine_and_fuse(modes, p_mcmc, inputs: Stage2Inputs, params, config: Stage2Config):
    """Eq. (10) ``Y = \\bar Y + Delta Y`` and ``P_cls`` (``refine_forward``), Eq. (11) ``P``
    (``fuse_probabilities_forward``), with Table 4's ablations: ``refine=False`` gives ``Y = \\bar Y``,
    zero offsets, no ``P_cls`` and ``P = P_mcmc``; ``use_p_mcmc=False`` gives ``P = P_cls``.

    Returns ((trajectories, offsets, p_cls, p), refine cache, fusion cache); the caches are () where
    the step did not run.
    """
    c = config
    if not c.refine:
        return (modes.copy(), np.zeros_like(modes), None, p_mcmc.copy()), (), ()
    (trajectories, offsets, p_cls), c_ref = refine_forward(
        modes, inputs.history, inputs.fine_features, inputs.fine_grid, inputs.agent_feature,
        nn.subparams(params, "refine"), n_blocks=c.n_res_blocks, position_scale=c.position_scale)
    if not c.use_p_mcmc:
        return (trajectories, offsets, p_cls, p_cls.copy()), c_ref, ()
    p, c_fuse = fuse_probabilities_forward(p_cls, p_mcmc)
    return (trajectories, offsets, p_cls, p), c_ref, c_fuse


def stage2_backward(d_outputs, cache: Stage2Cache):
    """Backward of ``stage2_forward``, the paper's path in reverse: Eq. (11) -> Eq. (10) refinement ->
    cluster means -> member proposals -> Eq. (9)-(6) Bezier, GRU + attention, ``h_0`` -> Eq. (5)
    BiGRU and state MLPs. The K-means assignment is a discrete forward choice (no gradient).

    ``d_outputs``: dict with any of ``proposals``, ``modes``, ``trajectories``, ``p_cls``, ``p`` (shapes
    as in Stage2Outputs; ``p_cls`` / ``p`` gradients need refine=True).
    Returns (grads with the keys of params, d_inputs dict: ``agent_feature``, ``coarse_features``,
    ``reward``, ``history`` and ``fine_features`` (the last two only with refine=True)).
    """
    _check_output_gradients(d_outputs, cache)
    c = cache.config
    grads = {}
    # Eq. (11) -> P_cls, Eq. (10) -> the refinement network -> \bar Y (modes)
    dmodes, d_fine_inputs = _refine_and_fuse_backward(d_outputs, cache, grads)
    # cluster means -> their member proposals
    dproposals = cluster_mean_backward(np.broadcast_to(dmodes, cache.cluster.weights.shape[:2] + (c.t_f, 2)),
                                       cache.cluster)
    if "proposals" in d_outputs:
        dproposals = dproposals + d_outputs["proposals"]
    # Eq. (9)-(6): Bezier -> control points -> GRU + soft attention -> E(tau) and h_0
    dplan, dagent, g_prop = proposal_backward(dproposals, cache.proposal)
    nn.accumulate(grads, g_prop, "proposal")
    # Eq. (5): BiGRU -> f_1, f_2, f_3 -> C_coarse and R along the plans
    g_pe, dcoarse, dreward = plan_encoder_backward(dplan, np.zeros((dplan.shape[0], dplan.shape[2])),
                                                   cache.plan_encoder)
    nn.accumulate(grads, g_pe, "plan_encoder")
    d_inputs = {k: v for k, v in d_fine_inputs.items() if k != "agent_feature"}
    d_inputs.update(agent_feature=dagent + d_fine_inputs["agent_feature"], coarse_features=dcoarse, reward=dreward)
    return grads, d_inputs


def _check_output_gradients(d_outputs, cache: Stage2Cache):
    """ValueError for an upstream gradient the forward's outputs cannot take."""
    unknown = set(d_outputs) - {"proposals", "modes", "trajectories", "p_cls", "p"}
    if unknown:
        raise ValueError(f"stage2_backward: no gradient flows through {sorted(unknown)}")
    if not cache.config.refine and {"p_cls", "p"} & set(d_outputs):
        raise ValueError("stage2_backward: with refine=False the probabilities are P_mcmc (no gradient)")


def _refine_and_fuse_backward(d_outputs, cache: Stage2Cache, grads):
    """Backward of ``_refine_and_fuse``: ``P`` -> ``P_cls`` (Eq. 11), then ``refine_backward`` (Eq. 10);
    adds the ``refine.*`` gradients to ``grads``.

    Returns (dmodes (B, K, t_f, 2), d_fine_inputs: ``history``, ``fine_features`` (refine=True) and
    ``agent_feature`` (0.0 with refine=False)).
    """
    c = cache.config
    dt = np.dtype(c.dtype)
    dmodes = np.array(d_outputs.get("modes", 0.0), dtype=dt)
    dtraj = d_outputs.get("trajectories")
    if not c.refine:                                              # Y = \bar Y
        return (dmodes if dtraj is None else dmodes + dtraj), {"agent_feature": 0.0}
    dp_cls = np.array(d_outputs.get("p_cls", 0.0), dtype=dt)
    if "p" in d_outputs:
        dp_cls = dp_cls + (fuse_probabilities_backward(d_outputs["p"], cache.fusion)[0] if cache.fusion
                           else d_outputs["p"])
    b_, k_ = cache.cluster.weights.shape[:2]
    dm, g_ref, dhistory, dfine, dagent = refine_backward(
        np.broadcast_to(0.0 if dtraj is None else dtraj, (b_, k_, c.t_f, 2)), np.broadcast_to(dp_cls, (b_, k_)),
        cache.refine)
    nn.accumulate(grads, g_ref, "refine")
    return dmodes + dm, {"history": dhistory, "fine_features": dfine, "agent_feature": dagent}


# --------------------------------------------------------------------------- lever: plan anchors
# The miniature's levers (Stage2Config, docs/choices.md "The decoder levers"); with
# model.ABLATIONS["paper"] the helper below returns None.

def _anchor_plans(cells, lengths, coarse_grid, n_points: int, config: Stage2Config):
    """``plan_anchor``: (B * L, n_points, 2) anchors of every plan in the compute dtype
    (``decoder.anchor.plan_anchors``), or None when the lever is off."""
    if not config.plan_anchor:
        return None
    anchors = plan_anchors(cells, lengths, coarse_grid, n_points, config.bezier).reshape(-1, n_points, 2)
    return anchors.astype(np.dtype(config.dtype), copy=False)


def stage2_loss(params, inputs: Stage2Inputs, gt, config: Stage2Config, rng=None, assignments=None):
    """Forward + Eq. (12) loss (``decoder.loss``) + backward -> (loss, parts, grads); grads has exactly
    the keys of params."""
    outputs, cache = stage2_forward(params, inputs, config, rng, assignments, training=True)
    loss, parts, d_outputs = stage2_loss_from_outputs(outputs, gt, config)
    grads, _ = stage2_backward(d_outputs, cache)
    return loss, parts, grads

