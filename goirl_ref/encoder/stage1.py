"""Stage 1 of GoIRL (Sec. 3.3, 3.4, 3.6): context encoder + reward head trained with MaxEnt IRL.

    C_A = AgentNet(A),  C_L = LaneConv(u),  C_D = PointDA(V_d)          encoders (App. A.1)
    (C_A, C_L, C_D) <- A2L, L2L, D2L, L2D, D2D, L2A, A2A                  fusion (Fig. 6)
    C_fine = adaptor(C_D);  (C_coarse, R, R_goal) = head(C_fine)          Sec. 3.3
    loss = mean_b nll_b(R, R_goal; demo_b),   dR = (E[mu] - mu_D) / B     Eq. (2)-(3), model.stage1_loss

This module holds the config, parameter init, ``collate`` and the forward / backward pass; the MaxEnt
loss and the validation numbers that drive it are wired in ``goirl_ref.model`` (``stage1_loss``,
``stage1_validation``), next to the stage-2 step. The backward pass feeds the MaxEnt gradient ``(d_reward, d_goal) = (E[mu] - mu_D, E[mu_goal] -
mu_D_goal)`` into the reward head and runs every layer's backward in reverse. With
``time_dependent=True`` (the default here) the policy is the exact finite-horizon one and this is the
exact gradient of the NLL, so it equals autograd through unrolled value iteration (tests); with
``False`` it is the paper's approximation (Alg. 1, stationary policy).

A mini-batch (``collate``) concatenates the scenes' graphs with node offsets: agent rows, lane nodes
(``scipy.sparse.block_diag`` of the adjacencies), DA nodes and edges; ``*_batch`` arrays hold each
node's scene id, and every distance query of the fusion stays inside one scene.

Parameters: one flat dict with dotted keys, torch ``state_dict`` style, prefixes ``agent.``, ``lane.``,
``drivable.``, ``fusion.{a2l,l2l,d2l,l2d,d2d,l2a,a2a}.``, ``reward.`` (see each module's docstring).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy import sparse

from goirl_ref.nn import DTYPE, subparams, accumulate, check_finite, check_dtype, cast_params
from goirl_ref.encoder.agent import init_agent_encoder, agent_encoder_forward, agent_encoder_backward
from goirl_ref.encoder.lane import init_lane_encoder, lane_encoder_forward, lane_encoder_backward, lane_relations
from goirl_ref.encoder.drivable import init_da_encoder, da_encoder_forward, da_encoder_backward, check_edges
from goirl_ref.encoder.fusion import init_fusion, build_fusion_graph, fusion_forward, fusion_backward
from goirl_ref.encoder.adaptor import adaptor_forward, adaptor_backward
from goirl_ref.encoder.reward import n_downsamples, init_reward_head, reward_head_forward, reward_head_backward

OUTPUT_KEYS = ("C_A", "C_L", "C_D", "target_feature", "C_fine", "C_coarse", "reward", "goal_reward")   # Stage1Outputs


@dataclass(frozen=True)
class Stage1Config:
    """Sizes of stage 1. Defaults = ``SMALL``; ``PAPER`` has the paper's widths (App. A.1)."""
    feature: int = 32                  # F = F_a = F_l (App. A.1: 128) and the attention width D
    da_feature: int = 16               # F_d (App. A.1: 32)
    agent_in: int = 4                  # F'_a: [dx, dy, valid, t_rel] (SceneInputs.agent_features)
    agent_channels: tuple = (16, 32)   # FPN channels per scale (LaneGCN: 32, 64, 128)
    agent_blocks: int = 1              # Res1d blocks per scale (LaneGCN: 2)
    lane_dilations: tuple = (1, 2, 4, 8, 16, 32)   # sigma of Eq. 14 (must match the preprocessing)
    lane_layers: int = 2               # LaneConv layers of the lane encoder (LaneGCN MapNet: 4)
    da_blocks: int = 2                 # PointDA blocks of the DA encoder
    att_layers: int = 1                # attention layers per fusion step (LaneGCN: 2)
    l2l_layers: int = 1                # LaneConv layers of L2L (LaneGCN M2M: 4)
    d2d_blocks: int = 1                # PointDA blocks of D2D
    radius_a2l: float = 7.0            # distance thresholds (m) of the attention edges
    radius_d2l: float = 2.0            #   (LaneGCN: A2M 7, M2A 6, A2A 100; D2L / L2D chosen here so
    radius_l2d: float = 3.0            #    every DA node on a road reaches a lane node)
    radius_l2a: float = 6.0
    radius_a2a: float = 100.0
    reward_channels: int = 32          # F_c of C_coarse
    reward_groups: int = 1             # GroupNorm groups after each strided conv (0: no norm)
    fine_size: int = 100               # C_fine is fine_size x fine_size (Sec. 4.1: 100)
    coarse_size: int = 25              # the MDP grid (Sec. 4.1: 25)
    horizon: int = 25                  # plan horizon H (Sec. 4.1: 25)
    n_iters: int = 25                  # value-iteration sweeps N (== horizon when time_dependent)
    time_dependent: bool = True        # exact finite-horizon policy -> exact NLL gradient
    dtype: str = "float64"             # compute dtype of the network ("float32": about 2 x less memory
                                       # traffic; the MaxEnt planner always runs in float64)

    def __post_init__(self):
        for name in ("feature", "da_feature", "agent_in", "agent_blocks", "reward_channels", "fine_size",
                     "coarse_size", "horizon", "n_iters"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"Stage1Config.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lane_layers", "da_blocks", "att_layers", "l2l_layers", "d2d_blocks", "reward_groups"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"Stage1Config.{name} must be >= 0, got {getattr(self, name)}")
        if not self.agent_channels or min(self.agent_channels) < 1:
            raise ValueError(f"Stage1Config.agent_channels must be positive ints, got {self.agent_channels}")
        object.__setattr__(self, "agent_channels", tuple(int(c) for c in self.agent_channels))
        object.__setattr__(self, "lane_dilations", tuple(int(d) for d in self.lane_dilations))
        if self.reward_groups and self.reward_channels % self.reward_groups:
            raise ValueError(f"Stage1Config.reward_groups {self.reward_groups} must divide reward_channels "
                             f"{self.reward_channels}")
        n_downsamples(self.fine_size, self.coarse_size)       # raises if 3x3 / stride 2 cannot get there
        object.__setattr__(self, "dtype", check_dtype("Stage1Config.dtype", self.dtype).name)
        if self.time_dependent and self.n_iters != self.horizon:
            raise ValueError(f"Stage1Config: time_dependent needs n_iters == horizon, got {self.n_iters} "
                             f"and {self.horizon}")

    @property
    def radii(self) -> dict:
        return {s: getattr(self, f"radius_{s}") for s in ("a2l", "d2l", "l2d", "l2a", "a2a")}


# SMALL: trains on the scaled-down synthetic dataset on 2 CPU cores (about 0.12 M parameters).
SMALL = Stage1Config()
# PAPER: App. A.1 widths (F = 128, F_d = 32) and LaneGCN's ActorNet (3 scales, 2 blocks, 32/64/128).
# The paper gives no layer counts; 3 LaneConv layers in the lane encoder, 2 in L2L and 2 attention
# layers per step make the parameter count 2.79 M, the first-stage size the paper reports (Sec. 4.1).
PAPER = Stage1Config(feature=128, da_feature=32, agent_channels=(32, 64, 128), agent_blocks=2, lane_layers=3,
                     da_blocks=2, att_layers=2, l2l_layers=2, d2d_blocks=2, reward_channels=64, reward_groups=4)


def init_stage1(rng, config: Stage1Config = SMALL) -> dict:
    """All stage-1 parameters, a flat dict with dotted keys (torch default init distributions)."""
    F, F_d = config.feature, config.da_feature
    params = {}
    accumulate(params, init_agent_encoder(rng, config.agent_in, config.agent_channels, F, config.agent_blocks),
               "agent")
    accumulate(params, init_lane_encoder(rng, F, len(config.lane_dilations), config.lane_layers), "lane")
    accumulate(params, init_da_encoder(rng, F_d, config.da_blocks), "drivable")
    accumulate(params, init_fusion(rng, F, F_d, F, len(config.lane_dilations), config.att_layers,
                                   config.l2l_layers, config.d2d_blocks), "fusion")
    accumulate(params, init_reward_head(rng, F_d, config.reward_channels,
                                        n_downsamples(config.fine_size, config.coarse_size),
                                        config.reward_groups), "reward")
    return params


def count_parameters(params) -> int:
    return int(sum(np.asarray(v).size for v in params.values()))


# ------------------------------------------------------------------------------------------ batch

class Stage1Batch(NamedTuple):
    """Concatenated graphs of B scenes (``collate``). N_* are batch totals; ids index these totals."""
    n_scenes: int
    agent_features: np.ndarray    # (N_a, T, F'_a)
    agent_positions: np.ndarray   # (N_a, 2) present positions, each scene in its own agent frame
    agent_batch: np.ndarray       # (N_a,) scene id
    target_rows: np.ndarray       # (B,) row of each scene's target (focal) agent
    lane_nodes: np.ndarray        # (N_l, 2)
    lane_dv: np.ndarray           # (N_l, 2)
    lane_batch: np.ndarray        # (N_l,)
    lane_pre: tuple               # K CSR (N_l, N_l), block diagonal
    lane_suc: tuple
    lane_left: sparse.csr_matrix
    lane_right: sparse.csr_matrix
    da_nodes: np.ndarray          # (N_d, 2)
    da_batch: np.ndarray          # (N_d,)
    da_edges: np.ndarray          # (2, E) int, source / destination rows into da_nodes, sorted by dst
    adaptor_index: np.ndarray     # (B, H, W) int into da_nodes, -1 = no DA node within 1 m
    demo_cells: np.ndarray        # (B, horizon, 2) int coarse cells
    demo_lengths: np.ndarray      # (B,) int


def _field(scene, name, b):
    if not hasattr(scene, name):
        raise ValueError(f"collate: scene {b} ({type(scene).__name__}) has no field '{name}'")
    return getattr(scene, name)


def collate(scenes) -> Stage1Batch:
    """SceneInputs list -> one Stage1Batch (node offsets added to every index; no per-node loops).

    Reads ``agent_features, agent_positions, lane_nodes, lane_dv, lane_pre, lane_suc, lane_left,
    lane_right, da_nodes, da_edges, adaptor_index, fine_grid, demo_cells, demo_length``.
    """
    scenes = list(scenes)
    if not scenes:
        raise ValueError("collate: got an empty list of scenes")
    get = lambda name: [_field(s, name, b) for b, s in enumerate(scenes)]   # noqa: E731
    features = [np.asarray(f, DTYPE) for f in get("agent_features")]
    shapes = {f.shape[1:] for f in features}
    if len(shapes) != 1 or any(f.ndim != 3 or f.shape[0] < 1 for f in features):
        raise ValueError(f"collate: agent_features must be (N_a >= 1, T, F'_a) with one (T, F'_a) for the "
                         f"batch, got {[f.shape for f in features]}")
    n_agents = np.array([len(f) for f in features])
    n_lanes = np.array([len(x) for x in get("lane_nodes")])
    da_nodes = [np.asarray(x, DTYPE).reshape(-1, 2) for x in get("da_nodes")]
    n_da = np.array([len(x) for x in da_nodes])
    scene_id = np.arange(len(scenes))
    n_dil = {len(p) for p in get("lane_pre")}
    if len(n_dil) != 1:
        raise ValueError(f"collate: scenes have different numbers of lane dilations: {sorted(n_dil)}")
    K = n_dil.pop()
    lane_pre = tuple(sparse.block_diag([s.lane_pre[k] for s in scenes], format="csr") for k in range(K))
    lane_suc = tuple(sparse.block_diag([s.lane_suc[k] for s in scenes], format="csr") for k in range(K))
    edges = [np.asarray(e).reshape(2, -1) for e in get("da_edges")]
    da_offset = np.cumsum(n_da) - n_da
    da_edges = np.concatenate(edges, axis=1).astype(np.int64) + np.repeat(da_offset, [e.shape[1] for e in edges])
    da_edges = da_edges[:, np.lexsort((da_edges[0], da_edges[1]))]      # by destination: segment_max runs
    grids = {(g.height, g.width) for g in get("fine_grid")}
    if len(grids) != 1:
        raise ValueError(f"collate: scenes have different fine grids: {sorted(grids)}")
    H, W = grids.pop()
    index = np.stack([np.asarray(a).reshape(-1) for a in get("adaptor_index")])      # B, H*W
    if index.shape[1] != H * W:
        raise ValueError(f"collate: adaptor_index must hold H*W = {H * W} cells, got {index.shape[1]}")
    index = np.where(index >= 0, index + da_offset[:, None], -1).reshape(-1, H, W)
    return Stage1Batch(
        n_scenes=len(scenes), agent_features=np.concatenate(features),
        agent_positions=np.concatenate([np.asarray(p, DTYPE).reshape(-1, 2) for p in get("agent_positions")]),
        agent_batch=np.repeat(scene_id, n_agents), target_rows=np.cumsum(n_agents) - n_agents,
        lane_nodes=np.concatenate([np.asarray(x, DTYPE).reshape(-1, 2) for x in get("lane_nodes")]),
        lane_dv=np.concatenate([np.asarray(x, DTYPE).reshape(-1, 2) for x in get("lane_dv")]),
        lane_batch=np.repeat(scene_id, n_lanes), lane_pre=lane_pre, lane_suc=lane_suc,
        lane_left=sparse.block_diag(get("lane_left"), format="csr"),
        lane_right=sparse.block_diag(get("lane_right"), format="csr"),
        da_nodes=np.concatenate(da_nodes), da_batch=np.repeat(scene_id, n_da), da_edges=da_edges,
        adaptor_index=index, demo_cells=np.stack(get("demo_cells")).astype(np.int64),
        demo_lengths=np.asarray(get("demo_length"), dtype=np.int64))


def check_batch(batch: Stage1Batch, config: Stage1Config):
    """Raise ValueError when the batch does not fit the config (feature sizes, grid, horizon)."""
    if batch.agent_features.ndim != 3 or batch.agent_features.shape[2] != config.agent_in:
        raise ValueError(f"stage 1: agent_features must be (N_a, T, agent_in = {config.agent_in}), got "
                         f"{batch.agent_features.shape}")
    if len(batch.lane_pre) != len(config.lane_dilations):
        raise ValueError(f"stage 1: the batch has {len(batch.lane_pre)} lane dilations, the config "
                         f"{len(config.lane_dilations)} ({config.lane_dilations})")
    if batch.adaptor_index.shape != (batch.n_scenes, config.fine_size, config.fine_size):
        raise ValueError(f"stage 1: adaptor_index must be (B, fine_size, fine_size) = ({batch.n_scenes}, "
                         f"{config.fine_size}, {config.fine_size}), got {batch.adaptor_index.shape}")
    if batch.demo_cells.shape != (batch.n_scenes, config.horizon, 2):
        raise ValueError(f"stage 1: demo_cells must be (B, horizon, 2) = ({batch.n_scenes}, {config.horizon}, "
                         f"2), got {batch.demo_cells.shape}")
    check_finite("agent_features", batch.agent_features)
    check_finite("lane_nodes", batch.lane_nodes)
    check_finite("da_nodes", batch.da_nodes)


# ---------------------------------------------------------------------------------- forward / backward

class Stage1Outputs(NamedTuple):
    """What ``stage1_forward`` returns (like ``decoder.Stage2Outputs``); ``stage1_backward`` takes a dict
    of gradients keyed by these field names (``OUTPUT_KEYS``)."""
    C_A: np.ndarray               # (N_a, F) fused agent features
    C_L: np.ndarray               # (N_l, F) fused lane features
    C_D: np.ndarray               # (N_d, F_d) fused DA features
    target_feature: np.ndarray    # (B, F) row of each scene's target agent in C_A
    C_fine: np.ndarray            # (B, F_d, H, W)
    C_coarse: np.ndarray          # (B, F_c, h, w)
    reward: np.ndarray            # (B, h, w) R
    goal_reward: np.ndarray       # (B, h, w) R_goal


class Stage1Cache(NamedTuple):
    agent: tuple
    lane: tuple
    drivable: tuple
    fusion: tuple
    adaptor: tuple
    reward: tuple
    target_rows: np.ndarray
    n_agents: int
    feature: int
    param_shapes: dict
    dtype: np.dtype       # compute dtype (Stage1Config.dtype); gradients come back in it


def stage1_forward(params, batch: Stage1Batch, config: Stage1Config = SMALL):
    """The whole encoder + reward head (Sec. 3.3, App. A.1): AgentNet, LaneConv and PointDA encoders ->
    fusion (Fig. 6) -> feature adaptor ``C_fine`` -> reward head ``(C_coarse, R, R_goal)``.
    Backward: ``stage1_backward``.

    Returns (Stage1Outputs, cache): ``C_A`` (N_a, F), ``C_L`` (N_l, F), ``C_D`` (N_d, F_d) (fused),
    ``target_feature`` (B, F) (row of each scene's target agent in C_A), ``C_fine`` (B, F_d, H, W),
    ``C_coarse`` (B, F_c, h, w), ``reward`` and ``goal_reward`` (B, h, w).
    """
    check_batch(batch, config)
    dt = np.dtype(config.dtype)                    # float64, or float32: parameters and features cast once
    params = cast_params(params, dt)
    batch = batch._replace(**{k: getattr(batch, k).astype(dt, copy=False) for k in
                              ("agent_features", "agent_positions", "lane_nodes", "lane_dv", "da_nodes")})
    relations = lane_relations(batch.lane_pre, batch.lane_suc, batch.lane_left, batch.lane_right,
                               len(batch.lane_nodes), dt)
    da_src, da_dst = check_edges(batch.da_edges, len(batch.da_nodes))
    # encoders (App. A.1): C_A = AgentNet(A), C_L = LaneConv(u), C_D = PointDA(V_d)
    A, agent = agent_encoder_forward(batch.agent_features, subparams(params, "agent"))
    L, lane = lane_encoder_forward(batch.lane_nodes, batch.lane_dv, relations, subparams(params, "lane"))
    D, drivable = da_encoder_forward(batch.da_nodes, batch.da_edges, subparams(params, "drivable"))
    # fusion (Fig. 6): A2L, L2L, D2L, L2D, D2D, L2A, A2A
    graph = build_fusion_graph(batch.agent_positions, batch.agent_batch, batch.lane_nodes, batch.lane_batch,
                               batch.da_nodes, batch.da_batch, relations, da_src, da_dst, config.radii)
    (A, L, D), fusion = fusion_forward(A, L, D, graph, subparams(params, "fusion"))
    # feature adaptor -> C_fine, reward head -> (C_coarse, R, R_goal) (Sec. 3.3)
    C_fine, adaptor = adaptor_forward(D, batch.adaptor_index)
    (C_coarse, reward, goal), head = reward_head_forward(C_fine, subparams(params, "reward"), config.reward_groups)
    check_finite("stage 1 reward", reward)
    check_finite("stage 1 goal_reward", goal)
    outputs = Stage1Outputs(C_A=A, C_L=L, C_D=D, target_feature=A[batch.target_rows], C_fine=C_fine,
                            C_coarse=C_coarse, reward=reward, goal_reward=goal)
    shapes = {k: np.shape(v) for k, v in params.items()}
    return outputs, Stage1Cache(agent, lane, drivable, fusion, adaptor, head, batch.target_rows,
                                len(A), A.shape[1], shapes, dt)


def stage1_backward(d_outputs, cache: Stage1Cache) -> dict:
    """Gradients of any subset of the outputs (missing keys = 0) -> grads with the keys of params.

    Reward head -> adaptor (scatter-add onto DA nodes) -> fusion (reverse order) -> the three encoders.
    """
    unknown = set(d_outputs) - set(OUTPUT_KEYS)
    if unknown:
        raise ValueError(f"stage1_backward: unknown output gradients {sorted(unknown)}; known: {OUTPUT_KEYS}")
    dt = cache.dtype
    d_outputs = {k: None if v is None else np.asarray(v, dtype=dt) for k, v in d_outputs.items()}
    get = d_outputs.get
    grads = {}
    dC_fine, g = reward_head_backward(get("C_coarse"), get("reward"), get("goal_reward"), cache.reward)
    accumulate(grads, g, "reward")
    if get("C_fine") is not None:            # stage 2 (or a caller) reads C_fine too
        dC_fine = dC_fine + get("C_fine")
    dD = adaptor_backward(dC_fine, cache.adaptor)
    if get("C_D") is not None:
        dD = dD + get("C_D")
    dA = get("C_A")
    if get("target_feature") is not None:
        dA = np.zeros((cache.n_agents, cache.feature), dt) if dA is None else np.array(dA, dt)
        dA[cache.target_rows] += get("target_feature")          # target rows are distinct
    dA, dL, dD, g = fusion_backward(dA, get("C_L"), dD, cache.fusion)
    accumulate(grads, g, "fusion")
    _, g = agent_encoder_backward(dA, cache.agent)
    accumulate(grads, g, "agent")
    accumulate(grads, lane_encoder_backward(dL, cache.lane), "lane")
    accumulate(grads, da_encoder_backward(dD, cache.drivable), "drivable")
    for k, shape in cache.param_shapes.items():               # parameters no path reached: zero grads
        if k not in grads:
            grads[k] = np.zeros(shape, dt)
    extra = set(grads) - set(cache.param_shapes)
    if extra:
        raise ValueError(f"stage1_backward: gradients for unknown parameters {sorted(extra)[:5]}")
    return grads
