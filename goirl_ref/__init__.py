"""goirl-ref: a readable NumPy reference implementation of GoIRL.

GoIRL (Pei et al., ICML 2025) predicts multimodal trajectories with a graph-oriented context encoder,
a feature adaptor into grid space, grid MaxEnt inverse reinforcement learning, and a hierarchical
Bezier-curve decoder. Every equation of the paper is a small NumPy function with a hand-written
backward pass, checked against ``torch.autograd`` in float64 (see ``tests/``).

Sub-packages follow the data flow of the paper (nothing imports "upward"):

    nn       autograd-free ops, forward/backward pairs        (no project imports)
    irl      MaxEnt IRL core: value iteration, SVF, sampling  (Sec. 3.4, Alg. 1)
    scene    Scenario model, Argoverse 2 reader, synthetic intersections, preprocessing
    encoder  agent / lane / drivable-area encoders, fusion, feature adaptor, reward head (Sec. 3.3)
    decoder  plan encoder, Bezier GRU decoder, clustering, refinement (Sec. 3.5)
"""

__version__ = "0.1.0"
