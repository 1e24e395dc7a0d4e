"""Metrics on hand-computed cases (Argoverse 1 definitions, docs/design.md "Metrics")."""
import numpy as np
import pytest

from goirl_ref.metrics import forecasting_metrics, metric_table, summarize, mode_spread


def _straight(end_x, t_f=4):
    """A trajectory along +x reaching ``end_x`` at the last step, linearly."""
    x = np.linspace(end_x / t_f, end_x, t_f)
    return np.stack([x, np.zeros(t_f)], axis=-1)


def test_hand_computed_single_scenario():
    gt = _straight(8.0)[None]                                   # 1,4,2  ends at (8, 0)
    pred = np.stack([_straight(8.0) + [0.0, 3.0],              # FDE 3, ADE 3
                     _straight(7.0),                            # FDE 1, ADE mean(.25,.5,.75,1)=0.625
                     _straight(12.0)])[None]                    # FDE 4
    prob = np.array([[0.5, 0.3, 0.2]])
    m = forecasting_metrics(pred, prob, gt, k=6)
    assert m["min_fde"][0] == pytest.approx(1.0)
    assert m["min_ade"][0] == pytest.approx(0.625)
    assert m["miss"][0] == 0.0
    assert m["brier"][0] == pytest.approx(0.7 ** 2)
    assert m["brier_min_fde"][0] == pytest.approx(1.0 + 0.49)
    assert m["best_mode"][0] == 1
    # K = 1 keeps the most probable mode only (prob renormalised to 1 -> Brier 0)
    m1 = forecasting_metrics(pred, prob, gt, k=1)
    assert m1["min_fde"][0] == pytest.approx(3.0)
    assert m1["miss"][0] == 1.0
    assert m1["brier"][0] == pytest.approx(0.0)


def test_min_ade_is_that_of_the_min_fde_mode():
    gt = _straight(8.0)[None]
    good_end = _straight(8.0).copy()
    good_end[:3] += [0.0, 2.0]                                  # FDE 0, ADE 1.5
    close_all = _straight(8.0) + [0.0, 0.5]                     # FDE 0.5, ADE 0.5
    m = forecasting_metrics(np.stack([close_all, good_end])[None], np.array([[0.5, 0.5]]), gt)
    assert m["min_fde"][0] == pytest.approx(0.0)
    assert m["min_ade"][0] == pytest.approx(1.5)                # not the smaller ADE 0.5 of mode 0


def test_top_k_selection_and_renormalisation():
    gt = _straight(8.0)[None]
    # 7 modes; the best one (exact) has the lowest probability and is cut at k = 6
    modes = [_straight(8.0) + [0.0, 1.0 + j] for j in range(6)] + [_straight(8.0)]
    prob = np.array([[0.2, 0.2, 0.15, 0.15, 0.1, 0.1, 0.1]])
    m = forecasting_metrics(np.stack(modes)[None], prob, gt, k=6)
    assert m["min_fde"][0] == pytest.approx(1.0)
    assert m["brier"][0] == pytest.approx((1 - 0.2 / 0.9) ** 2)  # renormalised over the kept 0.9
    # unnormalised scores give the same numbers
    m2 = forecasting_metrics(np.stack(modes)[None], prob * 7.0, gt, k=6)
    np.testing.assert_allclose(m2["brier"], m["brier"], rtol=1e-12)


def test_ties_in_fde_pick_the_more_probable_mode():
    gt = _straight(8.0)[None]
    a = _straight(8.0) + [0.0, 1.0]
    b = _straight(8.0) - [0.0, 1.0]                             # same FDE 1
    m = forecasting_metrics(np.stack([a, b])[None], np.array([[0.3, 0.7]]), gt)
    assert m["best_mode"][0] == 1
    assert m["brier"][0] == pytest.approx(0.09)


def test_miss_threshold_and_summary():
    gt = np.stack([_straight(8.0), _straight(8.0)])
    pred = np.stack([_straight(10.5)[None], _straight(9.5)[None]])   # FDE 2.5 and 1.5
    m = forecasting_metrics(pred, np.ones((2, 1)), gt)
    np.testing.assert_array_equal(m["miss"], [1.0, 0.0])
    s = summarize(m)
    assert s["miss"] == pytest.approx(0.5)
    assert s["min_fde"] == pytest.approx(2.0)
    assert "best_mode" not in s
    table = metric_table({"cv": {"k6": s, "k1": s}})
    assert "| cv | " in table and "2.000" in table


@pytest.mark.parametrize("bad, msg", [
    (dict(pred=np.zeros((2, 3, 4))), "pred"),
    (dict(prob=np.zeros((2, 2))), "prob"),
    (dict(gt=np.zeros((2, 5, 2))), "gt"),
    (dict(prob=np.full((2, 3), np.nan)), "NaN"),
    (dict(prob=-np.ones((2, 3))), "negative"),
    (dict(prob=np.zeros((2, 3))), "sum to 0"),
])
def test_bad_input_raises(bad, msg):
    args = dict(pred=np.zeros((2, 3, 4, 2)), prob=np.ones((2, 3)), gt=np.zeros((2, 4, 2)))
    args.update(bad)
    with pytest.raises(ValueError, match=msg):
        forecasting_metrics(**args)


def test_mode_spread_hand_computed():
    # 3 modes ending at (0,0), (3,0), (0,4): pairwise 3, 4, 5 -> mean 4; the least likely mode is dropped at k=2
    pred = np.zeros((1, 3, 2, 2))
    pred[0, 1, -1] = [3.0, 0.0]
    pred[0, 2, -1] = [0.0, 4.0]
    prob = np.array([[0.5, 0.3, 0.2]])
    assert np.allclose(mode_spread(pred, prob, k=3), [4.0])
    assert np.allclose(mode_spread(pred, prob, k=2), [3.0])
    collapsed = np.repeat(pred[:, :1], 3, axis=1)
    assert np.allclose(mode_spread(collapsed, prob), [0.0])
    with pytest.raises(ValueError, match="NaN"):
        mode_spread(np.full((1, 3, 2, 2), np.nan), prob)
