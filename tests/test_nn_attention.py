"""goirl_ref.nn.attention: masked additive attention vs a torch formulation and finite differences."""
import numpy as np
import pytest

from goirl_ref.nn.attention import additive_attention_forward, additive_attention_backward, init_attention
from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads

B, T, HQ, HK, A = 3, 4, 3, 2, 5
FD_STEP = 1e-5   # round-off ~eps |f| / h and truncation ~h^2 balance here; small entries need both < 1e-11
MASK = np.array([[True, True, True, True], [True, False, True, False], [True, True, False, False]])


def torch_attention(torch, query, keys, mask, w_query, w_key, bias, v):
    """torch twin: nn.functional.linear for the projections, masked_fill(-inf) + torch.softmax."""
    pre = torch.nn.functional.linear(query, w_query)[:, None, :] + torch.nn.functional.linear(keys, w_key, bias)
    score = torch.tanh(pre) @ v
    alpha = torch.softmax(score.masked_fill(~mask, float("-inf")), dim=1)
    return torch.einsum("bt,bth->bh", alpha, keys), alpha


def inputs(rng):
    """Parameters ~ N(0, 0.5^2) rather than the small init: tanh and softmax well inside their curved range."""
    params = {k: 0.5 * rng.normal(size=v.shape) for k, v in init_attention(rng, HQ, HK, A).items()}
    return rng.normal(size=(B, HQ)), rng.normal(size=(B, T, HK)), params


def test_attention_forward_backward_vs_torch(rng, torch):
    query, keys, params = inputs(rng)
    (context, alpha), cache = additive_attention_forward(query, keys, MASK, params)
    dcontext = rng.normal(size=context.shape)
    t_out, t_grads = torch_grads(lambda **kw: torch_attention(torch, **kw)[0],
                                 {"query": query, "keys": keys, "mask": MASK, **params}, dcontext, torch=torch)
    t_alpha = torch_attention(torch, *(torch.tensor(a) for a in (query, keys, MASK)),
                              *(torch.tensor(params[k]) for k in ("w_query", "w_key", "bias", "v")))[1]
    assert_close(context, t_out, name="context")
    assert_close(alpha, t_alpha.numpy(), name="alpha")
    assert np.all(alpha[~MASK] == 0.0)
    assert_close(alpha.sum(axis=1), np.ones(B), name="alpha sums")
    dquery, dkeys, grads = additive_attention_backward(dcontext, cache)
    assert_close(dquery, t_grads["query"], name="dquery")
    assert_close(dkeys, t_grads["keys"], name="dkeys")
    assert np.all(dkeys[~MASK] == 0.0)
    assert set(grads) == set(params)
    for k in params:
        assert_close(grads[k], t_grads[k], name=k)


def test_attention_finite_differences(rng):
    query, keys, params = inputs(rng)
    dcontext = rng.normal(size=(B, HK))
    dquery, dkeys, grads = additive_attention_backward(
        dcontext, additive_attention_forward(query, keys, MASK, params)[1])

    def run(query=query, keys=keys, **p):
        return additive_attention_forward(query, keys, MASK, {**params, **p})[0][0]
    assert rel_error(dquery, numerical_grad(lambda x: run(query=x), query, dcontext, h=FD_STEP)) < 1e-7
    assert rel_error(dkeys, numerical_grad(lambda x: run(keys=x), keys, dcontext, h=FD_STEP)) < 1e-7
    for k in params:
        num = numerical_grad(lambda x: run(**{k: x}), params[k], dcontext, h=FD_STEP)
        assert rel_error(grads[k], num) < 1e-7, k


def test_attention_readonly_inputs(rng):
    query, keys, params = inputs(rng)
    dcontext = rng.normal(size=(B, HK))
    q_ro, k_ro, m_ro, d_ro = readonly(query, keys, MASK, dcontext)
    _, cache = additive_attention_forward(q_ro, k_ro, m_ro, {k: readonly(v) for k, v in params.items()})
    first = additive_attention_backward(d_ro, cache)
    second = additive_attention_backward(d_ro, cache)
    assert np.array_equal(q_ro, query) and np.array_equal(k_ro, keys) and np.array_equal(d_ro, dcontext)
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])


def test_attention_hand_computed_uniform_case():
    # v = 0: every score is 0, so alpha is uniform over the valid steps and context their mean
    keys = np.arange(8.0).reshape(1, 4, 2)
    params = {"w_query": np.ones((2, 1)), "w_key": np.ones((2, 2)), "bias": np.zeros(2), "v": np.zeros(2)}
    (context, alpha), _ = additive_attention_forward(np.ones((1, 1)), keys, np.array([[True, False, True, True]]),
                                                     params)
    assert_close(alpha, np.array([[1 / 3, 0.0, 1 / 3, 1 / 3]]))
    assert_close(context, np.array([[(0 + 4 + 6) / 3, (1 + 5 + 7) / 3]]))


def test_attention_masked_keys_ignored_all_masked_row_zero_and_nan(rng):
    query, keys, params = inputs(rng)
    mask = MASK.copy()
    mask[2] = False                                       # row 2: nothing to attend to
    keys_nan = np.where(mask[..., None], keys, np.nan)    # padding holds NaN
    (context, alpha), cache = additive_attention_forward(query, keys_nan, mask, params)
    (ref_context, ref_alpha), _ = additive_attention_forward(query, np.where(mask[..., None], keys, 0.0), mask,
                                                             params)
    assert np.array_equal(context, ref_context) and np.array_equal(alpha, ref_alpha)
    assert np.all(context[2] == 0.0) and np.all(alpha[2] == 0.0)
    dquery, dkeys, grads = additive_attention_backward(rng.normal(size=(B, HK)), cache)
    assert all(np.all(np.isfinite(g)) for g in (dquery, dkeys, *grads.values()))
    assert np.all(dquery[2] == 0.0) and np.all(dkeys[2] == 0.0)
    keys_bad = keys.copy()
    keys_bad[1, 0, 0] = np.nan                            # a NaN at a valid step reaches that row only
    (context, _), _ = additive_attention_forward(query, keys_bad, MASK, params)
    assert np.all(np.isnan(context[1])) and np.all(np.isfinite(context[[0, 2]]))


def test_attention_large_scores_do_not_overflow(rng):
    query, keys, params = inputs(rng)
    params = {**params, "v": np.full(A, 400.0)}          # scores ~ +-2000: exp overflows without the shift
    with np.errstate(over="raise"):
        (context, alpha), _ = additive_attention_forward(query, keys, MASK, params)
    assert np.all(np.isfinite(context)) and np.allclose(alpha.sum(axis=1), 1.0)


def test_init_attention_bounds(rng):
    params = init_attention(rng, 64, 16, 32)
    assert {k: v.shape for k, v in params.items()} == {"w_query": (32, 64), "w_key": (32, 16), "bias": (32,),
                                                       "v": (32,)}
    for k, bound in {"w_query": 1 / 8, "w_key": 1 / 4, "bias": 1 / 4, "v": 1 / np.sqrt(32)}.items():
        assert np.abs(params[k]).max() <= bound and np.abs(params[k]).max() > 0.8 * bound, k


def test_attention_bad_input_raises_value_error(rng):
    query, keys, params = inputs(rng)
    with pytest.raises(ValueError, match="mask must be a bool array"):
        additive_attention_forward(query, keys, MASK.astype(float), params)
    with pytest.raises(ValueError, match=r"missing \['v'\]"):
        additive_attention_forward(query, keys, MASK, {k: v for k, v in params.items() if k != "v"})
    with pytest.raises(ValueError, match=r"params\['w_key'\] has shape \(5, 2\), expected \(5, 3\)"):
        additive_attention_forward(query, np.zeros((B, T, 3)), MASK, params)


def assert_same_backward(dcontext, cache0, cache1):
    """The two caches' backwards give the same bits: dquery, dkeys and every parameter gradient."""
    for g0, g1 in zip(additive_attention_backward(dcontext, cache0), additive_attention_backward(dcontext, cache1)):
        if isinstance(g0, dict):
            assert set(g0) == set(g1) and all(np.array_equal(g0[k], g1[k]) for k in g0)
        else:
            assert np.array_equal(g0, g1)


def test_projected_keys_give_identical_outputs_and_gradients(rng):
    # a decoder attending to the same keys at every step projects them once (project_keys)
    from goirl_ref.nn.attention import project_keys
    query, keys, params = inputs(rng)
    keys[~MASK] = np.nan                                          # masked keys are still never read
    projected = project_keys(keys, MASK, params)
    (c0, a0), cache0 = additive_attention_forward(query, keys, MASK, params)
    (c1, a1), cache1 = additive_attention_forward(query, keys, MASK, params, projected=projected)
    assert np.array_equal(c0, c1) and np.array_equal(a0, a1) and np.all(np.isfinite(c1))
    assert_same_backward(rng.normal(size=c0.shape), cache0, cache1)
    with pytest.raises(ValueError, match="projected keys"):
        additive_attention_forward(query, keys[:, :2], MASK[:, :2], params, projected=projected)


def test_tanh_at_live_steps_only_gives_the_bits_of_the_dense_tanh(rng):
    # project_keys lists the valid steps; the forward evaluates tanh there only (masked steps: u = 0).
    # Against the dense path (tanh at every step, then masked out): the same bits in the outputs and
    # in every gradient, at B = 60 rows of random lengths (many masked steps).
    from goirl_ref.nn.attention import ProjectedKeys, project_keys
    b_, t_, hk, hq, a_ = 60, 9, 5, 4, 6
    mask = np.arange(t_)[None, :] < rng.integers(1, t_ + 1, size=b_)[:, None]
    params = init_attention(rng, hq, hk, a_)
    query, keys = rng.normal(size=(b_, hq)), rng.normal(size=(b_, t_, hk))
    live = project_keys(keys, mask, params)
    assert live.live.size == mask.sum() and live.dead.size == (~mask).sum()
    dense = ProjectedKeys(live.keys, live.key_part, None, None)
    (c0, a0), cache0 = additive_attention_forward(query, keys, mask, params, projected=dense)
    (c1, a1), cache1 = additive_attention_forward(query, keys, mask, params, projected=live)
    assert np.array_equal(c0, c1) and np.array_equal(a0, a1)
    assert np.array_equal(cache1.u[mask], cache0.u[mask]) and np.all(cache1.u[~mask] == 0.0)
    assert_same_backward(rng.normal(size=c0.shape), cache0, cache1)
    assert project_keys(keys, np.ones((b_, t_), dtype=bool), params).live is None    # all valid: dense
