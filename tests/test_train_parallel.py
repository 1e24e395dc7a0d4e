"""parallel.parallel_loss_and_grads: data-parallel shards in joblib workers == one process (float64, 1e-12).

Stage 1 (the MaxEnt loss, at the stage forward / backward level) and stage 2 (``stage2_loss`` with a
fixed K-means seed, so every shard clusters its scenes as the full batch does) on 2 loky worker
processes; ``test_dask.py`` runs the same problems on a local Dask cluster.
"""
from functools import partial

import numpy as np
import pytest

import twin_stage2
from goirl_ref.decoder import Stage2Config, init_stage2, stage2_loss
from goirl_ref.encoder import collate, init_stage1
from goirl_ref.parallel import parallel_loss_and_grads
from stage1_scenes import tiny_scenes, tiny_stage1_config
from test_float32 import stage1_step

TOL = 1e-12


def stage1_mean(params, config, scenes):
    """loss_and_grads over a list of scenes: (mean NLL, parts, grads of the mean)."""
    loss, grads, _ = stage1_step(params, collate(scenes), config)
    return loss, {"nll": loss, "stage": "stage 1"}, grads


def stage2_mean(params, inputs, gt, config, idx):
    """loss_and_grads over scene indices into fixed stage-2 inputs."""
    idx = np.asarray(idx)
    shard = inputs._replace(**{k: getattr(inputs, k)[idx] for k in inputs._fields if not k.endswith("_grid")})
    return stage2_loss(params, shard, gt[idx], config)


def assert_same(a, b):
    (loss_a, parts_a, grads_a), (loss_b, parts_b, grads_b) = a, b
    assert abs(loss_a - loss_b) <= TOL * abs(loss_b)
    assert set(grads_a) == set(grads_b)
    scale = max(np.abs(g).max() for g in grads_b.values())   # a gradient that is 0 in exact arithmetic
    for k in grads_b:                                          # (a bias under a softmax) is 1e-17 noise
        assert np.abs(grads_a[k] - grads_b[k]).max() <= TOL * scale, k
    for k, v in parts_b.items():
        if isinstance(v, float):
            assert abs(parts_a[k] - v) <= TOL * max(abs(v), 1e-300), k


@pytest.fixture
def stage1_problem(rng):
    config = tiny_stage1_config()
    scenes = tiny_scenes(rng, 5)                              # 5 scenes: shards of 3 and 2 (unequal)
    return partial(stage1_mean, init_stage1(rng, config), config), scenes


@pytest.fixture
def stage2_problem(rng):
    config = Stage2Config(d_state_coarse=8, d_state_reward=4, d_state_loc=4, plan_hidden=8, decoder_hidden=16,
                          attention_dim=8, phi_hidden=16, d_loc=8, d_refine=16, n_res_blocks=1)
    inputs = twin_stage2.random_inputs(rng, config, b=5)
    params = init_stage2(rng, config, inputs.agent_feature.shape[1], inputs.coarse_features.shape[1],
                         inputs.fine_features.shape[1])
    gt = twin_stage2.random_gt(rng, 5, config.t_f)
    return partial(stage2_mean, params, inputs, gt, config), np.arange(5)


def test_stage1_two_workers_equal_one_process(stage1_problem):
    fn, scenes = stage1_problem
    full = fn(scenes)
    par = parallel_loss_and_grads(fn, scenes, n_jobs=2)
    assert_same(par, full)
    assert par[1]["stage"] == "stage 1"                       # non-numeric parts: the first shard's
    one = parallel_loss_and_grads(fn, scenes, n_jobs=1)
    assert_same(one, full)
    full_loss = full[0]
    assert par[0] != 0.0 and abs(par[0] - full_loss) <= TOL * abs(full_loss)


def test_stage2_two_workers_equal_one_process(stage2_problem):
    fn, idx = stage2_problem
    full = fn(idx)
    par = parallel_loss_and_grads(fn, idx, n_jobs=2)
    assert_same(par, full)
    assert np.array_equal(par[1]["winner"], full[1]["winner"])    # per-scene arrays are concatenated


def test_shards_are_size_weighted_not_averaged():
    # a loss that is a mean of per-item values: unequal shards (2 + 1) must still give the full mean
    fn = lambda items: (float(np.mean(items)), {"m": float(np.mean(items))}, {"w": np.array([np.mean(items)])})  # noqa: E731
    loss, parts, grads = parallel_loss_and_grads(fn, np.array([1.0, 2.0, 6.0]), n_jobs=2, backend="threading")
    assert loss == pytest.approx(3.0, abs=1e-15) and parts["m"] == pytest.approx(3.0, abs=1e-15)
    assert grads["w"][0] == pytest.approx(3.0, abs=1e-15)


def test_bad_arguments_raise_value_error():
    fn = lambda items: (0.0, {}, {})  # noqa: E731
    with pytest.raises(ValueError, match="empty batch"):
        parallel_loss_and_grads(fn, [], n_jobs=2)
    with pytest.raises(ValueError, match="n_jobs must be an int >= 1"):
        parallel_loss_and_grads(fn, [1, 2], n_jobs=0)


def test_three_shards_and_the_joblib_path_equal_one_process(stage1_problem):
    # loky: shard 0 here, shards 1-2 in a pool of 2 workers; backend=None: every shard through
    # joblib.Parallel (the active backend, loky by default). Same sums either way.
    fn, scenes = stage1_problem
    full = fn(scenes)
    assert_same(parallel_loss_and_grads(fn, scenes, n_jobs=3), full)
    assert_same(parallel_loss_and_grads(fn, scenes, n_jobs=2, backend=None), full)


def _fails_on_item_two(items):
    if 2 in list(items):
        raise ValueError("item 2 is malformed")
    return 0.0, {}, {"w": np.zeros(1)}


def test_worker_error_reaches_the_caller_and_the_pool_stays_usable():
    with pytest.raises(ValueError, match="item 2 is malformed"):          # raised in the worker's shard
        parallel_loss_and_grads(_fails_on_item_two, np.array([0, 1, 2]), n_jobs=2)
    loss, _, grads = parallel_loss_and_grads(_fails_on_item_two, np.array([0, 1, 3]), n_jobs=2)
    assert loss == 0.0 and grads["w"].shape == (1,)


def test_joblib_parallel_still_works_after_the_pool():
    # the module keeps a loky pool of its own; joblib's process-wide one must stay usable beside it
    from joblib import Parallel, delayed
    parallel_loss_and_grads(_fails_on_item_two, np.array([0, 1]), n_jobs=2)
    assert Parallel(n_jobs=2)(delayed(abs)(-i) for i in range(3)) == [0, 1, 2]
    assert parallel_loss_and_grads(_fails_on_item_two, np.array([0, 1]), n_jobs=2)[0] == 0.0
