"""A torch twin of stage 1 (encoders, fusion, adaptor, reward head, value iteration, MaxEnt NLL).

Built from the same flat parameter dict as ``goirl_ref.encoder.init_stage1`` (numpy arrays become
float64 leaf tensors), re-implemented with torch's own ops (``F.conv1d``, ``F.conv2d``,
``F.interpolate``, ``F.layer_norm``, ``F.group_norm``, ``index_add``, ``scatter_reduce``); sparse
adjacency products as edge-list ``index_add``; fusion edges from ``torch.cdist`` (not cKDTree); value
iteration unrolled and differentiated by autograd. Nothing here calls the NumPy forward code; only the
``MOVES`` order (API) and the config are shared.

Every block function takes ``torch`` explicitly so test modules never import torch at top level.
"""
import math

import numpy as np

from goirl_ref.irl import MOVES


def to_torch(params, torch):
    """numpy dict -> dict of float64 leaf tensors with requires_grad."""
    return {k: torch.tensor(np.asarray(v), dtype=torch.float64, requires_grad=True) for k, v in params.items()}


def sub(P, prefix):
    head = prefix + "."
    return {k[len(head):]: v for k, v in P.items() if k.startswith(head)}


def n_indexed(P, prefix):
    ids = {int(k.split(".")[1]) for k in P if k.startswith(prefix + ".")}
    return max(ids) + 1 if ids else 0


# ------------------------------------------------------------------------------------- blocks

def mlp(x, P, torch):
    F = torch.nn.functional
    h = F.linear(x, P["0.weight"], P["0.bias"])
    if "norm.weight" in P:
        h = F.layer_norm(h, (h.shape[-1],), P["norm.weight"], P["norm.bias"], eps=1e-5)
    h = F.relu(h)
    return F.linear(h, P["1.weight"], P["1.bias"])


def layer_norm(x, P, torch):
    return torch.nn.functional.layer_norm(x, (x.shape[-1],), P["weight"], P["bias"], eps=1e-5)


def res1d(x, P, stride, torch):
    F = torch.nn.functional
    h = F.conv1d(x, P["conv1.weight"], stride=stride, padding=1)
    h = F.relu(F.group_norm(h, 1, P["bn1.weight"], P["bn1.bias"], eps=1e-5))
    h = F.conv1d(h, P["conv2.weight"], padding=1)
    h = F.group_norm(h, 1, P["bn2.weight"], P["bn2.bias"], eps=1e-5)
    s = x
    if "downsample.0.weight" in P:
        s = F.conv1d(x, P["downsample.0.weight"], stride=stride)
        s = F.group_norm(s, 1, P["downsample.1.weight"], P["downsample.1.bias"], eps=1e-5)
    return F.relu(h + s)


def agent_encoder(features, P, torch):
    F = torch.nn.functional
    n_scales = n_indexed(P, "groups")
    n_blocks = max(int(k.split(".")[2]) for k in P if k.startswith("groups.")) + 1
    x = features.permute(0, 2, 1)
    pad = (-x.shape[2]) % (2 ** (n_scales - 1))
    x = F.pad(x, (pad, 0))
    outs = []
    for s in range(n_scales):
        for j in range(n_blocks):
            x = res1d(x, sub(P, f"groups.{s}.{j}"), 2 if (s > 0 and j == 0) else 1, torch)
        outs.append(x)
    lat = [F.group_norm(F.conv1d(outs[s], P[f"lateral.{s}.conv.weight"]), 1, P[f"lateral.{s}.norm.weight"],
                        P[f"lateral.{s}.norm.bias"], eps=1e-5) for s in range(n_scales)]
    p = lat[-1]
    for s in range(n_scales - 2, -1, -1):
        p = F.interpolate(p, scale_factor=2, mode="linear", align_corners=False) + lat[s]
    return res1d(p, sub(P, "output"), 1, torch)[:, :, -1]


def spmm(matrix, U, torch):
    """scipy sparse (N, M) @ U (M, F) as an edge-list index_add."""
    coo = matrix.tocoo()
    rows, cols = torch.tensor(coo.row, dtype=torch.long), torch.tensor(coo.col, dtype=torch.long)
    data = torch.tensor(coo.data, dtype=torch.float64)
    return torch.zeros(matrix.shape[0], U.shape[1], dtype=torch.float64).index_add(0, rows, U[cols] * data[:, None])


def laneconv(U, relations, P, torch):
    F = torch.nn.functional
    t = F.linear(U, P["ctr.weight"])
    for name, m in relations:
        t = t + F.linear(spmm(m, U, torch), P[f"{name}.weight"])
    t = F.relu(layer_norm(t, sub(P, "norm"), torch))
    t = layer_norm(F.linear(t, P["ctr2.weight"]), sub(P, "ctr2_norm"), torch)
    return F.relu(t + U)


def laneconv_stack(U, relations, P, torch):
    for i in range(n_indexed(P, "layers")):
        U = laneconv(U, relations, sub(P, f"layers.{i}"), torch)
    return U


def lane_encoder(nodes, dv, relations, P, torch):
    U = mlp(dv, sub(P, "psi_dv"), torch) + mlp(nodes, sub(P, "psi_v"), torch)
    return laneconv_stack(U, relations, P, torch)


def pointda(f, pos, src, dst, P, torch):
    F = torch.nn.functional
    m = mlp(torch.cat([pos[src] - pos[dst], f[src]], dim=1), sub(P, "neighbor"), torch)
    pooled = torch.zeros(f.shape, dtype=torch.float64).scatter_reduce(
        0, dst[:, None].expand(-1, f.shape[1]), m, reduce="amax", include_self=False)
    return F.relu(f + mlp(torch.cat([f, pooled], dim=1), sub(P, "fuse"), torch))


def pointda_stack(f, pos, src, dst, P, torch):
    for b in range(n_indexed(P, "blocks")):
        f = pointda(f, pos, src, dst, sub(P, f"blocks.{b}"), torch)
    return f


def da_encoder(pos, src, dst, P, torch):
    return pointda_stack(mlp(pos, sub(P, "input"), torch), pos, src, dst, P, torch)


def segment_softmax(scores, segment, n, torch):
    shift = torch.full((n,), -math.inf, dtype=torch.float64).scatter_reduce(
        0, segment, scores.detach(), reduce="amax", include_self=True)
    e = torch.exp(scores - shift[segment])
    return e / torch.zeros(n, dtype=torch.float64).index_add(0, segment, e)[segment]


def attention(h, target_pos, g, source_pos, src, dst, P, torch):
    F = torch.nn.functional
    e = mlp(source_pos[src] - target_pos[dst], sub(P, "dist"), torch)
    q = F.linear(h, P["query.weight"], P["query.bias"])
    k = F.linear(g, P["key.weight"])[src] + e
    v = F.linear(g, P["value.weight"], P["value.bias"])[src] + e
    alpha = segment_softmax((q[dst] * k).sum(dim=1) / math.sqrt(q.shape[1]), dst, h.shape[0], torch)
    m = torch.zeros(h.shape[0], v.shape[1], dtype=torch.float64).index_add(0, dst, alpha[:, None] * v)
    t = F.linear(h, P["skip.weight"]) + F.linear(m, P["message.weight"])
    t = F.relu(layer_norm(t, sub(P, "norm"), torch))
    t = layer_norm(F.linear(t, P["linear.weight"]), sub(P, "linear_norm"), torch)
    return F.relu(t + h)


def attention_stack(h, target_pos, g, source_pos, edges, P, torch, self_attention=False):
    src, dst = edges
    for i in range(n_indexed(P, "layers")):
        h = attention(h, target_pos, h if self_attention else g, source_pos, src, dst, sub(P, f"layers.{i}"), torch)
    return h


def cdist_edges(dst_pos, dst_batch, src_pos, src_batch, radius, torch):
    """(src, dst) long tensors of same-scene pairs within ``radius`` (torch.cdist, brute force)."""
    if len(dst_pos) == 0 or len(src_pos) == 0:
        return torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long)
    d = torch.cdist(torch.tensor(dst_pos), torch.tensor(src_pos))
    same = torch.tensor(np.asarray(dst_batch))[:, None] == torch.tensor(np.asarray(src_batch))[None, :]
    dst, src = torch.nonzero((d <= radius) & same, as_tuple=True)
    return src, dst


# -------------------------------------------------------------------------------------- stage 1

def relations_of(batch):
    return ([(f"pre.{k}", m) for k, m in enumerate(batch.lane_pre)]
            + [(f"suc.{k}", m) for k, m in enumerate(batch.lane_suc)]
            + [("left", batch.lane_left), ("right", batch.lane_right)])


def stage1_forward(P, batch, config, torch, edges=None):
    """Outputs dict with the keys of ``goirl_ref.encoder.stage1_forward``.

    ``edges``: optional dict step -> (src, dst) int arrays for a2l, d2l, l2d, l2a, a2a (the benchmark
    passes the cKDTree edges so both sides pay the same graph construction); default: ``torch.cdist``.
    """
    F = torch.nn.functional
    T = lambda a: torch.tensor(np.asarray(a), dtype=torch.float64)   # noqa: E731
    rel = relations_of(batch)
    pa, pl, pd = T(batch.agent_positions), T(batch.lane_nodes), T(batch.da_nodes)
    da_src = torch.tensor(batch.da_edges[0], dtype=torch.long)
    da_dst = torch.tensor(batch.da_edges[1], dtype=torch.long)
    A = agent_encoder(T(batch.agent_features), sub(P, "agent"), torch)
    L = lane_encoder(pl, T(batch.lane_dv), rel, sub(P, "lane"), torch)
    D = da_encoder(pd, da_src, da_dst, sub(P, "drivable"), torch)
    sets = {"a": (batch.agent_positions, batch.agent_batch), "l": (batch.lane_nodes, batch.lane_batch),
            "d": (batch.da_nodes, batch.da_batch)}
    E = {}
    for step in ("a2l", "d2l", "l2d", "l2a", "a2a"):
        (sp, sb), (tp, tb) = sets[step[0]], sets[step[2]]
        if edges is None:
            E[step] = cdist_edges(tp, tb, sp, sb, config.radii[step], torch)
        else:
            E[step] = tuple(torch.from_numpy(np.asarray(e, dtype=np.int64)) for e in edges[step])
    fu = sub(P, "fusion")
    L = attention_stack(L, pl, A, pa, E["a2l"], sub(fu, "a2l"), torch)
    L = laneconv_stack(L, rel, sub(fu, "l2l"), torch)
    L = attention_stack(L, pl, D, pd, E["d2l"], sub(fu, "d2l"), torch)
    D = attention_stack(D, pd, L, pl, E["l2d"], sub(fu, "l2d"), torch)
    D = pointda_stack(D, pd, da_src, da_dst, sub(fu, "d2d"), torch)
    A = attention_stack(A, pa, L, pl, E["l2a"], sub(fu, "l2a"), torch)
    A = attention_stack(A, pa, A, pa, E["a2a"], sub(fu, "a2a"), torch, self_attention=True)
    # adaptor
    B, H, W = batch.adaptor_index.shape
    flat = torch.tensor(batch.adaptor_index.reshape(-1), dtype=torch.long)
    cells = torch.nonzero(flat >= 0, as_tuple=True)[0]
    grid = torch.zeros(B * H * W, D.shape[1], dtype=torch.float64).index_copy(0, cells, D[flat[cells]])
    C_fine = grid.reshape(B, H, W, -1).permute(0, 3, 1, 2)
    # reward head
    rp = sub(P, "reward")
    x = C_fine
    for s in range(n_indexed(rp, "down")):
        x = F.conv2d(x, rp[f"down.{s}.weight"], rp[f"down.{s}.bias"], stride=2, padding=1)
        if config.reward_groups:
            x = F.group_norm(x, config.reward_groups, rp[f"down_norm.{s}.weight"], rp[f"down_norm.{s}.bias"],
                             eps=1e-5)
        x = F.relu(x)
    z = F.conv2d(x, rp["head.weight"], rp["head.bias"])
    target_rows = torch.tensor(batch.target_rows, dtype=torch.long)
    return dict(C_A=A, C_L=L, C_D=D, target_feature=A[target_rows], C_fine=C_fine, C_coarse=x,
                reward=F.logsigmoid(z[:, 0]), goal_reward=F.logsigmoid(z[:, 1]))


def log_policies(reward, goal, n_iters, time_dependent, torch):
    """List over decisions t of log pi_t (B, 9, H, W), unrolled soft value iteration (docs/design.md)."""
    F = torch.nn.functional
    B, H, W = reward.shape

    def q_of(v_next):
        pad = F.pad(v_next, (1, 1, 1, 1), value=-math.inf)
        moves = [reward + pad[:, 1 + dr:1 + dr + H, 1 + dc:1 + dc + W] for dr, dc in MOVES.tolist()]
        return torch.stack(moves + [goal], dim=1)

    if time_dependent:
        end_only = torch.full((B, 9, H, W), -math.inf, dtype=torch.float64)
        end_only[:, 8] = 0.0
        out, v = [end_only], goal
        for _ in range(n_iters - 1):
            q = q_of(v)
            v = torch.logsumexp(q, dim=1)
            out.append(q - v[:, None])
        return out[::-1]
    v = torch.full((B, H, W), -math.inf, dtype=torch.float64)
    for _ in range(n_iters):
        q = q_of(v)
        v = torch.logsumexp(q, dim=1)
    return [q - v[:, None]] * n_iters


def demo_actions(cells, lengths):
    """(B, horizon) action index per decision (move s_t -> s_{t+1}, END at the last state)."""
    B, horizon = cells.shape[:2]
    steps = np.diff(cells, axis=1)                                            # B, horizon-1, 2
    code = {(int(dr), int(dc)): a for a, (dr, dc) in enumerate(MOVES.tolist())}
    actions = np.full((B, horizon), 8, dtype=np.int64)
    for b in range(B):                       # test oracle: plain loops are fine here
        for t in range(lengths[b] - 1):
            actions[b, t] = code[tuple(int(x) for x in steps[b, t])]
    return actions


def maxent_nll(reward, goal, cells, lengths, config, torch):
    """(B,) nll = -sum_{t < min(M, H-1)} log pi_t(a_t | s_t) with autograd through value iteration."""
    logpi = log_policies(reward, goal, config.n_iters, config.time_dependent, torch)
    actions = demo_actions(cells, lengths)
    B, horizon = cells.shape[:2]
    total = torch.zeros(B, dtype=torch.float64)
    b = torch.arange(B)
    for t in range(horizon):
        decided = torch.tensor(t < np.minimum(lengths, horizon - 1))
        r, c = torch.tensor(cells[:, t, 0]), torch.tensor(cells[:, t, 1])
        term = logpi[t][b, torch.tensor(actions[:, t]), r, c]
        total = total - torch.where(decided, term, torch.zeros_like(term))
    return total


def stage1_loss(P, batch, config, torch, edges=None):
    """(mean nll tensor, outputs dict)."""
    out = stage1_forward(P, batch, config, torch, edges)
    nll = maxent_nll(out["reward"], out["goal_reward"], batch.demo_cells, batch.demo_lengths, config, torch)
    return nll.mean(), out


# ------------------------------------------------------------------------------- test helpers

def torch_reference(fn, params, inputs, dout, torch):
    """Run ``fn(P, *xs)`` in torch (P leaf tensors from ``params``, xs leaf tensors from ``inputs``) and
    backpropagate ``dout``. Returns (out, {param: grad}, [input grads]); unreached grads are zeros."""
    P = to_torch(params, torch)
    xs = [torch.tensor(np.asarray(x), dtype=torch.float64, requires_grad=True) for x in inputs]
    out = fn(P, *xs)
    out.backward(torch.tensor(np.asarray(dout), dtype=torch.float64))
    grad = lambda t: t.grad.numpy().copy() if t.grad is not None else np.zeros(tuple(t.shape))   # noqa: E731
    return out.detach().numpy().copy(), {k: grad(v) for k, v in P.items()}, [grad(x) for x in xs]


def numerical_grad4(f, x, dout, h=1e-5):
    """Fourth-order centred differences of ``sum(f(x) * dout)``:
    ``(-f(x+2h) + 8 f(x+h) - 8 f(x-h) + f(x-2h)) / 12h``.

    The composite layers stack LayerNorms over a handful of features, whose third derivatives are
    large; the two-point stencil's O(h^2) error then exceeds 1e-7 on small gradient entries, while this
    stencil's O(h^4) error (and roundoff ~1e-11 at h = 1e-5; a larger h risks stepping over a ReLU kink) stays far below it.
    """
    x = np.array(x, dtype=np.float64, copy=True)
    grad = np.zeros_like(x)
    flat, gflat = x.reshape(-1), grad.reshape(-1)
    for i in range(flat.size):
        old = flat[i]
        vals = []
        for step in (2 * h, h, -h, -2 * h):
            flat[i] = old + step
            vals.append(np.sum(np.asarray(f(x)) * dout))
        flat[i] = old
        gflat[i] = (8 * (vals[1] - vals[2]) - (vals[0] - vals[3])) / (12 * h)   # differences first: exact 0 stays 0
    return grad


def param_numerical_grad(f, params, key, dout, h=1e-5):
    """``numerical_grad4`` of ``sum(f(params) * dout)`` with respect to ``params[key]``."""
    def with_key(value):
        trial = dict(params)
        trial[key] = value
        return f(trial)
    return numerical_grad4(with_key, params[key], dout, h=h)
