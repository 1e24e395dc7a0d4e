"""Paired cluster bootstrap and the clusters read from scenario ids (metrics.paired_bootstrap, cluster_of)."""
import json

import numpy as np
import pytest

from goirl_ref.metrics import (cluster_of, difference_table, interval_cell, paired_bootstrap, paired_differences,
                               per_scene_metrics)


def test_one_cluster_per_scene_is_the_ordinary_bootstrap():
    rng = np.random.default_rng(3)
    a, b = rng.normal(2.0, 1.0, 40), rng.normal(1.5, 1.0, 40)
    got = paired_bootstrap(a, b, np.arange(40), n_boot=2000, seed=11)
    draws = np.random.default_rng(11).integers(0, 40, size=(2000, 40))        # the ordinary bootstrap, by hand
    means = np.array([np.mean((a - b)[row]) for row in draws])
    low, high = np.percentile(means, [2.5, 97.5])
    assert got["mean"] == pytest.approx(np.mean(a - b), rel=1e-12)
    assert got["low"] == pytest.approx(low, rel=1e-12) and got["high"] == pytest.approx(high, rel=1e-12)
    assert (got["n_scenes"], got["n_clusters"], got["n_boot"], got["level"]) == (40, 40, 2000, 0.95)
    assert paired_bootstrap(a, b, np.arange(40), n_boot=2000, seed=11) == got        # deterministic
    assert paired_bootstrap(a, b, np.arange(40), n_boot=2000, seed=12) != got


def test_hand_case_three_scenes():
    # d = (0, 0, 3): a resample's mean is k with k ~ Binomial(3, 1/3) copies of the 3 drawn:
    # P(k = 0) = 8/27 > 2.5 %, P(k = 3) = 1/27 = 3.7 % > 2.5 %, so the 95 % interval is [0, 3]
    got = paired_bootstrap([1.0, 2.0, 5.0], [1.0, 2.0, 2.0], ["x", "y", "z"], n_boot=20000, seed=0)
    assert got["mean"] == pytest.approx(1.0, rel=1e-12)
    assert (got["low"], got["high"]) == (0.0, 3.0)


def test_clustering_widens_the_interval_of_correlated_scenes():
    # 20 clusters of 10 scenes: d = cluster effect (sd 1) + scene noise (sd 0.1); scenes of a cluster are
    # nearly copies, so the evidence is 20 draws, not 200
    rng = np.random.default_rng(0)
    effect = rng.normal(0.0, 1.0, 20)
    clusters = np.repeat(np.arange(20), 10)
    d = effect[clusters] + rng.normal(0.0, 0.1, 200)
    clustered = paired_bootstrap(d, np.zeros(200), clusters, n_boot=4000, seed=1)
    per_scene = paired_bootstrap(d, np.zeros(200), np.arange(200), n_boot=4000, seed=1)
    width = lambda r: r["high"] - r["low"]                                                 # noqa: E731
    cluster_means = d.reshape(20, 10).mean(axis=1)
    expected = 2 * 1.96 * cluster_means.std() / np.sqrt(20)          # the normal interval of 20 cluster means
    assert width(clustered) == pytest.approx(expected, rel=0.15)
    assert width(per_scene) == pytest.approx(2 * 1.96 * d.std() / np.sqrt(200), rel=0.15)
    assert width(clustered) > 2.5 * width(per_scene)                   # sqrt(10) = 3.2 in theory
    assert clustered["mean"] == per_scene["mean"] == pytest.approx(d.mean(), rel=1e-12)


def test_constant_difference_gives_a_zero_width_interval():
    rng = np.random.default_rng(2)
    b = rng.uniform(0.0, 5.0, 30)
    got = paired_bootstrap(b + 0.7, b, np.arange(30) // 3, n_boot=500, seed=0)
    assert got["mean"] == pytest.approx(0.7, abs=1e-12)
    assert got["low"] == pytest.approx(0.7, abs=1e-12) and got["high"] == pytest.approx(0.7, abs=1e-12)


@pytest.mark.parametrize("a, b, clusters, kw, msg", [
    (np.zeros(3), np.zeros(4), np.arange(3), {}, "one length"),
    (np.zeros(3), np.zeros(3), np.arange(2), {}, "one length"),
    (np.zeros((3, 1)), np.zeros((3, 1)), np.arange(3), {}, "one length"),
    (np.array([0.0, np.nan, 1.0]), np.zeros(3), np.arange(3), {}, "NaN"),
    (np.zeros(3), np.array([0.0, np.inf, 1.0]), np.arange(3), {}, "NaN"),
    (np.zeros(0), np.zeros(0), np.arange(0), {}, "no scenes"),
    (np.zeros(3), np.zeros(3), np.arange(3), {"n_boot": 0}, "n_boot"),
    (np.zeros(3), np.zeros(3), np.arange(3), {"level": 1.0}, "level"),
])
def test_bad_input_raises(a, b, clusters, kw, msg):
    with pytest.raises(ValueError, match=msg):
        paired_bootstrap(a, b, clusters, **kw)


def test_cluster_of_synthetic_and_sensor_ids():
    assert cluster_of("traffic-00a1b2c3d4-007") == "traffic-00a1b2c3d4"
    assert cluster_of("syn-t_junction-a247d653cd-028") == "syn-t_junction-a247d653cd"   # a layout prefix
    log, track = "3bffdcff-c3a7-38b6-a0f2-64196d130958", "5b2f2a9e-1f0c-4d0a-9a5e-2b1c9b0d7e11"
    assert cluster_of(f"{log}_010_{track}") == cluster_of(f"{log}_000_{track}") == f"{log}_{track}"
    assert cluster_of(f"{log}_1200_{track}") == f"{log}_{track}"                         # start past 999
    assert cluster_of(f"{log}_010_{track}") != cluster_of(f"{log}_010_other-track")
    assert cluster_of("my_log_020_abc") == "my_log_abc"
    # an Argoverse 2 motion-forecasting scenario (a UUID) is its own cluster
    assert cluster_of("0000b0f9-99f9-4a1f-a231-5be9e4c523f7") == "0000b0f9-99f9-4a1f-a231-5be9e4c523f7"
    with pytest.raises(ValueError, match="non-empty str"):
        cluster_of("")


def test_paired_differences_and_table():
    gt = np.zeros((4, 3, 2))
    gt[:, :, 0] = [1.0, 2.0, 3.0]
    good = np.repeat(gt[:, None], 2, axis=1).copy()
    good[:, 1] += 10.0                                              # mode 1 far off, mode 0 exact
    bad = good + [0.0, 3.0]                                         # every mode 3 m off: FDE 3, a miss
    prob = np.tile([0.5, 0.5], (4, 1))
    per_scene = {"GoIRL": per_scene_metrics(good, prob, gt), "CV": per_scene_metrics(bad, prob, gt)}
    np.testing.assert_allclose(per_scene["CV"]["min_fde6"], 3.0, rtol=1e-12)
    np.testing.assert_array_equal(per_scene["CV"]["mr6"], 1.0)
    np.testing.assert_allclose(per_scene["GoIRL"]["brier_min_fde6"], 0.25, rtol=1e-12)
    diff = paired_differences(per_scene, ["r0", "r0", "r1", "r1"], n_boot=100)
    assert set(diff) == {"CV"} and diff["CV"]["mr6"]["mean"] == -1.0 and diff["CV"]["mr6"]["n_clusters"] == 2
    assert diff["CV"]["min_fde6"]["low"] == pytest.approx(-3.0, rel=1e-12)
    table = difference_table(diff)
    assert "| GoIRL - method | minFDE6 | MR6 | brier-minFDE6 |" in table
    assert "| CV | -3.000 [-3.000, -3.000] | -1.000 [-1.000, -1.000] | -3.000 [-3.000, -3.000] |" in table
    assert paired_differences({"CV": per_scene["CV"]}, np.arange(4)) == {}


def test_write_results_keeps_per_scene_values_and_the_difference_table(tmp_path):
    from goirl_ref import experiments as ex
    from goirl_ref.metrics import load_per_scene
    ids = [f"traffic-{run:010x}-{focal:03d}" for run in range(5) for focal in range(3)]      # 5 runs x 3 focals
    rng = np.random.default_rng(0)
    fde = {"GoIRL": rng.uniform(0, 4, 15), "BC": rng.uniform(1, 5, 15), "new row": rng.uniform(0, 4, 15)}
    summary = dict(min_ade=1.0, min_fde=2.0, miss=0.5, brier_min_fde=2.5, brier=0.5)
    rows = {name: {"k6": summary, "k1": summary,
                   "per_scene": {"scenario_id": ids, "min_fde6": v, "mr6": (v > 2).astype(float),
                                 "brier_min_fde6": v + 0.5}} for name, v in fde.items()}
    rows["no per-scene row"] = {"k6": summary, "k1": summary}
    result = ex.write_results(tmp_path, rows, {}, {"command": "c", "n_test": 15, "seed": 0})
    saved_ids, saved = load_per_scene(tmp_path / "per_scene.npz")
    assert saved_ids == ids and list(saved) == ["GoIRL", "BC", "new row"]
    np.testing.assert_array_equal(saved["BC"]["min_fde6"], fde["BC"])
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk == result and "per_scene" not in on_disk["metrics"]["GoIRL"]
    expected = paired_bootstrap(fde["GoIRL"], fde["BC"], [cluster_of(i) for i in ids],
                                n_boot=ex.BOOTSTRAP_RESAMPLES, seed=ex.BOOTSTRAP_SEED)
    assert on_disk["differences"]["BC"]["min_fde6"] == expected and expected["n_clusters"] == 5
    assert set(on_disk["differences"]) == {"BC", "new row"}
    md = (tmp_path / "results.md").read_text()
    assert "| GoIRL - method | minFDE6 | MR6 | brier-minFDE6 |" in md
    assert f"| BC | {interval_cell(expected)} |" in md and "| new row | " in md
    assert "over the 15 scenes" in md and "5 clusters" in md
    rows["BC"]["per_scene"] = {**rows["BC"]["per_scene"], "scenario_id": ids[::-1]}
    with pytest.raises(ValueError, match="'BC' was scored on other scenes"):
        ex.write_results(tmp_path, rows, {}, {})


def test_load_per_scene_names_a_missing_field(tmp_path):
    from goirl_ref.metrics import load_per_scene
    np.savez(tmp_path / "x.npz", scenario_id=np.array(["a"]), methods=np.array(["GoIRL"]), min_fde6=np.zeros((1, 1)))
    with pytest.raises(ValueError, match="no field 'mr6'"):
        load_per_scene(tmp_path / "x.npz")
