"""The agent feature ``h_0`` trained in stage 2: L2A + A2A on stage-1 features held fixed.

In the fusion of Fig. 6 the last two steps, L2A (agents attend to lanes) and A2A (agents attend to each
other), feed only the agent features; nothing the reward depends on reads them, so the MaxEnt loss of
stage 1 gives them exactly zero gradient. The decoder's ``h_0`` is a projection of the fused target
agent, so with the two stages trained as the paper lists them GoIRL would decode from a *random*
feature of its agent. Here stage 2 trains those two steps (``Stage2Config.train_agent_fusion``) while
everything they read stays fixed: the agent-encoder output ``A`` and the fused lanes ``L`` of each
scene are kept from the stage-1 pass (``agent_contexts``), and each stage-2 step re-runs

    A' = A2A(L2A(A, L)),        agent_feature = A'[target]       (``encoder.fusion.agent_fusion_forward``)

over the scenes of its batch, with the radii of ``Stage1Config`` (6 m L2A, 100 m A2A). Backward:
``agent_fusion_backward`` gives the parameter gradients; the gradients into ``A`` and ``L`` are
dropped (stage 1 is frozen). With the stage-1 weights the result equals stage 1's ``target_feature``
(up to the last bits, which depend on the batch mates): tested.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from goirl_ref.encoder.agent import agent_encoder_forward
from goirl_ref.encoder.fusion import (AGENT_FUSION_STEPS, FusionGraph, agent_fusion_backward, agent_fusion_forward,
                                      radius_edges)
from goirl_ref.nn import DTYPE, subparams


class AgentContext(NamedTuple):
    """What L2A + A2A read in one scene (agent frame), fixed after stage 1."""
    agents: np.ndarray           # (n_a, F) agent-encoder output C_A (before fusion)
    agent_positions: np.ndarray  # (n_a, 2)
    lanes: np.ndarray            # (n_l, F) fused lane features (after D2L)
    lane_positions: np.ndarray   # (n_l, 2)
    target: int                  # row of the target (focal) agent


class AgentFusionCache(NamedTuple):
    caches: dict
    n_agents: int
    target_rows: np.ndarray


def agent_contexts(params1, batch, outputs) -> list:
    """Per-scene ``AgentContext`` of a stage-1 batch (``encoder.collate``) and its ``stage1_forward``
    outputs: the agent encoder is re-run (cheap, deterministic) since the fused ``C_A`` is past L2A."""
    agents, _ = agent_encoder_forward(batch.agent_features, subparams(params1, "agent"))
    out = []
    for b in range(batch.n_scenes):
        rows_a = np.flatnonzero(batch.agent_batch == b)
        rows_l = np.flatnonzero(batch.lane_batch == b)
        out.append(AgentContext(agents[rows_a], batch.agent_positions[rows_a], outputs.C_L[rows_l],
                                batch.lane_nodes[rows_l], int(batch.target_rows[b] - rows_a[0])))
    return out


def agent_fusion_params(params1) -> dict:
    """The stage-1 weights of L2A and A2A (``fusion.l2a.*``, ``fusion.a2a.*``), keyed ``l2a.*``, ``a2a.*``:
    the start of their stage-2 training."""
    return {k: v.copy() for step in AGENT_FUSION_STEPS for k, v in
            ((f"{step}.{name}", value) for name, value in subparams(params1, f"fusion.{step}").items())}


def agent_feature_forward(params, contexts, radius_l2a, radius_a2a):
    """``A2A(L2A(A, L))[target]`` for the B scenes of ``contexts``.

    Inputs: params (``agent_fusion_params`` keys), contexts (B ``AgentContext``), radii in metres.
    Returns: (agent_feature (B, F), AgentFusionCache).
    """
    if not contexts:
        raise ValueError("agent_feature_forward: no scenes")
    agents = np.concatenate([c.agents for c in contexts]).astype(DTYPE, copy=False)
    lanes = np.concatenate([c.lanes for c in contexts]).astype(DTYPE, copy=False)
    a_pos = np.concatenate([c.agent_positions for c in contexts])
    l_pos = np.concatenate([c.lane_positions for c in contexts])
    a_batch = np.repeat(np.arange(len(contexts)), [len(c.agents) for c in contexts])
    l_batch = np.repeat(np.arange(len(contexts)), [len(c.lanes) for c in contexts])
    offsets = np.concatenate([[0], np.cumsum([len(c.agents) for c in contexts])[:-1]])
    target_rows = offsets + np.array([c.target for c in contexts])
    edges = {"l2a": radius_edges(a_pos, a_batch, l_pos, l_batch, radius_l2a),
             "a2a": radius_edges(a_pos, a_batch, a_pos, a_batch, radius_a2a)}
    graph = FusionGraph(a_pos, l_pos, np.zeros((0, 2)), None, None, None, edges)
    fused, caches = agent_fusion_forward(agents, lanes, graph, params)
    return fused[target_rows], AgentFusionCache(caches, len(agents), target_rows)


def agent_feature_backward(d_agent_feature, cache: AgentFusionCache) -> dict:
    """d agent_feature (B, F) -> gradients of the L2A / A2A parameters (``l2a.*``, ``a2a.*``); the
    gradients into the fixed stage-1 features are dropped."""
    d_agent_feature = np.asarray(d_agent_feature, dtype=DTYPE)
    d_fused = np.zeros((cache.n_agents, d_agent_feature.shape[1]), DTYPE)
    d_fused[cache.target_rows] = d_agent_feature                      # target rows are distinct
    _, _, grads = agent_fusion_backward(d_fused, cache.caches)
    return grads
