"""MaxEnt IRL core of GoIRL (Sec. 3.4, Alg. 1): grid MDP, soft value iteration, SVF, sampling, loss.

    mdp              MOVES, END, N_ACTIONS, the transition as precomputed shifts, input checks
    value_iteration  soft_value_iteration: Alg. 1 (stationary) and the exact time-dependent form
    svf              expected_svf: expected state visitation (forward pass) with the forcing rule
    sampling         sample_plans: L plans per scenario by inverse-CDF sampling
    quantize         quantize_trajectory, pad_plans: future trajectories -> demonstration plans
    maxent           maxent_nll (NLL + the MaxEnt gradient E[mu] - mu_D), plan_log_prob

Imports nothing of the project outside this package (``grid.py`` is shared with the scene code).
"""
from .grid import Grid
from .mdp import END, MOVES, N_ACTIONS, action_of_step, shift_maps
from .value_iteration import SoftValueIteration, soft_value_iteration
from .svf import expected_svf
from .sampling import sample_plans
from .quantize import pad_plans, quantize_trajectory
from .maxent import demo_visitation, maxent_nll, plan_log_prob

__all__ = [
    "Grid", "MOVES", "END", "N_ACTIONS", "action_of_step", "shift_maps",
    "SoftValueIteration", "soft_value_iteration", "expected_svf", "sample_plans",
    "quantize_trajectory", "pad_plans", "maxent_nll", "plan_log_prob", "demo_visitation",
]
