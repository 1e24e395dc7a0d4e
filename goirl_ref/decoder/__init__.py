"""Stage 2 of GoIRL: the hierarchical multimodal trajectory decoder (Sec. 3.5-3.6).

    bezier        Eq. (8)-(9) Bernstein basis, Bezier curve forward / backward
    bilinear      bilinear sampling of a grid map at metric points (refinement gather)
    plan_encoder  Eq. (5) state embeddings along a plan + masked BiGRU -> E(tau)
    proposal      Eq. (6)-(7) GRU + soft attention -> control points -> proposals
    cluster       K-means over the L proposals -> K modes (cluster means), P_mcmc
    refine        offsets + P_cls (Eq. 10), probability fusion (Eq. 11)
    loss          Eq. (12) WTA loss: Huber on the winner + hinge on P_cls (Sec. 3.6), shared with BC
    stage2        config, parameters, forward / backward
    inference     predict / stage2_predict: the prediction forward (no backward caches; float32 on the live rows)
"""
from goirl_ref.decoder.bezier import bernstein_basis, bezier_times, bezier_forward, bezier_backward  # noqa: F401
from goirl_ref.decoder.bilinear import bilinear_sample_forward, bilinear_sample_backward  # noqa: F401
from goirl_ref.decoder.plan_encoder import (  # noqa: F401
    init_plan_encoder, plan_encoder_forward, plan_encoder_backward, plan_mask,
)
from goirl_ref.decoder.proposal import init_proposal, proposal_forward, proposal_backward, n_points_of  # noqa: F401
from goirl_ref.decoder.cluster import (  # noqa: F401
    kmeans_assign, cluster_mean_forward, cluster_mean_backward, membership_weights,
)
from goirl_ref.decoder.refine import (  # noqa: F401
    init_refine, refine_forward, refine_backward, fuse_probabilities_forward, fuse_probabilities_backward,
)
from goirl_ref.decoder.stage2 import (  # noqa: F401
    Stage2Config, Stage2Inputs, Stage2Outputs, init_stage2, check_inputs, stage2_forward, stage2_backward,
    stage2_loss,
)
from goirl_ref.decoder.loss import wta_loss, stage2_loss_from_outputs  # noqa: F401
from goirl_ref.decoder.inference import predict, stage2_predict  # noqa: F401
