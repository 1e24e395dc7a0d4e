"""Independent oracles for the MaxEnt core tests: brute-force plan enumeration and a torch twin.

Written as plainly as possible (Python loops, no shared code with goirl_ref.irl beyond MOVES/END), so
that agreement with the vectorised library means something.
"""
import numpy as np

from goirl_ref.irl import END, MOVES


def enumerate_plans(shape, start, horizon):
    """Every plan with 1..horizon states from ``start`` on an (H, W) grid, by depth-first search.

    Returns cells (P, horizon, 2) int64 padded with the final cell, lengths (P,) int64.
    """
    height, width = shape
    plans = []

    def extend(path):
        plans.append(list(path))
        if len(path) == horizon:
            return
        r, c = path[-1]
        for dr, dc in MOVES:
            nr, nc = r + int(dr), c + int(dc)
            if 0 <= nr < height and 0 <= nc < width:
                extend(path + [(nr, nc)])

    extend([tuple(int(x) for x in start)])
    cells = np.array([p + [p[-1]] * (horizon - len(p)) for p in plans], dtype=np.int64)
    lengths = np.array([len(p) for p in plans], dtype=np.int64)
    return cells, lengths


def plan_scores(reward, goal_reward, cells, lengths):
    """Eq. (2) score ``sum_{t<M} R(s_t) + R_goal(s_M)`` of plans on one (H, W) reward map."""
    scores = np.zeros(len(cells))
    for p, (plan, m) in enumerate(zip(cells, lengths)):
        scores[p] = sum(reward[r, c] for r, c in plan[:m - 1]) + goal_reward[plan[m - 1][0], plan[m - 1][1]]
    return scores


def policy_product(policy, cells, lengths, horizon):
    """Probability of each plan as the product of its policy entries (forced END at a full plan = 1).

    policy: (9, H, W) stationary or (T, 9, H, W) time-dependent, for one scenario.
    """
    probs = np.ones(len(cells))
    for p, (plan, m) in enumerate(zip(cells, lengths)):
        for t in range(m):
            pi = policy[t] if policy.ndim == 4 else policy
            r, c = plan[t]
            if t < m - 1:
                step = (plan[t + 1][0] - r, plan[t + 1][1] - c)
                a = [tuple(mv) for mv in MOVES.tolist()].index(step)
                probs[p] *= pi[a, r, c]
            elif m < horizon:
                probs[p] *= pi[END, r, c]
    return probs


def visitation_of_plans(cells, lengths, shape):
    """Per plan: moves taken from each cell (P, H, W) and one-hot of the final cell (P, H, W)."""
    moves = np.zeros((len(cells),) + tuple(shape))
    final = np.zeros((len(cells),) + tuple(shape))
    for p, (plan, m) in enumerate(zip(cells, lengths)):
        for r, c in plan[:m - 1]:
            moves[p, r, c] += 1
        final[p, plan[m - 1][0], plan[m - 1][1]] = 1
    return moves, final


def torch_value_iteration(torch, reward, goal_reward, n_iters, time_dependent):
    """Alg. 1 unrolled in torch (float64): returns lists of Q (B, 9, H, W) and V (B, H, W) per decision.

    Stationary: one (Q, V) pair (the last sweep). Time-dependent: index t = decision t (t = 0 first).
    """
    batch, height, width = reward.shape
    neg_inf = torch.full((batch, height, width), -float("inf"), dtype=torch.float64)

    def backup(v):
        padded = torch.nn.functional.pad(v, (1, 1, 1, 1), value=-float("inf"))
        moves = [reward + padded[:, 1 + dr:1 + dr + height, 1 + dc:1 + dc + width] for dr, dc in MOVES.tolist()]
        return torch.stack(moves + [goal_reward], dim=1)

    if not time_dependent:
        v = neg_inf
        for _ in range(n_iters):
            q = backup(v)
            v = torch.logsumexp(q, dim=1)
        return [q], [v]
    qs, vs = [None] * n_iters, [None] * n_iters
    v = neg_inf
    for t in range(n_iters - 1, -1, -1):
        q = backup(v)
        v = torch.logsumexp(q, dim=1)
        qs[t], vs[t] = q, v
    return qs, vs


def torch_plan_nll(torch, qs, vs, cells, lengths, horizon):
    """``-sum_t log pi_t(a_t|s_t)`` of (B, horizon, 2) demos (forced END at a full plan excluded)."""
    batch = cells.shape[0]
    moves = [tuple(mv) for mv in MOVES.tolist()]
    terms = []
    for b in range(batch):
        m = int(lengths[b])
        total = torch.zeros((), dtype=torch.float64)
        for t in range(m):
            if t == m - 1 and m == horizon:
                break
            q, v = (qs[t], vs[t]) if len(qs) > 1 else (qs[0], vs[0])
            r, c = int(cells[b, t, 0]), int(cells[b, t, 1])
            a = END if t == m - 1 else moves.index((int(cells[b, t + 1, 0]) - r, int(cells[b, t + 1, 1]) - c))
            total = total + q[b, a, r, c] - v[b, r, c]
        terms.append(-total)
    return torch.stack(terms)
