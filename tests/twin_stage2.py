"""Torch twin of ``goirl_ref.decoder.stage2``: the same computation in torch float64 autograd.

Built from the same flat parameter dict (``leaves(params)`` turns it into leaf tensors with the same
keys), using torch's own modules where torch has the op (``nn.GRU`` with ``pack_padded_sequence``,
``nn.GRUCell`` through ``torch.func.functional_call``, ``F.grid_sample``, ``F.layer_norm``), and the
K-means assignment taken from the NumPy run (clustering is a discrete forward choice). Every module
test and the stage-2 tests compare against the functions here; no NumPy op of goirl_ref is used.
"""
import numpy as np


def leaves(params, torch):
    """np dict -> dict of float64 leaf tensors with ``requires_grad`` (same keys)."""
    return {k: torch.tensor(np.asarray(v), dtype=torch.float64, requires_grad=True) for k, v in params.items()}


def sub(p, prefix):
    head = prefix + "."
    return {k[len(head):]: v for k, v in p.items() if k.startswith(head)}


def mlp(x, p, torch, norm=True):
    """Linear -> [LayerNorm] -> ReLU -> Linear (keys 0.*, norm.*, 1.*)."""
    F = torch.nn.functional
    h = F.linear(x, p["0.weight"], p["0.bias"])
    if norm:
        h = F.layer_norm(h, (h.shape[-1],), p["norm.weight"], p["norm.bias"], eps=1e-5)
    return F.linear(torch.relu(h), p["1.weight"], p["1.bias"])


def residual_block(x, p, torch):
    """LaneGCN LinearRes: relu(norm2(lin2(relu(norm1(lin1 x)))) + shortcut(x)), linears without bias."""
    F = torch.nn.functional
    ln = lambda y, name: F.layer_norm(y, (y.shape[-1],), p[f"{name}.weight"], p[f"{name}.bias"], eps=1e-5)  # noqa: E731
    out = torch.relu(ln(F.linear(x, p["lin1.weight"]), "norm1"))
    out = ln(F.linear(out, p["lin2.weight"]), "norm2")
    short = ln(F.linear(x, p["shortcut.weight"]), "shortcut_norm") if "shortcut.weight" in p else x
    return torch.relu(out + short)


def plan_encoder(p, cells, lengths, coarse, reward, grid, scale, torch):
    """Eq. (5) + masked BiGRU via pack_padded_sequence -> (E (B*L, H, 2h), mask (B*L, H))."""
    from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence
    b_, l_, h_, _ = cells.shape
    rows = torch.tensor(cells[..., 0])
    cols = torch.tensor(cells[..., 1])
    bidx = torch.arange(b_)[:, None, None]
    c_state = coarse.permute(0, 2, 3, 1)[bidx, rows, cols]                    # B, L, H, F_c
    r_state = reward[bidx, rows, cols][..., None]
    loc = torch.tensor(grid.center_of(cells) / scale, dtype=torch.float64)
    e = torch.cat([mlp(c_state, sub(p, "f_coarse"), torch), mlp(r_state, sub(p, "f_reward"), torch),
                   mlp(loc, sub(p, "f_loc"), torch)], dim=-1).reshape(b_ * l_, h_, -1)
    bigru = sub(p, "bigru")
    hidden = bigru["weight_hh_l0"].shape[1]
    module = torch.nn.GRU(e.shape[-1], hidden, batch_first=True, bidirectional=True)
    lens = torch.tensor(np.asarray(lengths).reshape(-1), dtype=torch.int64)
    packed = pack_padded_sequence(e, lens, batch_first=True, enforce_sorted=False)
    out, _ = torch.func.functional_call(module, bigru, (packed,))
    E, _ = pad_packed_sequence(out, batch_first=True, total_length=h_)
    mask = torch.arange(h_)[None, :] < lens[:, None]
    return E, mask


def attention(q, keys, mask, p, torch):
    """Bahdanau: score_t = v . tanh(W_q q + W_k k_t + b), masked softmax, context = sum alpha_t k_t."""
    score = torch.tanh((q @ p["w_query"].T)[:, None, :] + keys @ p["w_key"].T + p["bias"]) @ p["v"]
    alpha = torch.softmax(score.masked_fill(~mask, -float("inf")), dim=1)
    return torch.einsum("bt,bth->bh", alpha, keys)


def bernstein(n, t_f, torch):
    from math import comb
    t = torch.arange(1, t_f + 1, dtype=torch.float64) / t_f
    i = torch.arange(n + 1, dtype=torch.float64)
    binom = torch.tensor([float(comb(n, k)) for k in range(n + 1)], dtype=torch.float64)
    return binom * t[:, None] ** i * (1 - t[:, None]) ** (n - i)


def proposal(p, E, mask, agent, config, torch, anchors=None):
    """Eq. (6)-(9) -> proposals (B, L, t_f, 2); ``anchors`` (B*L, n_points, 2) or None (plan_anchor)."""
    c = config
    n_points = c.n_bezier + 1 if c.bezier else c.t_f
    b_ = agent.shape[0]
    nl = E.shape[0]
    h = torch.nn.functional.linear(agent, p["h0.weight"], p["h0.bias"]).repeat_interleave(nl // b_, dim=0)
    if c.recurrent:
        cell = torch.nn.GRUCell(E.shape[2] + (2 if anchors is None else 4), h.shape[1])
        prev = torch.zeros(nl, 2)
        points = []
        for i in range(n_points):
            ctx = attention(h, E, mask, sub(p, "attention"), torch)
            x = [ctx, prev / c.position_scale] + ([] if anchors is None else [anchors[:, i] / c.position_scale])
            h = torch.func.functional_call(cell, sub(p, "gru"), (torch.cat(x, 1), h))
            prev = mlp(h, sub(p, "phi"), torch, norm=False)
            if anchors is not None:
                prev = prev + anchors[:, i]
            points.append(prev)
        points = torch.stack(points, dim=1)
    else:
        m = mask.to(torch.float64)
        pooled = torch.einsum("nh,nhd->nd", m, E) / m.sum(1, keepdim=True)
        points = mlp(torch.cat([h, pooled], 1), sub(p, "oneshot"), torch, norm=False).reshape(nl, n_points, 2)
        if anchors is not None:
            points = points + anchors
    traj = torch.einsum("si,nic->nsc", bernstein(c.n_bezier, c.t_f, torch), points) if c.bezier else points
    return traj.reshape(b_, nl // b_, c.t_f, 2)


def cluster_means(proposals, assignments, n_modes, torch):
    a = torch.tensor(np.asarray(assignments))
    onehot = (a[:, None, :] == torch.arange(n_modes)[None, :, None]).to(torch.float64)     # B, K, L
    counts = onehot.sum(2)
    modes = torch.einsum("bkl,bltc->bktc", onehot / counts.clamp(min=1)[..., None], proposals)
    return modes, counts / proposals.shape[1]


def bilinear(features, points, grid, torch):
    """grid_sample, bilinear, zeros padding, align_corners=False: (B, C, H, W), (B, P, 2) -> (B, P, C)."""
    x0, y0 = grid.origin
    xn = 2 * (points[..., 0] - x0) / (grid.width * grid.resolution) - 1
    yn = 2 * (points[..., 1] - y0) / (grid.height * grid.resolution) - 1
    g = torch.stack([xn, yn], dim=-1)[:, None]                                  # B, 1, P, 2
    out = torch.nn.functional.grid_sample(features, g, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out[:, :, 0].permute(0, 2, 1)


def refine(p, modes, history, fine, fine_grid, agent, config, torch):
    """-> (trajectories, offsets, p_cls)."""
    b_, k_, t_f, _ = modes.shape
    complete = torch.cat([history[:, None].expand(b_, k_, -1, 2), modes], dim=2)    # B, K, T, 2
    n_pts = complete.shape[2]
    pooled = bilinear(fine, complete.reshape(b_, k_ * n_pts, 2), fine_grid, torch).reshape(b_, k_, n_pts, -1).mean(2)
    loc = mlp(complete.reshape(b_, k_, 2 * n_pts) / config.position_scale, sub(p, "loc"), torch)
    z = torch.cat([pooled, agent[:, None].expand(b_, k_, -1), loc], dim=-1)
    for j in range(config.n_res_blocks):
        z = residual_block(z, sub(p, f"blocks.{j}"), torch)
    offsets = torch.nn.functional.linear(z, p["reg.weight"], p["reg.bias"]).reshape(b_, k_, t_f, 2)
    p_cls = torch.softmax(torch.nn.functional.linear(z, p["cls.weight"], p["cls.bias"])[..., 0], dim=-1)
    return modes + offsets, offsets, p_cls


def forward(p, inputs, config, assignments, torch, t_inputs=None):
    """Whole stage 2. ``t_inputs``: optional dict of float input tensors (to take input gradients)."""
    t = t_inputs or {}
    get = lambda name: t[name] if name in t else torch.tensor(np.asarray(getattr(inputs, name)))  # noqa: E731
    cells, lengths = np.asarray(inputs.plan_cells), np.asarray(inputs.plan_lengths)
    anchors = None
    if config.plan_anchor:                         # data (the plan's polyline), not a parameter
        from goirl_ref.decoder.anchor import plan_anchors
        n_points = config.n_bezier + 1 if config.bezier else config.t_f
        anchors = torch.tensor(plan_anchors(cells, lengths, inputs.coarse_grid, n_points, config.bezier)
                               .reshape(-1, n_points, 2))
    E, mask = plan_encoder(sub(p, "plan_encoder"), cells, lengths, get("coarse_features"),
                           get("reward"), inputs.coarse_grid, config.position_scale, torch)
    proposals = proposal(sub(p, "proposal"), E, mask, get("agent_feature"), config, torch, anchors=anchors)
    out = {}
    modes, p_mcmc = cluster_means(proposals, assignments, config.n_modes, torch)
    out.update(proposals=proposals, modes=modes, p_mcmc=p_mcmc)
    if config.refine:
        traj, offsets, p_cls = refine(sub(p, "refine"), modes, get("history"), get("fine_features"),
                                      inputs.fine_grid, get("agent_feature"), config, torch)
        fused = p_cls * p_mcmc
        out.update(trajectories=traj, offsets=offsets, p_cls=p_cls,
                   p=fused / fused.sum(1, keepdim=True) if config.use_p_mcmc else p_cls)
    else:
        out.update(trajectories=modes, offsets=torch.zeros_like(modes), p=p_mcmc)
    return out


def huber(pred, target, torch):
    d = torch.linalg.norm(pred - target, dim=-1)
    return torch.where(d < 1, 0.5 * d ** 2, d - 0.5).mean(-1)


def loss(out, gt, config, torch, winner=None):
    """Eq. (12) loss (Sec. 3.6) -> (total, parts dict of tensors, winner). ``winner`` (B,) int: use this
    choice instead of the twin's own arg-min (for ties between coinciding modes, decided by round-off)."""
    gt = torch.tensor(np.asarray(gt))
    traj, modes = out["trajectories"], out["modes"]
    b_, k_ = modes.shape[:2]
    if winner is None:
        winner = torch.argmin(torch.linalg.norm(traj[:, :, -1] - gt[:, None, -1], dim=-1), dim=1)
    else:
        winner = torch.as_tensor(np.asarray(winner))
    rows = torch.arange(b_)
    parts = {"proposal": huber(modes[rows, winner], gt, torch).mean(),
             "trajectory": huber(traj[rows, winner], gt, torch).mean(),
             "goal": huber(traj[rows, winner][:, -1:], gt[:, -1:], torch).mean()}
    if config.refine:
        pc = out["p_cls"]
        margins = torch.relu(pc - pc[rows, winner][:, None] + config.margin)
        others = torch.arange(k_)[None, :] != winner[:, None]
        parts["cls"] = (margins * others).sum(1).mean() / (k_ - 1)
    else:
        parts["cls"] = torch.zeros(())
    total = (parts["proposal"] + config.alpha * parts["trajectory"] + config.beta * parts["goal"]
             + config.gamma * parts["cls"])
    return total, parts, winner.numpy()


def wta_no_proposal(traj, p_cls, gt, config, torch):
    """BC's loss, Eq. (12) without the proposal term: ``alpha L_T + beta L_G + gamma L_cls`` of the WTA
    winner (min final displacement) -> (total, winner)."""
    gt = torch.as_tensor(np.asarray(gt))
    rows = torch.arange(len(gt))
    winner = torch.argmin(torch.linalg.norm(traj[:, :, -1] - gt[:, None, -1], dim=-1), dim=1)
    l_t = huber(traj[rows, winner], gt, torch).mean()
    l_g = huber(traj[rows, winner][:, -1:], gt[:, -1:], torch).mean()
    margins = torch.relu(p_cls - p_cls[rows, winner][:, None] + config.margin)
    others = torch.arange(p_cls.shape[1])[None, :] != winner[:, None]
    l_cls = (margins * others).sum(1).mean() / (p_cls.shape[1] - 1)
    return config.alpha * l_t + config.beta * l_g + config.gamma * l_cls, winner.numpy()


# ---------------------------------------------------------------------------------------------------
# random stage-2 inputs for the tests (the encoder is not imported: its outputs are random here)
# ---------------------------------------------------------------------------------------------------

def tiny_config(**overrides):
    from goirl_ref.decoder import Stage2Config
    sizes = dict(n_bezier=3, n_modes=3, t_f=6, t_obs=4, n_plans_train=12, n_plans_eval=12, d_state_coarse=4,
                 d_state_reward=3, d_state_loc=3, plan_hidden=8, decoder_hidden=8, attention_dim=8, phi_hidden=8,
                 d_loc=8, d_refine=8, n_res_blocks=2, position_scale=12.0)
    sizes.update(overrides)
    return Stage2Config(**sizes)


def random_plans(rng, b, l, horizon, grid):
    """Random 8-connected walks from the centre cell, padded by repeating the final cell."""
    moves = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])
    steps = moves[rng.integers(0, 8, size=(b, l, horizon - 1))]
    start = np.array([grid.height // 2, grid.width // 2])
    cells = np.concatenate([np.broadcast_to(start, (b, l, 1, 2)), steps], axis=2).cumsum(axis=2)
    cells = np.clip(cells, 0, [grid.height - 1, grid.width - 1])
    lengths = rng.integers(1, horizon + 1, size=(b, l))
    last = np.take_along_axis(cells, (lengths - 1)[..., None, None].repeat(2, -1), axis=2)
    cells = np.where((np.arange(horizon) < lengths[..., None])[..., None], cells, last)
    return cells.astype(np.int64), lengths.astype(np.int64)


def random_inputs(rng, config, b=2, l=12, horizon=5, f_agent=7, f_coarse=5, f_fine=3):
    from goirl_ref.decoder import Stage2Inputs
    from goirl_ref.irl.grid import Grid
    coarse_grid = Grid.centered(6, 4.0)
    fine_grid = Grid.centered(24, 1.0)
    cells, lengths = random_plans(rng, b, l, horizon, coarse_grid)
    history = np.cumsum(rng.normal(0.8, 0.3, size=(b, config.t_obs, 2)), axis=1)
    history = history - history[:, -1:]                                    # present position at the origin
    return Stage2Inputs(cells, lengths, rng.normal(size=(b, f_coarse, 6, 6)), -rng.uniform(0.1, 3, size=(b, 6, 6)),
                        rng.normal(size=(b, f_fine, 24, 24)), rng.normal(size=(b, f_agent)), history,
                        coarse_grid, fine_grid)


def random_gt(rng, b, t_f):
    """Ground truth mixing steps within 1 m and beyond of a near-zero prediction (both Huber branches)."""
    return np.cumsum(rng.normal(0.3, 0.4, size=(b, t_f, 2)), axis=1)
