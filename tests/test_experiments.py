"""The experiment runner end to end on a tiny generated dataset, the CLI, and resuming after a crash."""
from dataclasses import replace
import json
import subprocess
import sys

import numpy as np
import pytest

from goirl_ref import bc, commands, experiments as ex, model, nn, viz
from goirl_ref.metrics import load_per_scene
from goirl_ref.model import GoIRLConfig
from goirl_ref.scene.synthetic.dataset import generate_dataset
from goirl_ref.scene.preprocess import PreprocessConfig

# a 40 x 40 m grid (10 x 10 MDP, horizon 10) and 50 evaluation plans keep these runs to seconds
BASE = GoIRLConfig()
TINY = replace(BASE, preprocess=PreprocessConfig(grid_size=40, horizon=10),
               stage1=replace(BASE.stage1, fine_size=40, coarse_size=10, horizon=10, n_iters=10), stage2=replace(BASE.stage2, n_plans_eval=50))


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data")
    generate_dataset(out, n_train=8, n_val=4, n_test=6, seed=5, progress=False, report=False)
    return out


def test_cli_help_for_every_command():
    for cmd in ([], ["demo"], ["generate"], ["train"], ["run"], ["evaluate"], ["benchmark"]):
        res = subprocess.run([sys.executable, "-m", "goirl_ref", *cmd, "--help"], capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        assert "usage: python -m goirl_ref" in res.stdout


def _record_panels(monkeypatch):
    """Every ``viz.plot_prediction_scene`` call of the figure writers, as its title (they still draw)."""
    titles = []

    def recorded(*args, **kwargs):
        ax = plot(*args, **kwargs)
        titles.append(ax.get_title())
        return ax
    plot = viz.plot_prediction_scene
    monkeypatch.setattr(viz, "plot_prediction_scene", recorded)
    return titles


def test_tiny_dataset_run_writes_every_result(tiny_data, tmp_path, monkeypatch):
    panels = _record_panels(monkeypatch)
    settings = ex.RunSettings(stage1_steps=2, stage2_steps=3, batch_size=2, validate_every=2,
                              n_val=2, n_barricade=4, ablations=("full", "no_refine"), lr=2e-3)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text(TINY.to_json())      # the run reads its config from here
    commands.dataset_run(tmp_path / "run", settings, data_dir=tiny_data, command="dataset_run in a test")
    result = json.loads((tmp_path / "run" / "results" / "results.json").read_text())
    rows = result["metrics"]
    bc_agent, bc_grid = "BC (agent feature, from scratch)", "BC (stage-1 grid features, frozen encoder)"
    assert ex.BC_NAMES == {"bc": bc_agent, "bc_grid": bc_grid}
    expected = {"GoIRL", "GoIRL (no refine)", bc_agent, bc_grid, "nearest neighbour", ex.LANE_ROUTES, ex.CV_FIT, ex.SNAPPED,
                "constant velocity (K=6: speed x yaw rate)", "constant velocity (K=1)"}
    assert set(rows) == expected and result["meta"]["command"] == "dataset_run in a test"
    for name, row in rows.items():
        for k in ("k6", "k1"):
            values = np.array(list(row[k].values()))
            assert np.all(np.isfinite(values)) and np.all(values >= 0), name
        assert row["k6"]["min_fde"] <= row["k1"]["min_fde"] + 1e-9, name     # more modes never hurt minFDE
    cv1 = rows["constant velocity (K=1)"]
    assert cv1["k6"]["brier"] == 0.0 and cv1["k6"]["min_fde"] == cv1["k1"]["min_fde"]
    table = (tmp_path / "run" / "results" / "results.md").read_text()
    assert all(f"| {name} |" in table for name in expected)
    # budgets: the agent BC from scratch gets GoIRL's total (2 + 3 steps), the grid BC the decoder's (3);
    # each trained row reports its kept step and its validation curve (every 2 steps and the last)
    steps = {"GoIRL": 3, "GoIRL (no refine)": 3, bc_agent: 5, bc_grid: 3}
    for name, n in steps.items():
        t = rows[name]["training"]
        validated = list(range(2, n, 2)) + [n]
        assert t["steps"] == t["last_step"] == n and t["kept_step"] in validated, name
        assert [step for step, _ in t["curve"]] == validated, name
        assert t["val_brier_min_fde6"] == dict(t["curve"])[t["kept_step"]], name
        assert f"| {name} | {n} | {t['kept_step']} |" in table
    assert "training" not in rows["nearest neighbour"]
    barricade = result["barricade"]
    assert barricade["n_scenes"] > 0
    for name in ("GoIRL", bc_agent, bc_grid, ex.LANE_ROUTES, "CV-6", ex.CV_FIT):
        assert 0 <= barricade[name]["mass_before"] <= 1 and 0 <= barricade[name]["mass_after"] <= 1, name
        assert f"| {name} |" in table.split("## Barricade")[1], name
    for name in ("CV-6", ex.CV_FIT):                  # histories only: blind to the block
        assert barricade[name]["mass_after"] == barricade[name]["mass_before"], name
    routes = barricade[ex.LANE_ROUTES]                # drops the blocked routes while another stays free
    assert routes["mass_after"] <= routes["mass_before"] and routes["mass_remaining_after"] >= routes["mass_remaining_before"]
    # per-scene values of every row (their means are the table's) and GoIRL - method for every other row
    ids, per_scene = load_per_scene(tmp_path / "run" / "results" / "per_scene.npz")
    assert len(ids) == result["meta"]["n_test"] and set(per_scene) == expected
    for name, values in per_scene.items():
        assert np.mean(values["min_fde6"]) == pytest.approx(rows[name]["k6"]["min_fde"], rel=1e-12)
        assert np.mean(values["mr6"]) == pytest.approx(rows[name]["k6"]["miss"], rel=1e-12, abs=1e-15)
    assert set(result["differences"]) == expected - {"GoIRL"}
    assert all(f"| {name} | " in table.split("| GoIRL - method |")[1] for name in expected - {"GoIRL"})
    assert (tmp_path / "run" / "results" / "figures" / "predictions.png").stat().st_size > 1000
    # predictions.png: a row per method of FIGURE_METHODS (at most 4), each of 4 test scenes in a panel
    assert ex.FIGURE_METHODS == ("GoIRL", bc_agent, bc_grid, ex.LANE_ROUTES)
    # a title: the method (wrapped at 40 characters), the scene's source, its ground-truth manoeuvre
    methods = [" ".join(t.split("\n")[:-2]) for t in panels[:16]]
    assert methods == [name for name in ex.FIGURE_METHODS for _ in range(4)]
    assert all(t.split("\n")[-1].startswith("ground truth: ") for t in panels[:16])
    assert [t.split("\n")[0] for t in panels[16:]][:2] == ["GoIRL: before", "GoIRL: blocked"]   # barricade.png
    # every stage kept its best parameters and a log with a validation entry
    for stage in ("stage1", "stage2_full", "stage2_no_refine", "bc", "bc_grid"):
        log = json.loads((tmp_path / "run" / stage / "log.json").read_text())
        assert log["validation"] and log["step"] > 0
        assert (tmp_path / "run" / stage / "best.npz").exists()
        keys = ("nll", "goal_mass_within_1") if stage == "stage1" else ("min_ade6", "min_fde6", "mr6", "brier_min_fde6")
        for entry in log["validation"]:
            assert all(np.isfinite(entry[k]) for k in keys), (stage, entry)


def test_train_stage_bc_grid_reads_the_trained_stage1(tiny_data, tmp_path):
    """``train --stage bc_grid`` after ``train --stage 1`` trains ``--steps`` steps into ``<run>/bc_grid/``
    and keeps the best by validation brier-minFDE6 (without a stage 1: test_main)."""
    from goirl_ref.__main__ import main
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(TINY.to_json())
    argv = lambda stage: ["train", "--stage", stage, "--run", run, "--data", tiny_data, "--steps", 2,  # noqa: E731
                          "--batch-size", 2, "--validate-every", 1]
    assert main(argv("1")) == 0 and main(argv("bc_grid")) == 0
    log = json.loads((run / "bc_grid" / "log.json").read_text())
    assert log["step"] == 2 and [v["step"] for v in log["validation"]] == [1, 2]
    kept = ex.kept_validation(run / "bc_grid")
    assert kept["brier_min_fde6"] == min(v["brier_min_fde6"] for v in log["validation"])
    assert set(ex.load_best(run / "bc_grid")) == set(bc.init_bc_grid(np.random.default_rng(0), TINY))


def test_side_by_side_run_gives_the_same_numbers_as_one_process(tiny_data, tmp_path):
    """BC beside the GoIRL stages and the barricade experiment beside the metrics (a forked process):
    every checkpoint and every reported number equals the one-process run."""
    base = ex.RunSettings(stage1_steps=2, stage2_steps=2, bc_steps=2, batch_size=2, validate_every=2,
                          n_val=2, n_barricade=3, ablations=("full",))
    results = {}
    for name, together in (("one", False), ("two", True)):
        run = tmp_path / name
        run.mkdir()
        (run / "config.json").write_text(TINY.to_json())
        commands.dataset_run(run, replace(base, side_by_side=together), data_dir=tiny_data)
        results[name] = json.loads((run / "results" / "results.json").read_text())
    assert results["one"]["metrics"] == results["two"]["metrics"]
    assert results["one"]["barricade"] == results["two"]["barricade"]
    for stage in ("stage1", "stage2_full", "bc", "bc_grid"):
        a, b = nn.load_npz(tmp_path / "one" / stage / "best.npz"), nn.load_npz(tmp_path / "two" / stage / "best.npz")
        assert set(a) == set(b)
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"{stage} {key}")


def test_stage1_training_resumes_after_a_crash_exactly(tiny_data, tmp_path, monkeypatch):
    config = TINY
    scenes, _, _ = ex.prepare(ex.load_split_scenarios(tiny_data, "train"), config)
    val, _, _ = ex.prepare(ex.load_split_scenarios(tiny_data, "val"), config)
    settings = ex.RunSettings(stage1_steps=3, batch_size=2, validate_every=0, checkpoint_every=1, n_val=2)
    ex.train_stage1(scenes, val, config, tmp_path / "straight", settings, progress=False)

    real = model.stage1_loss
    calls = {"n": 0}

    def crash_on_second(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("simulated crash")
        return real(*a, **k)

    monkeypatch.setattr(model, "stage1_loss", crash_on_second)
    with pytest.raises(RuntimeError, match="simulated crash"):
        ex.train_stage1(scenes, val, config, tmp_path / "crashed", settings, progress=False)
    monkeypatch.setattr(model, "stage1_loss", real)
    saved = nn.load_npz(tmp_path / "crashed" / "stage1" / "checkpoint.npz")
    assert int(saved["step"]) == 1                                  # nothing checkpointed was lost
    ex.train_stage1(scenes, val, config, tmp_path / "crashed", settings, progress=False)
    a = nn.load_npz(tmp_path / "straight" / "stage1" / "checkpoint.npz")
    b = nn.load_npz(tmp_path / "crashed" / "stage1" / "checkpoint.npz")
    assert set(a) == set(b)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)   # bit-identical continuation


def test_missing_split_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="no scenarios in"):
        ex.load_split_scenarios(tmp_path, "train")


def test_stage1_memo_equals_the_precomputed_cache(tiny_data):
    config = TINY
    scenes, _, _ = ex.prepare(ex.load_split_scenarios(tiny_data, "train"), config)
    params1 = model_init(config)
    full = ex.Stage1Memo(params1, scenes, config, batch_size=3).all()
    memo = ex.Stage1Memo(params1, scenes, config)
    for idx in ([2, 0], [0, 5, 2], slice(1, 4)):
        got = memo.rows(idx)
        rows = np.arange(len(scenes))[idx]
        want = {k: v[rows] for k, v in full.items()}
        assert set(got) == set(want)
        for k in want:
            np.testing.assert_allclose(got[k], want[k], rtol=1e-12, atol=1e-12, err_msg=k)
    assert sorted(memo.done) == [0, 1, 2, 3, 5]          # each scene encoded once, only when drawn


def model_init(config):
    from goirl_ref.model import init_goirl
    return init_goirl(np.random.default_rng(0), config)[0]


def test_stage1_memo_of_given_outputs_encodes_nothing(tiny_data):
    config = TINY
    scenes, _, _ = ex.prepare(ex.load_split_scenarios(tiny_data, "train"), config)
    full = ex.Stage1Memo(model_init(config), scenes, config).all()
    edited = {**full, "reward": full["reward"] - 1.0}
    memo = ex.Stage1Memo.of_outputs(edited)
    assert memo.params1 is None and memo.all() is edited
    for idx in ([3, 1], slice(0, 2)):
        got = memo.rows(idx)
        for k in full:
            np.testing.assert_array_equal(got[k], edited[k][idx], err_msg=k)


def test_stage1_with_two_workers_takes_the_single_process_steps(tiny_data, tmp_path):
    """``RunSettings.workers = 2``: each minibatch is split over 2 loky processes; in float64 the
    trained parameters equal the one-process run's (the per-step gradients agree to ~1e-16)."""
    config = replace(TINY, stage1=replace(TINY.stage1, dtype="float64"))
    scenes, _, _ = ex.prepare(ex.load_split_scenarios(tiny_data, "train"), config)
    settings = ex.RunSettings(stage1_steps=3, batch_size=3, validate_every=0, checkpoint_every=10, n_val=2)
    one = ex.train_stage1(scenes, scenes, config, tmp_path / "one", settings, progress=False)
    two = ex.train_stage1(scenes, scenes, config, tmp_path / "two", replace(settings, workers=2), progress=False)
    assert set(one) == set(two)
    for k in one:
        assert np.allclose(two[k], one[k], rtol=1e-9, atol=1e-12), k
    assert max(np.abs(one[k] - model.init_goirl(np.random.default_rng([0, 1]), config)[0][k]).max() for k in one) > 1e-4
    with pytest.raises(ValueError, match="workers must be an int >= 1"):
        ex.train_stage1(scenes, scenes, config, tmp_path / "bad", replace(settings, workers=0), progress=False)


def test_named_configs():
    """small / paper / small_da2 (the small model on the 2-m drivable-area lattice); unknown names refused."""
    small, paper, da2 = (GoIRLConfig.named(n) for n in ("small", "paper", "small_da2"))
    assert small == GoIRLConfig() and small.preprocess.da_resolution == 1.0
    assert (da2.preprocess.da_resolution, da2.preprocess.adaptor_max_distance) == (2.0, 1.5)
    assert replace(da2, preprocess=small.preprocess) == small                 # nothing else differs
    assert paper.stage2.decoder_hidden == 128 and paper.preprocess.da_resolution == 1.0 and paper.bc_hidden == 128
    assert GoIRLConfig.from_json(da2.to_json()) == da2
    with pytest.raises(ValueError, match="unknown config"):
        GoIRLConfig.named("tiny")


@pytest.mark.parametrize("section, field, off, on", [("stage1", "occupancy_channel", False, True),
                                                     ("stage1", "barricade_augment", 0.0, 0.5),
                                                     ("stage1", "da_edge_norm", False, True),
                                                     ("stage2", "zero_init_refine", False, True),
                                                     ("stage2", "proposal_wta", False, True),
                                                     ("stage2", "train_agent_fusion", False, True)])
def test_config_json_with_a_retired_field(section, field, off, on):
    """A run folder's config.json written with a retired switch loads at the value the code always
    uses (the same model) and is refused, naming the field, at any other value."""
    raw = json.loads(GoIRLConfig.named("small_da2").to_json())
    assert model.RETIRED_FIELDS[section][field] == off and field not in raw[section]
    raw[section][field] = off
    assert GoIRLConfig.from_json(json.dumps(raw)) == GoIRLConfig.named("small_da2")
    assert raw[section][field] == off                                   # the parsed input is not changed
    raw[section][field] = on
    with pytest.raises(ValueError, match=rf"^GoIRLConfig.from_json: {section}\.{field} = {on!r}: a model trained "
                                         r"with a switch this code does not have \(it loads only at "):
        GoIRLConfig.from_json(json.dumps(raw))
