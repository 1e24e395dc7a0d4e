# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
# ---

# %% [markdown]
# # 01 · MaxEnt IRL on a gridworld: recover a reward from demonstrations
#
# GoIRL's first stage (Sec. 3.4 of the paper) is grid MaxEnt inverse reinforcement learning: a network
# outputs a reward $\mathcal{R}(s)$ for every cell of a $25 \times 25$ grid, soft value iteration
# (Alg. 1) turns it into a policy $\pi(a|s)$, and the reward is trained so that the ground-truth
# futures, quantized into cell sequences, become likely plans. This notebook does the same with the
# network replaced by a plain table (one reward per cell), on a world whose true reward we know, so we
# can check what comes back: soft value iteration as a loop (1), a road with an obstacle and two exits
# and demonstrations from its MaxEnt policy (2), the MaxEnt gradient derived and checked (3), the reward
# recovered with Adam (4) and compared with the truth (5), and the paper's stationary approximation
# measured against the exact gradient (6). Equation numbers are the paper's: (2) the plan distribution
# $P(\tau) = \exp(\mathcal{R}(\tau)) / Z$, (3) the gradient
# $\nabla \mathcal{L}_\mathcal{D} = (\mu_\mathcal{D} - \mathbb{E}[\mu]) \nabla \mathcal{R}$, (4) the policy.

# %%
import os
import time

import matplotlib.pyplot as plt
import numpy as np

from goirl_ref.irl import (END, MOVES, N_ACTIONS, demo_visitation, expected_svf, maxent_nll,
                           plan_log_prob, sample_plans, soft_value_iteration)

FAST = os.environ.get("GOIRL_FAST", "") == "1"       # CI: small settings, < 30 s
N_DEMOS = 40 if FAST else 200                        # training demonstrations
N_HELD_OUT = 200 if FAST else 400                    # fresh demonstrations for evaluation
N_STEPS = 100 if FAST else 250                       # Adam steps
rng = np.random.default_rng(0)

# %% [markdown]
# ## 1. The MDP and soft value iteration
#
# States are grid cells $(row, col)$; rows follow $+y$, so every map below is drawn with
# `imshow(origin="lower")`. There are nine actions: the eight moves `MOVES` (d_row, d_col) and `END`, which
# stops the plan. A move that would leave the grid is not allowed (probability exactly 0).
#
# A plan $\tau = (s_1, \dots, s_M)$ takes moves from $s_1, \dots, s_{M-1}$ and ends at $s_M$. Its score
# is $\mathcal{R}(\tau) = \sum_{t<M} \mathcal{R}(s_t) + \mathcal{R}_{goal}(s_M)$: the paper's Eq. (2)
# with the goal reward (inferred by the network as well, "since the goal state set is unknown") paid
# where the plan stops. Plans hold at most $T$ states, the horizon.
#
# Alg. 1 computes the log partition function of these plans by dynamic programming. With
# $Q(s, \mathrm{END}) = \mathcal{R}_{goal}(s)$ and $Q(s, a) = \mathcal{R}(s) + V(\mathcal{T}(s, a))$:
#
# $$V \leftarrow -\infty; \quad \text{repeat } N \text{ times: } V(s) = \log \sum_a \exp Q(s, a);
# \qquad \pi(a|s) = \exp(Q(s,a) - V(s)). \tag{4}$$
#
# After $i$ sweeps, $\exp V_i(s) = \sum_{\tau: s_1 = s, M \le i} \exp \mathcal{R}(\tau)$: the first sweep
# gives $V_1 = \mathcal{R}_{goal}$ (only END is possible) and each further sweep either ends here or
# pays $\mathcal{R}(s)$ and continues from a neighbour with one state less to spend.
#
# The *exact* policy for a plan with $T - t$ states left at its $(t+1)$-th state uses $V_{T-t}$: it depends
# on time. The paper's Alg. 1 keeps the last sweep, $\pi = \exp(Q_N - V_N)$, for every step: the
# *stationary* approximation. `soft_value_iteration` returns either (`time_dependent=True`: `policy[t]`).
#
# Here is the algorithm cell by cell, as plainly as possible, next to the library's vectorised version:

# %%
def soft_value_iteration_loops(reward, goal_reward, n_iters):
    """Alg. 1 for one (H, W) scenario, cell by cell. Returns the stationary Q, V, pi and the
    time-dependent policies (pi_t for the t-th decision, t = 0 first)."""
    height, width = reward.shape
    v = np.full((height, width), -np.inf)                     # V <- -inf
    policies = []
    for _ in range(n_iters):
        q = np.full((N_ACTIONS, height, width), -np.inf)      # invalid moves stay at -inf
        for r in range(height):
            for c in range(width):
                q[END, r, c] = goal_reward[r, c]
                for a, (dr, dc) in enumerate(MOVES):
                    if 0 <= r + dr < height and 0 <= c + dc < width:
                        q[a, r, c] = reward[r, c] + v[r + dr, c + dc]
        v = np.logaddexp.reduce(q, axis=0)                    # V = log sum_a exp Q
        policies.append(np.exp(q - v))                        # pi after i sweeps
    return q, v, np.exp(q - v), policies[::-1]                # decision t uses V_{T-t}


print("MOVES (d_row, d_col):", MOVES.tolist(), "| END =", END, "| N_ACTIONS =", N_ACTIONS)
small_reward, small_goal = -rng.random((4, 5)), -2 * rng.random((4, 5))
q_loop, v_loop, pi_loop, pi_t_loop = soft_value_iteration_loops(small_reward, small_goal, 6)
stationary = soft_value_iteration(small_reward[None], small_goal[None], 6)
exact = soft_value_iteration(small_reward[None], small_goal[None], 6, time_dependent=True)
print("stationary: max |loops - library| policy", np.abs(pi_loop - stationary.policy[0]).max(),
      " V", np.abs(v_loop - stationary.v[0]).max())
print("time-dependent: max |loops - library| policy", np.abs(np.stack(pi_t_loop) - exact.policy[:, 0]).max())
assert np.allclose(q_loop, stationary.q[0], rtol=1e-13, atol=0)
assert np.allclose(pi_loop, stationary.policy[0], rtol=1e-12, atol=1e-300)
assert np.allclose(np.stack(pi_t_loop), exact.policy[:, 0], rtol=1e-12, atol=1e-300)

# %% [markdown]
# ## 2. A world with a known reward, and demonstrations
#
# A four-lane road runs left to right and forks into an upper and a lower branch; both branches leave
# the grid (the two exits). A block in the middle of the road must be driven around. The true rewards
# are $\le 0$ like the outputs of GoIRL's reward head (which ends in a `logsigmoid`): every step on the
# road costs 2.5, off-road 8, the obstacle 10; ending at an exit costs nothing, ending anywhere else 40.
# The per-step cost must exceed the log of the number of ways to continue (about $\log 6$ on the road),
# otherwise MaxEnt plans prefer to wander (many wandering plans outweigh a few direct ones).

# %%
H, W = 12, 20
HORIZON = 20                                  # states per plan; exits are 13 moves from the start
road, obstacle, exits = np.zeros((3, H, W), dtype=bool)
road[4:8, :14] = True                         # the main road, rows 4-7
road[:, 12:16] = True                         # the fork: a branch up and a branch down
obstacle[5:7, 6:8] = True
exits[[0, H - 1], 12:16] = True

true_reward = np.where(road, -2.5, -8.0)
true_reward[obstacle] = -10.0
true_goal = np.where(exits, 0.0, -40.0)
EXTENT = (-0.5, W - 0.5, -0.5, H - 0.5)       # cell (row, col) is centred at x = col, y = row


def show_map(ax, values, title, **kwargs):
    image = ax.imshow(values, origin="lower", extent=EXTENT, **kwargs)
    ax.set_title(title, fontsize=10)
    ax.set_xticks([]), ax.set_yticks([])
    plt.colorbar(image, ax=ax, fraction=0.03)


# %% [markdown]
# **Demonstrations from the true MaxEnt policy.** Each starts at a random lane of the road's left end and
# is sampled from the exact (time-dependent) policy of the true reward with `sample_plans`, the sampler
# GoIRL uses to draw its $L = 600$ plans. Every demonstration is its own scenario (batch row) with its
# own start cell. Below: the true reward, the true goal reward, and the demonstrations.

# %%
def broadcast(table, n):
    """One (H, W) table as the (n, H, W) batch maxent_nll and friends expect (a view, no copy)."""
    return np.broadcast_to(table, (n, H, W))


def sample_demos(n, rng):
    start = np.stack([rng.integers(4, 8, n), np.zeros(n, dtype=np.int64)], axis=1)
    policy = soft_value_iteration(true_reward[None], true_goal[None], HORIZON, time_dependent=True).policy
    cells, lengths = sample_plans(np.broadcast_to(policy, (HORIZON, n, N_ACTIONS, H, W)), start, HORIZON, 1, rng)
    return cells[:, 0], lengths[:, 0]


demo_cells, demo_lengths = sample_demos(N_DEMOS, rng)
held_out_cells, held_out_lengths = sample_demos(N_HELD_OUT, rng)
final = demo_cells[np.arange(N_DEMOS), demo_lengths - 1]
print(f"{N_DEMOS} demos, lengths {demo_lengths.min()}..{demo_lengths.max()}; "
      f"ending at the upper exit {np.mean(final[:, 0] == H - 1):.0%}, lower exit {np.mean(final[:, 0] == 0):.0%}")
assert exits[final[:, 0], final[:, 1]].mean() > 0.95


fig, axes = plt.subplots(1, 3, figsize=(16, 3.2))
show_map(axes[0], true_reward, "true reward R(s)", cmap="viridis")
show_map(axes[1], true_goal, "true goal reward R_goal(s)", cmap="viridis")
show_map(axes[2], true_reward, "true reward and the demonstrations", cmap="Greys_r")
for plan, m in zip(demo_cells, demo_lengths):                  # x = col, y = row
    axes[2].plot(plan[:m, 1], plan[:m, 0], color="#d62728", alpha=0.25, lw=1)

# %% [markdown]
# ## 3. The MaxEnt gradient, Eq. (3)
#
# Take one demonstration $\tau_D = (s_1, \dots, s_M)$ and the exact plan distribution of Eq. (2) over
# plans from $s_1$ with at most $T$ states:
#
# $$\log P(\tau_D) = \mathcal{R}(\tau_D) - \log Z(s_1), \qquad
# \log Z(s_1) = \log \sum_\tau \exp \mathcal{R}(\tau) = V_T(s_1).$$
#
# **First term.** $\mathcal{R}(\tau_D) = \sum_{t<M} \mathcal{R}(s_t) + \mathcal{R}_{goal}(s_M)$, so
# $\partial \mathcal{R}(\tau_D) / \partial \mathcal{R}(s) = \mu_\mathcal{D}(s)$, the number of moves the
# demonstration takes from $s$, and $\partial / \partial \mathcal{R}_{goal}(s) = [s_M = s]$.
#
# **Second term.** Differentiating a log-sum-exp gives the softmax weights:
# $$\frac{\partial \log Z}{\partial \mathcal{R}(s)} = \sum_\tau \frac{\exp \mathcal{R}(\tau)}{Z}
# \frac{\partial \mathcal{R}(\tau)}{\partial \mathcal{R}(s)} = \sum_\tau P(\tau)\, \mu_\tau(s) = \mathbb{E}[\mu(s)],$$
# the expected number of moves from $s$ (and $\mathbb{E}[\mu_{goal}(s)]$, the probability of ending at
# $s$, for the goal reward). Together, per demonstration,
#
# $$\frac{\partial (-\log P(\tau_D))}{\partial \mathcal{R}(s)} = \mathbb{E}[\mu(s)] - \mu_\mathcal{D}(s),
# \qquad \nabla_\theta \mathcal{L}_\mathcal{D} = \sum_s (\mu_\mathcal{D}(s) - \mathbb{E}[\mu(s)])
# \frac{\partial \mathcal{R}(s)}{\partial \theta}, \tag{3}$$
#
# which is the paper's Eq. (3); for a reward table $\partial \mathcal{R}(s) / \partial \theta$ is the
# identity, for GoIRL it is the backward pass of the reward network.
#
# **Where $\mathbb{E}[\mu]$ comes from.** Backpropagating through the value iteration gives it directly.
# In $V_t(s) = \log \sum_a \exp Q_t(s,a)$ the derivative $\partial V_t(s) / \partial Q_t(s, a)$ is
# $\pi_t(a|s)$, and $Q_t(s,a) = \mathcal{R}(s) + V_{t+1}(\mathcal{T}(s,a))$ passes the adjoint on unchanged.
# Starting with adjoint 1 at $V_T(s_1)$, the adjoint of $V$ after $t$ decisions is
# $D_t(s') = \sum_{s, a: \mathcal{T}(s,a) = s'} D_{t-1}(s)\, \pi_{t-1}(a|s)$ — the probability of being
# at $s'$ after $t$ moves — and $\mathcal{R}(s)$ collects $\sum_t D_t(s) (1 - \pi_t(\mathrm{END}|s))$.
# That is the forward visitation pass of `expected_svf` (Ziebart et al. 2008, Alg. 1): MaxEnt IRL's
# "forward pass" *is* the reverse-mode derivative of soft value iteration, so no autograd is needed.
# A plan that reaches $T$ states must end; `expected_svf` forces the remaining mass to END there.
#
# `maxent_nll` returns the NLL and exactly this gradient. We check it against $\mathbb{E}[\mu] - \mu_\mathcal{D}$
# from `expected_svf` and `demo_visitation`, then against central differences of the NLL (to 1e-6; the
# test suite checks it against torch autograd through the unrolled value iteration, at rtol 1e-10).

# %%
def central_difference(fn, table, index, step=1e-5):
    """One entry of the gradient of fn at table: (fn(table + step e_index) - fn(table - step e_index)) / 2 step."""
    up, down = table.copy(), table.copy()
    up[index] += step
    down[index] -= step
    return (fn(up) - fn(down)) / (2 * step)


def nll_and_grads(reward_table, goal_table, cells, lengths, time_dependent=True):
    """Mean NLL over demos and its gradient w.r.t. the shared (H, W) tables (mean of per-demo rows)."""
    n = len(cells)
    nll, d_reward, d_goal = maxent_nll(broadcast(reward_table, n), broadcast(goal_table, n), cells, lengths,
                                       HORIZON, HORIZON, time_dependent=time_dependent)
    return nll.mean(), d_reward.mean(axis=0), d_goal.mean(axis=0)


check_cells, check_lengths = demo_cells[:8], demo_lengths[:8]
reward_0, goal_0 = np.full((H, W), -2.0), np.full((H, W), -20.0)     # the starting guess below
_, d_reward, d_goal = nll_and_grads(reward_0, goal_0, check_cells, check_lengths)

policy_0 = soft_value_iteration(broadcast(reward_0, 8), broadcast(goal_0, 8), HORIZON, time_dependent=True).policy
svf, goal_svf = expected_svf(policy_0, check_cells[:, 0], HORIZON)
mu_demo, mu_demo_goal = demo_visitation(check_cells, check_lengths, (H, W))     # E[mu] - mu_D by hand:
assert np.allclose(d_reward, (svf - mu_demo).mean(axis=0), rtol=1e-12, atol=1e-15)
assert np.allclose(d_goal, (goal_svf - mu_demo_goal).mean(axis=0), rtol=1e-12, atol=1e-15)

for r, c in [(5, 0), (4, 3), (7, 9), (8, 13), (11, 14), (0, 13)]:
    fd_reward = central_difference(                  # at a few cells on the demonstrations' way
        lambda t: nll_and_grads(t, goal_0, check_cells, check_lengths)[0], reward_0, (r, c))
    fd_goal = central_difference(lambda t: nll_and_grads(reward_0, t, check_cells, check_lengths)[0], goal_0, (r, c))
    print(f"cell {(r, c)}: dR  {d_reward[r, c]: .8f} vs FD {fd_reward: .8f}   "
          f"dR_goal {d_goal[r, c]: .3e} vs FD {fd_goal: .3e}")
    assert abs(d_reward[r, c] - fd_reward) <= 1e-6 * max(abs(fd_reward), 1e-3)
    assert abs(d_goal[r, c] - fd_goal) <= 1e-6 * max(abs(fd_goal), 1e-3)

# %% [markdown]
# ## 4. Recovering the reward
#
# The unknowns are two $12 \times 20$ tables, $\mathcal{R}$ and $\mathcal{R}_{goal}$, shared by all
# demonstrations. We start from a flat guess (every cell $-2$, every goal $-20$) and minimise the mean NLL
# of the training demonstrations with Adam, written out below (the exact, time-dependent objective,
# whose gradient is exact).

# %%
def adam_fit(time_dependent, n_steps, lr=0.2, betas=(0.9, 0.999), eps=1e-8):
    """Adam on the mean NLL of the training demos from the flat start: (R table, R_goal table, NLL curve)."""
    tables, curve = [reward_0.copy(), goal_0.copy()], []
    first, second = [np.zeros((H, W)) for _ in tables], [np.zeros((H, W)) for _ in tables]
    for k in range(1, n_steps + 1):
        nll, d_reward, d_goal = nll_and_grads(*tables, demo_cells, demo_lengths, time_dependent)
        curve.append(nll)
        for table, grad, m, v in zip(tables, (d_reward, d_goal), first, second):
            m[:] = betas[0] * m + (1 - betas[0]) * grad                 # first and second moment
            v[:] = betas[1] * v + (1 - betas[1]) * grad ** 2
            table -= lr * (m / (1 - betas[0] ** k)) / (np.sqrt(v / (1 - betas[1] ** k)) + eps)   # bias-corrected
    return tables[0], tables[1], np.array(curve)


t0 = time.perf_counter()
learned_reward, learned_goal, curve = adam_fit(True, N_STEPS)
print(f"{N_STEPS} Adam steps in {time.perf_counter() - t0:.1f} s; mean NLL of the demos {curve[0]:.2f} -> "
      f"{curve[-1]:.2f} (at the true reward: {nll_and_grads(true_reward, true_goal, demo_cells, demo_lengths)[0]:.2f})")

# %% [markdown]
# ## 5. What came back
#
# **Reward maps** (colour scale clipped). The learned reward reproduces the road, the fork and the
# obstacle, and the goal reward singles out the exits (only differences matter: the goal map may shift).
# Cells no demonstration visits only ever receive the push-down part of the gradient
# ($\mathbb{E}[\mu] > 0 = \mu_\mathcal{D}$) and sink while the policy still sends some mass there;
# cells no plan can reach within the horizon (the far right) get no gradient and keep the starting
# value. A table cannot generalise to such cells; GoIRL's reward network does, through the features it
# shares between cells. **Policies** (bottom row): the arrow is each cell's expected first move
# $\sum_a \pi(a|s)\,(d_{col}, d_{row})$, its colour the probability of not stopping, $1 - \pi(\mathrm{END}|s)$.

# %%
def draw_policy(ax, policy, background, title):
    steps = np.concatenate([MOVES, [[0, 0]]]).astype(float)       # END does not move
    mean_move = np.einsum("ahw,ad->hwd", policy, steps)           # H, W, (d_row, d_col)
    rows, cols = np.mgrid[0:H, 0:W]
    show_map(ax, background, title, cmap="Greys_r", vmin=-10, vmax=0)
    ax.quiver(cols, rows, mean_move[..., 1], mean_move[..., 0], 1 - policy[END], cmap="autumn",
              angles="xy", scale_units="xy", scale=1.2, width=0.004)


true_policy = soft_value_iteration(true_reward[None], true_goal[None], HORIZON, time_dependent=True).policy[:, 0]
learned_policy = soft_value_iteration(learned_reward[None], learned_goal[None], HORIZON,
                                      time_dependent=True).policy[:, 0]
fig, axes = plt.subplots(3, 2, figsize=(11, 9.3))
for row, (true, learned, name, low) in enumerate(((true_reward, learned_reward, "R", -10),
                                                  (true_goal, learned_goal, "R_goal", -40))):
    show_map(axes[row, 0], true, f"true {name}", cmap="viridis", vmin=low, vmax=0)
    show_map(axes[row, 1], learned, f"learned {name}", cmap="viridis", vmin=low, vmax=0)
draw_policy(axes[2, 0], true_policy[0], true_reward, "true policy (first decision)")
draw_policy(axes[2, 1], learned_policy[0], np.maximum(learned_reward, -10), "learned policy (first decision)")
plt.tight_layout()

# %% [markdown]
# **Visitation.** Under the learned reward, the expected visitation $\mathbb{E}[\mu]$ of the training
# starts matches the demonstrations' $\mu_\mathcal{D}$: at the optimum of Eq. (3) the two are equal.
# **Likelihood.** The learned policy explains the training demonstrations at least as well as the true one
# (it is their maximum-likelihood fit, so it can even do slightly better), and fresh demonstrations almost
# as well; the gap on fresh ones shrinks with more training data.

# %%
svf_learned, _ = expected_svf(np.broadcast_to(learned_policy[:, None], (HORIZON, N_DEMOS, N_ACTIONS, H, W)),
                              demo_cells[:, 0], HORIZON)
mu_d, e_mu = demo_visitation(demo_cells, demo_lengths, (H, W))[0].mean(axis=0), svf_learned.mean(axis=0)
fig, axes = plt.subplots(1, 3, figsize=(15, 3.2))
show_map(axes[0], mu_d, "demo visitation mu_D", cmap="magma", vmin=0, vmax=mu_d.max())
show_map(axes[1], e_mu, "expected visitation E[mu], learned", cmap="magma", vmin=0, vmax=mu_d.max())
show_map(axes[2], e_mu - mu_d, "E[mu] - mu_D", cmap="RdBu_r", vmin=-0.2 * mu_d.max(), vmax=0.2 * mu_d.max())
gap = np.abs(e_mu - mu_d).sum() / mu_d.sum()
print(f"visitation mismatch sum|E[mu] - mu_D| / sum mu_D = {gap:.3f}")
assert gap < 0.1


def mean_nll(reward_table, goal_table, cells, lengths):
    vi = soft_value_iteration(reward_table[None], goal_table[None], HORIZON, time_dependent=True)
    return -plan_log_prob(vi, cells[None], lengths[None], HORIZON).mean()


tables = {"true": (true_reward, true_goal), "learned": (learned_reward, learned_goal)}
train = {name: mean_nll(*t, demo_cells, demo_lengths) for name, t in tables.items()}
fresh = {name: mean_nll(*t, held_out_cells, held_out_lengths) for name, t in tables.items()}
for name, nlls in (("training demos", train), ("fresh demos", fresh)):
    print(f"{name}: NLL true {nlls['true']:.3f}, learned {nlls['learned']:.3f} "
          f"({nlls['learned'] / nlls['true'] - 1:+.1%})")
assert train["learned"] <= 1.03 * train["true"]
assert fresh["learned"] <= (1.15 if FAST else 1.05) * fresh["true"]

# %% [markdown]
# ## 6. The paper's stationary policy: how far is its gradient from exact?
#
# Alg. 1 returns one policy and the paper uses $\mathbb{E}[\mu] - \mu_\mathcal{D}$ with the visitation of
# that stationary policy. But it defines a *different* plan distribution (every decision plans as if $N$
# states were still ahead): $P_{stat}(\tau) = \prod_t \pi(a_t|s_t) \neq \exp(\mathcal{R}(\tau)) / Z$, the
# telescoping behind Eq. (3) breaks, and $\mathbb{E}_{stat}[\mu] - \mu_\mathcal{D}$ is not the derivative
# of $-\log P_{stat}(\tau_D)$ (the stationary NLL `maxent_nll` reports). We measure the difference with
# central differences of the stationary NLL over every cell (4 demonstrations keep it quick), and
# against the exact objective's gradient.

# %%
def central_differences(fn, table):
    """The whole gradient of fn at table by central differences: every cell, two evaluations each."""
    return np.array([central_difference(fn, table, index) for index in np.ndindex(table.shape)]).reshape(table.shape)


def compare(a, b):
    """(relative difference |a - b| / |b|, cosine of a and b)."""
    norm_a, norm_b = np.linalg.norm(a), np.linalg.norm(b)
    return np.linalg.norm(a - b) / norm_b, float(a.ravel() @ b.ravel()) / (norm_a * norm_b)


few_cells, few_lengths = demo_cells[:4], demo_lengths[:4]
points = {"flat start": (reward_0, goal_0), "true": (true_reward, true_goal),
          "learned": (learned_reward, learned_goal)}
comparison = {}
for name, (reward_here, goal_here) in points.items():
    _, paper_r, paper_g = nll_and_grads(reward_here, goal_here, few_cells, few_lengths, time_dependent=False)
    fd_r = central_differences(lambda t: nll_and_grads(t, goal_here, few_cells, few_lengths, False)[0], reward_here)
    fd_g = central_differences(lambda t: nll_and_grads(reward_here, t, few_cells, few_lengths, False)[0], goal_here)
    _, exact_r, exact_g = nll_and_grads(reward_here, goal_here, few_cells, few_lengths, time_dependent=True)
    paper = np.concatenate([paper_r, paper_g])
    comparison[name] = compare(paper, np.concatenate([fd_r, fd_g]))       # vs the stationary NLL's true gradient
    to_exact = compare(paper, np.concatenate([exact_r, exact_g]))         # vs the exact objective's gradient
    print(f"at the {name:10s} reward: paper vs exact gradient of the stationary NLL: relative difference "
          f"{comparison[name][0]:.3f}, cosine {comparison[name][1]:+.3f} | paper vs the exact objective's "
          f"gradient: {to_exact[0]:.3f}, cosine {to_exact[1]:+.3f}")
for name in ("flat start", "true"):
    assert comparison[name][0] > 0.01          # a real approximation, not round-off ...
    assert comparison[name][1] > 0.5           # ... that still points downhill at a generic reward

# %% [markdown]
# Away from a fit (the flat start, the true reward) the paper's gradient is off by 20-30 % in norm but
# points the same way. At the fitted table both gradients are small and made of what the two models
# disagree on (the stationary policy plans for $N$ states at every step, so it prefers longer plans), and
# the agreement depends on the data: close with the full settings, a cosine of about 0.4 with the small
# CI settings (40 demonstrations, an overfitted table). Does the bias matter for learning? Train the
# same table with the paper's gradient and compare on fresh demonstrations under the exact model:

# %%
stat_reward, stat_goal, stat_curve = adam_fit(False, N_STEPS)
fresh["stationary-trained"] = mean_nll(stat_reward, stat_goal, held_out_cells, held_out_lengths)
for name, value in fresh.items():
    print(f"  fresh-demo NLL, {name:18s} {value:.3f} ({value / fresh['true'] - 1:+.1%})")
assert fresh["stationary-trained"] <= (1.15 if FAST else 1.05) * fresh["true"]

# %% [markdown]
# ## Take-aways
#
# * Soft value iteration is a log-sum-exp dynamic program over plans; `V_T(s_1)` is $\log Z$ of Eq. (2).
# * The MaxEnt gradient $\mathbb{E}[\mu] - \mu_\mathcal{D}$ is its reverse-mode derivative, computed by the
#   forward visitation pass: exact for the time-dependent policy, an approximation (that still trains)
#   for the paper's stationary one.
# * A per-cell table says nothing about cells no demonstration visits: that is what GoIRL's reward network is for.
