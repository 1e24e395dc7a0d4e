"""Stage 1 of GoIRL: the graph-oriented context encoder and the reward head (Sec. 3.3, App. A.1).

Data flow (each module one paper idea, each a pure ``*_forward`` / ``*_backward`` pair):

    agent.py     agent histories -> 1-D CNN + FPN (LaneGCN ActorNet)       -> C_A (N_a, F)
    lane.py      u_i = psi_1(dv_i) + psi_2(v_i); dilated LaneConv (Eq. 14) -> C_L (N_l, F)
    drivable.py  DA lattice -> PointDA blocks (PointNet-like, dilated)     -> C_D (N_d, F_d)
    fusion.py    A2L, L2L, D2L, L2D, D2D, L2A, A2A graph attention (Fig. 6)
    adaptor.py   nearest DA node per fine cell, zeros beyond 1 m           -> C_fine (B, F_d, H, W)
    reward.py    strided CNN -> C_coarse; 1x1 conv + logsigmoid            -> R, R_goal (B, h, w)
    stage1.py    config, parameter init, collate, whole forward / backward
                 (the MaxEnt loss and validation: ``goirl_ref.model``)
"""
from .stage1 import (  # noqa: F401
    Stage1Config, SMALL, PAPER, Stage1Batch, Stage1Outputs, init_stage1, collate, stage1_forward, stage1_backward,
    count_parameters,
)
