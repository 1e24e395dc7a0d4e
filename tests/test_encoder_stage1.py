"""encoder.stage1: collate, the whole stage-1 forward / backward and MaxEnt training vs the torch twin."""
import numpy as np
import pytest

import twin_stage1 as twin
from goirl_ref.encoder import (
    Stage1Config, SMALL, PAPER, init_stage1, collate, stage1_forward, stage1_backward, count_parameters,
)
from goirl_ref.model import stage1_loss, stage1_validation
from goirl_ref.irl import expected_svf, maxent_nll, soft_value_iteration
from goirl_ref.nn import AdamW
from gradcheck import assert_close
from stage1_scenes import tiny_preprocess_config, tiny_scenes, tiny_stage1_config

RTOL = 1e-8


def tgrad(P, k):
    """Autograd's gradient of parameter k (zeros when no path reached it, e.g. a scene without lanes)."""
    g = P[k].grad
    return np.zeros(tuple(P[k].shape)) if g is None else g.numpy()


@pytest.fixture
def config():
    return tiny_stage1_config()


@pytest.fixture
def batch(rng):
    """Three tiny scenes; the last has no lanes."""
    scenes = tiny_scenes(rng, 2) + tiny_scenes(rng, 1, with_lanes=False)
    return collate(scenes)


# ------------------------------------------------------------------------------------------ collate

def test_collate_offsets(rng):
    scenes = tiny_scenes(rng, 3)
    batch = collate(scenes)
    n_a = [len(s.agent_features) for s in scenes]
    n_d = [len(s.da_nodes) for s in scenes]
    n_l = [len(s.lane_nodes) for s in scenes]
    assert np.array_equal(batch.target_rows, np.cumsum(n_a) - n_a)
    assert np.array_equal(batch.agent_batch, np.repeat([0, 1, 2], n_a))
    off_d, off_l = np.cumsum(n_d) - n_d, np.cumsum(n_l) - n_l
    b = 2
    edges = batch.da_edges[:, batch.da_batch[batch.da_edges[0]] == b] - off_d[b]
    want = scenes[b].da_edges
    assert np.all(np.diff(batch.da_edges[1]) >= 0)                           # sorted by destination
    assert np.array_equal(edges, want[:, np.lexsort((want[0], want[1]))])
    assert np.all(batch.da_batch[batch.da_edges[0]] == batch.da_batch[batch.da_edges[1]])
    index = batch.adaptor_index[b].reshape(-1)
    want = scenes[b].adaptor_index
    assert np.array_equal(np.where(want >= 0, index - off_d[b], -1), want) and np.any(want >= 0)
    block = batch.lane_pre[1][off_l[b]:off_l[b] + n_l[b], off_l[b]:off_l[b] + n_l[b]]
    assert (block != scenes[b].lane_pre[1]).nnz == 0 and batch.lane_pre[1].nnz == sum(s.lane_pre[1].nnz for s in scenes)
    assert np.array_equal(batch.demo_cells[b], scenes[b].demo_cells)
    assert np.array_equal(batch.demo_lengths, [s.demo_length for s in scenes])


def test_collate_rejects_bad_scenes(rng):
    scenes = tiny_scenes(rng, 2)
    with pytest.raises(ValueError, match="empty list"):
        collate([])
    with pytest.raises(ValueError, match="has no field 'agent_features'"):
        collate([object()])
    other = tiny_scenes(rng, 1, tiny_preprocess_config(grid_size=20, coarse_factor=5))
    with pytest.raises(ValueError, match="different fine grids"):
        collate(scenes + other)


# ------------------------------------------------------------------------ whole stage 1 vs the twin

def test_stage1_forward_and_gradients_equal_torch_twin(torch, rng, config, batch):
    params = init_stage1(rng, config)
    loss, grads, outputs = stage1_loss(params, batch, config)
    P = twin.to_torch(params, torch)
    t_loss, t_out = twin.stage1_loss(P, batch, config, torch)
    t_loss.backward()
    assert_close(loss, t_loss.item(), rtol=RTOL, name="loss")
    for k, v in t_out.items():
        assert_close(getattr(outputs, k), v.detach().numpy(), rtol=RTOL, name=k)
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], tgrad(P, k), rtol=RTOL, name=k)
    assert outputs.C_fine.shape == (3, config.da_feature, 16, 16)
    assert outputs.reward.shape == (3, 4, 4) and outputs.C_L.shape[0] == len(batch.lane_nodes)
    assert np.count_nonzero(grads["fusion.a2l.layers.0.query.weight"]) > 0     # A2L edges exist


def test_stage1_backward_of_every_output_equals_twin(torch, rng, config, batch):
    """Random upstream gradients on all eight outputs (what stage 2 or a user would send back)."""
    params = init_stage1(rng, config)
    outputs, cache = stage1_forward(params, batch, config)
    d = {k: rng.standard_normal(v.shape) for k, v in outputs._asdict().items()}
    grads = stage1_backward(d, cache)
    P = twin.to_torch(params, torch)
    t_out = twin.stage1_forward(P, batch, config, torch)
    sum(torch.sum(t_out[k] * torch.tensor(d[k])) for k in d).backward()
    for k in params:
        assert_close(grads[k], tgrad(P, k), rtol=RTOL, name=k)
    with pytest.raises(ValueError, match="unknown output gradients"):
        stage1_backward({"rewards": d["reward"]}, cache)


def test_fusion_edges_equal_brute_force_cdist(torch, rng, config, batch):
    from goirl_ref.encoder.fusion import build_fusion_graph
    from goirl_ref.encoder.lane import lane_relations
    graph = build_fusion_graph(batch.agent_positions, batch.agent_batch, batch.lane_nodes, batch.lane_batch,
                               batch.da_nodes, batch.da_batch, [], batch.da_edges[0], batch.da_edges[1],
                               config.radii)
    sets = {"a": (batch.agent_positions, batch.agent_batch), "l": (batch.lane_nodes, batch.lane_batch),
            "d": (batch.da_nodes, batch.da_batch)}
    for step, (src, dst) in graph.edges.items():
        (sp, sb), (tp, tb) = sets[step[0]], sets[step[2]]
        t_src, t_dst = twin.cdist_edges(tp, tb, sp, sb, config.radii[step], torch)
        assert {(int(a), int(b)) for a, b in zip(src, dst)} == {(int(a), int(b)) for a, b in zip(t_src, t_dst)}, step
        assert src.size > 0, step
    assert lane_relations is not None


def test_five_adamw_steps_follow_the_twin(torch, rng, config, batch):
    params = init_stage1(rng, config)
    P = twin.to_torch(params, torch)
    ours, theirs = [], []
    opt = AdamW(params, lr=3e-3, weight_decay=1e-2)
    t_opt = torch.optim.AdamW(list(P.values()), lr=3e-3, weight_decay=1e-2)
    for _ in range(5):
        loss, grads, _ = stage1_loss(params, batch, config)
        opt.step(grads)
        ours.append(loss)
        t_opt.zero_grad()
        t_loss, _ = twin.stage1_loss(P, batch, config, torch)
        t_loss.backward()
        for p in P.values():      # L2A / A2A do not reach the reward: autograd leaves their grad None and
            if p.grad is None:    # torch's AdamW would skip them; ours receives zeros and decays them
                p.grad = torch.zeros_like(p)
        t_opt.step()
        theirs.append(t_loss.item())
    assert_close(np.array(ours), np.array(theirs), rtol=RTOL, name="loss curve")
    for k in params:
        assert_close(params[k], P[k].detach().numpy(), rtol=RTOL, name=k)
    assert ours[-1] < ours[0]


def test_stationary_variant_backpropagates_the_paper_gradient(torch, rng, config, batch):
    """time_dependent=False: the NLL matches the twin's unrolled Alg. 1; the parameter gradients are the
    paper's (E[mu] - mu_D) pushed through the network (not the exact NLL gradient)."""
    cfg = tiny_stage1_config(time_dependent=False, n_iters=8)
    params = init_stage1(rng, cfg)
    loss, grads, outputs = stage1_loss(params, batch, cfg)
    P = twin.to_torch(params, torch)
    t_loss, t_out = twin.stage1_loss(P, batch, cfg, torch)
    assert_close(loss, t_loss.item(), rtol=RTOL, name="stationary nll")
    _, d_reward, d_goal = maxent_nll(outputs.reward, outputs.goal_reward, batch.demo_cells,
                                     batch.demo_lengths, 8, cfg.horizon, time_dependent=False)
    B = batch.n_scenes
    (torch.sum(t_out["reward"] * torch.tensor(d_reward / B))
     + torch.sum(t_out["goal_reward"] * torch.tensor(d_goal / B))).backward()
    for k in params:
        assert_close(grads[k], tgrad(P, k), rtol=RTOL, name=k)


# ------------------------------------------------------------------------------------ edge cases

def test_scene_without_lanes_alone(torch, rng, config):
    batch = collate(tiny_scenes(rng, 1, with_lanes=False))
    assert len(batch.lane_nodes) == 0
    params = init_stage1(rng, config)
    loss, grads, outputs = stage1_loss(params, batch, config)
    assert np.isfinite(loss) and outputs.C_L.shape == (0, config.feature)
    assert np.all(grads["lane.psi_v.0.weight"] == 0) and np.all(grads["fusion.l2a.layers.0.query.weight"] == 0)
    P = twin.to_torch(params, torch)
    t_loss, _ = twin.stage1_loss(P, batch, config, torch)
    t_loss.backward()
    assert_close(loss, t_loss.item(), rtol=RTOL)
    for k in params:
        assert_close(grads[k], tgrad(P, k), rtol=RTOL, name=k)


def test_scene_without_lanes_or_drivable_area(rng, config):
    """No lanes and no DA nodes: C_fine is all zeros, the reward map flat, the loss still finite."""
    scenes = tiny_scenes(rng, 1, with_lanes=False, with_drivable=False) + tiny_scenes(rng, 1)
    batch = collate(scenes)
    assert len(scenes[0].da_nodes) == 0 and np.all(batch.adaptor_index[0] == -1)
    params = init_stage1(rng, config)
    loss, grads, outputs = stage1_loss(params, batch, config)
    assert np.isfinite(loss) and np.all(outputs.C_fine[0] == 0)
    # zero input: the reward varies only through the convs' zero padding at the low borders
    assert np.ptp(outputs.reward[0][1:, 1:]) == 0 and np.ptp(outputs.reward[1][1:, 1:]) > 0


def test_agent_at_the_grid_border(torch, rng, config):
    """The grid centred 7 m ahead: the focal's cell is in column 0; moves off the grid have pi = 0."""
    pre = tiny_preprocess_config(grid_center=(7.0, 0.0))
    batch = collate(tiny_scenes(rng, 2, pre))
    assert np.all(batch.demo_cells[:, 0, 1] == 0)
    params = init_stage1(rng, config)
    loss, grads, outputs = stage1_loss(params, batch, config)
    P = twin.to_torch(params, torch)
    t_loss, _ = twin.stage1_loss(P, batch, config, torch)
    t_loss.backward()
    assert np.isfinite(loss)
    assert_close(loss, t_loss.item(), rtol=RTOL)
    for k in params:
        assert_close(grads[k], tgrad(P, k), rtol=RTOL, name=k)


def test_bad_batches_and_configs_fail_clearly(rng, config, batch):
    params = init_stage1(rng, config)
    with pytest.raises(ValueError, match="lane dilations"):
        stage1_forward(params, batch, tiny_stage1_config(lane_dilations=(1, 2, 4)))
    with pytest.raises(ValueError, match="adaptor_index must be"):
        stage1_forward(params, batch, tiny_stage1_config(fine_size=32, coarse_size=8))
    with pytest.raises(ValueError, match="demo_cells must be"):
        stage1_forward(params, batch, tiny_stage1_config(horizon=5, n_iters=5))
    with pytest.raises(ValueError, match="agent_in"):
        stage1_forward(params, batch, tiny_stage1_config(agent_in=3))
    bad = batch._replace(agent_features=np.where(np.arange(4) == 0, np.nan, batch.agent_features))
    with pytest.raises(ValueError, match="agent_features holds NaN"):
        stage1_forward(params, bad, config)
    with pytest.raises(ValueError, match="n_iters == horizon"):
        tiny_stage1_config(n_iters=7)
    with pytest.raises(ValueError, match="must divide"):
        tiny_stage1_config(reward_groups=3)
    with pytest.raises(ValueError, match="cannot be halved"):
        tiny_stage1_config(coarse_size=5)


# ------------------------------------------------------------------------------------ validation

def test_validation_numbers(rng, config):
    params = init_stage1(rng, config)
    batches = [collate(tiny_scenes(rng, 2)), collate(tiny_scenes(rng, 1))]
    result = stage1_validation(params, batches, config)
    nll, mass = [], []
    for batch in batches:
        loss, _, out = stage1_loss(params, batch, config)
        nll.append(loss * batch.n_scenes)
        vi = soft_value_iteration(out.reward, out.goal_reward, config.n_iters, time_dependent=True)
        _, goal_svf = expected_svf(vi.policy, batch.demo_cells[:, 0], config.horizon)
        for b in range(batch.n_scenes):                        # test oracle: loop over scenes
            r, c = batch.demo_cells[b, batch.demo_lengths[b] - 1]
            mass.append(goal_svf[b, max(r - 1, 0):r + 2, max(c - 1, 0):c + 2].sum())
    assert result["n_scenes"] == 3
    assert_close(result["nll"], sum(nll) / 3)
    assert_close(result["goal_mass_within_1"], np.mean(mass))
    assert 0.0 < result["goal_mass_within_1"] < 1.0


def test_named_configs():
    assert (SMALL.feature, SMALL.da_feature) == (32, 16) and (PAPER.feature, PAPER.da_feature) == (128, 32)
    assert (PAPER.fine_size, PAPER.coarse_size, PAPER.horizon) == (100, 25, 25)
    n = count_parameters(init_stage1(np.random.default_rng(0), PAPER))
    assert abs(n - 2.79e6) < 0.01e6                            # Sec. 4.1: 2.79 M first-stage parameters
    assert isinstance(SMALL, Stage1Config)
    with pytest.raises(Exception):
        SMALL.feature = 4                                      # frozen
