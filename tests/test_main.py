"""The command line (``goirl_ref.__main__``): bad input gives one line on stderr and status 2, the
traceback only with --debug, and the "no scenarios" hint fits the flag that was used."""
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from goirl_ref.__main__ import build_parser, main
from goirl_ref.model import ABLATIONS


def train_argv(tmp_path, *source):
    return ["train", "--stage", "1", "--run", str(tmp_path / "run"), *source]


def test_missing_data_prints_one_line_and_exits_2(tmp_path, capsys):
    assert main(train_argv(tmp_path, "--data", str(tmp_path / "nothing"))) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("goirl_ref train: error: ")
    assert "no scenarios in" in lines[0] and "generate --out" in lines[0] and "Traceback" not in captured.err


def test_missing_av2_dir_hint_speaks_of_av2_folders(tmp_path, capsys):
    assert main(train_argv(tmp_path, "--av2-dir", str(tmp_path / "av2"))) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("goirl_ref train: error: ") and len(err.splitlines()) == 1
    assert "no scenarios in" in err and "--av2-dir expects" in err and "scenario_<id>.parquet" in err
    assert "generate" not in err


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_shows_the_traceback(tmp_path, where):
    argv = train_argv(tmp_path, "--data", str(tmp_path / "nothing"))
    argv = ["--debug", *argv] if where == "before" else [*argv, "--debug"]
    with pytest.raises(ValueError, match="no scenarios in"):
        main(argv)


def test_the_process_exits_with_status_2_and_one_line(tmp_path):
    res = subprocess.run([sys.executable, "-m", "goirl_ref", *train_argv(tmp_path, "--data", str(tmp_path))],
                         capture_output=True, text=True)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [res.stderr.strip()]
    assert res.stderr.startswith("goirl_ref train: error: load_split_scenarios: no scenarios in ")


def test_ablation_choices_are_the_models():
    args = build_parser().parse_args(["train", "--stage", "2", "--ablation", "no_bezier"])
    assert args.ablation == "no_bezier" and not args.debug
    train = build_parser()._subparsers._group_actions[0].choices["train"]
    ablation = next(a for a in train._actions if a.dest == "ablation")
    assert tuple(ablation.choices) == tuple(ABLATIONS)


def test_run_ablations_flag_sets_the_trained_variants():
    from goirl_ref import commands, experiments as ex
    parse = lambda *a: commands._settings(build_parser().parse_args(["run", "--data", "d", *a]))  # noqa: E731
    assert parse().ablations == ("full", "paper")
    assert parse("--ablations", "all").ablations == tuple(ABLATIONS)
    assert parse().validate_every == 150 and parse("--validate-every", "50").validate_every == 50
    assert parse("--steps", "250").stage1_steps == parse("--steps", "250").stage2_steps == 250
    assert parse("--steps", "250").agent_bc_steps == 500            # the agent BC: GoIRL's total budget
    assert ex.RunSettings().agent_bc_steps == 2400 and ex.RunSettings(bc_steps=7).agent_bc_steps == 7
    assert parse("--ablations", "no_refine", "full", "no_refine").ablations == ("no_refine", "full")
    with pytest.raises(SystemExit):
        parse("--ablations", "no_such_variant")


def test_each_command_keeps_only_its_own_options_in_the_settings():
    """``_settings``: evaluate has only --seed; train has the sizes but no --ablations; defaults elsewhere."""
    from goirl_ref import commands, experiments as ex
    default = ex.RunSettings()
    evaluate = commands._settings(build_parser().parse_args(["evaluate", "--seed", "4"]))
    assert evaluate == replace(default, seed=4)
    train = commands._settings(build_parser().parse_args(["train", "--stage", "1", "--steps", "7", "--workers", "2",
                                                          "--batch-size", "3"]))
    assert train == replace(default, stage1_steps=7, stage2_steps=7, workers=2, batch_size=3, seed=0)
    assert commands.run_settings(default) == default                       # nothing given: the base
    assert commands.run_settings(default, steps=0, ablations=[]) == default


def test_every_command_has_its_main_in_commands():
    from goirl_ref import commands
    names = build_parser()._subparsers._group_actions[0].choices
    assert set(names) == {"demo", "generate", "train", "run", "evaluate", "convert-sensor-logs", "evaluate-real",
                          "checkpoint", "benchmark"}
    for name in names:
        assert callable(getattr(commands, name.replace("-", "_") + "_main")), name


def test_checkpoint_of_an_unfinished_run_prints_one_line_and_writes_nothing(tmp_path, capsys):
    argv = ["checkpoint", "--run", str(tmp_path / "run"), "--data", str(tmp_path), "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("goirl_ref checkpoint: error: write_checkpoint: ") and "results.json is missing" in err
    assert len(err.splitlines()) == 1 and not (tmp_path / "o").exists()


def test_evaluate_real_on_a_folder_without_a_run_prints_one_line(tmp_path, capsys):
    argv = ["evaluate-real", "--run", str(tmp_path / "nothing"), "--logs", str(tmp_path), "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("goirl_ref evaluate-real: error: ") and "not a run folder" in err
    assert len(err.splitlines()) == 1 and not (tmp_path / "o").exists()


def test_main_records_the_command_it_was_given(monkeypatch):
    """Results name the command that made them, also when a script calls ``main`` in its own process."""
    import goirl_ref.__main__ as cli
    seen = {}

    def fake_run(args):
        seen["command"] = args.command_line
        return 0
    monkeypatch.setattr(cli, "run_command", fake_run)
    assert main(["run", "--data", "d", "--seed", 3]) == 0
    assert seen["command"] == "python -m goirl_ref run --data d --seed 3"


def test_demo_refuses_a_folder_of_another_config(tmp_path, capsys):
    """A demo folder whose config.json lacks a field of the model's config is not resumed."""
    import json
    from goirl_ref.commands import DEMO_CONFIG
    from goirl_ref.model import GoIRLConfig
    old = json.loads(GoIRLConfig.named(DEMO_CONFIG).to_json())
    del old["stage2"]["predict_cluster_on"]                     # a config without one of the fields
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert main(["demo", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "another model config" in err and "--out NEW_DIR" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "data").exists()                     # refused before generating anything


def test_demo_folder_with_retired_fields_off_is_the_same_config(tmp_path):
    """``model.RETIRED_FIELDS`` at the value the code always uses do not make a folder another config;
    at another value the folder is refused (``model.drop_retired_fields``)."""
    import json
    from goirl_ref.commands import DEMO_CONFIG, _refuse_other_config
    from goirl_ref.model import GoIRLConfig
    config = GoIRLConfig.named(DEMO_CONFIG)
    old = json.loads(config.to_json())
    old["stage1"].update(occupancy_channel=False, barricade_augment=0.0, da_edge_norm=False)
    (tmp_path / "config.json").write_text(json.dumps(old))
    _refuse_other_config(tmp_path, config, "python -m goirl_ref demo")           # no error: the same model
    old["stage1"]["barricade_augment"] = 0.5
    (tmp_path / "config.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match=r"stage1\.barricade_augment = 0\.5"):
        _refuse_other_config(tmp_path, config, "python -m goirl_ref demo")


def test_dtype_flag_makes_a_float32_run_folder_and_refuses_a_mix(tmp_path):
    """``train`` / ``run --dtype float32``: both stages' dtype in the run's config.json; resuming keeps it;
    asking another dtype of an existing folder is a ValueError, not a run in two float types."""
    from goirl_ref.commands import _config_for
    for command in ("train", "run"):
        argv = [command, "--run", str(tmp_path / "x"), "--dtype", "float32"] + (["--stage", "1"] if command == "train" else [])
        assert build_parser().parse_args(argv).dtype == "float32"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "--dtype", "float16"])
    config = _config_for(tmp_path / "r", dtype="float32")
    assert (config.stage1.dtype, config.stage2.dtype) == ("float32", "float32")
    again = _config_for(tmp_path / "r")                                     # resuming: the folder's dtype
    assert again == config and _config_for(tmp_path / "r", dtype="float32") == config
    with pytest.raises(ValueError, match="trained in float32 .* not float64"):
        _config_for(tmp_path / "r", dtype="float64")
    assert _config_for(tmp_path / "d").stage1.dtype == "float64"           # the default


def test_train_stage_bc_takes_its_steps_and_stage_bc_grid_needs_stage1(tmp_path, monkeypatch, capsys):
    """``train --stage bc --steps N`` trains the agent BC N steps (a run's ``--steps N`` gives it 2 N);
    ``train --stage bc_grid`` on a folder without a trained stage 1 is one line, before any data is read."""
    from goirl_ref import commands, experiments as ex
    seen = {}
    monkeypatch.setattr(commands, "_splits", lambda *a, **k: {"train": ([], []), "val": ([], [])})
    monkeypatch.setattr(ex, "train_bc", lambda *a, **k: seen.setdefault("steps", a[4].agent_bc_steps))
    assert main(["train", "--stage", "bc", "--run", tmp_path / "run", "--steps", 7]) == 0
    assert seen["steps"] == 7
    assert main(["train", "--stage", "bc_grid", "--run", tmp_path / "run"]) == 2
    err = capsys.readouterr().err
    assert "stage1: no best.npz (train this stage first)" in err and len(err.strip().splitlines()) == 1
def test_config_flag_of_an_existing_folder_must_be_the_one_it_was_trained_with(tmp_path, capsys):
    """``--config`` (default None: not given) makes a new folder's model; for a folder that has a config.json
    another name is refused, naming both, and the same name or no flag resumes it."""
    import json
    from dataclasses import replace
    from goirl_ref.commands import _config_for
    from goirl_ref.model import RUN_CONFIG, GoIRLConfig
    assert build_parser().parse_args(["run"]).config is None
    assert build_parser().parse_args(["train", "--stage", "1"]).config is None
    assert _config_for(tmp_path / "new") == GoIRLConfig.named(RUN_CONFIG)       # no flag, new folder: the default
    run = tmp_path / "r"
    small = _config_for(run, "small")
    assert small == GoIRLConfig.named("small") != GoIRLConfig.named(RUN_CONFIG)
    assert _config_for(run) == small and _config_for(run, "small") == small      # resuming
    with pytest.raises(ValueError, match="r was trained with config small, not --config paper: drop --config"):
        _config_for(run, "paper")
    f32 = _config_for(tmp_path / "f", "small", dtype="float32")                   # the name in another dtype
    assert _config_for(tmp_path / "f", "small") == f32
    with pytest.raises(ValueError, match="trained with config small, not --config small_da2"):
        _config_for(tmp_path / "f", "small_da2")
    hand = tmp_path / "h"
    hand.mkdir()
    (hand / "config.json").write_text(replace(GoIRLConfig.named("small"), bc_hidden=7).to_json())
    with pytest.raises(ValueError, match="trained with a config that is none of small, paper, small_da2 .*"
                                         "not --config small"):
        _config_for(hand, "small")
    assert _config_for(hand).bc_hidden == 7
    before = (run / "config.json").read_text()                                   # the command line: one line, 2
    assert main(["run", "--run", str(run), "--config", "paper", "--data", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "was trained with config small, not --config paper" in err, err
    assert (run / "config.json").read_text() == before
    assert json.loads(before) == json.loads(small.to_json())


def test_demo_scores_the_pretrained_checkpoint_beside_the_short_training(tmp_path, monkeypatch, capsys):
    """A tiny demo (1 step per stage, 3 test scenes): the checkpoint's row leads the table under its label, its
    numbers are ``checkpoint.toy_metrics`` of the same scenes, the demo-trained row is labelled with its steps,
    the bootstrap compares the checkpoint with the rest, the barricade table and figures have both, and the
    time line names every phase."""
    import json
    from goirl_ref import commands, experiments as ex
    from goirl_ref.checkpoint import PRETRAINED_NAME, load_pretrained, toy_metrics
    monkeypatch.setattr(commands, "DEMO_SETTINGS", ex.RunSettings(
        stage1_steps=1, stage2_steps=1, bc_steps=1, batch_size=2, validate_every=1, n_val=2, n_barricade=1,
        ablations=("full",)))
    monkeypatch.setattr(commands, "DEMO_SIZES", dict(n_train=2, n_val=2, n_test=3))
    assert main(["demo", "--out", str(tmp_path)]) == 0
    trained = "GoIRL (trained in the demo, 1 steps)"
    assert PRETRAINED_NAME == "GoIRL (pre-trained checkpoint)"
    result = json.loads((tmp_path / "results" / "results.json").read_text())
    rows = result["metrics"]
    assert list(rows)[:3] == [PRETRAINED_NAME, trained, f"{trained}, modes snapped to lane routes"]
    assert "GoIRL" not in rows and "training" not in rows[PRETRAINED_NAME] and "training" in rows[trained]
    config, params1, params2 = load_pretrained()
    test = ex.prepare(ex.load_split_scenarios(tmp_path / "data", "test"), config)[0]
    assert len(test) == result["meta"]["n_test"] == 3
    expected = toy_metrics(config, params1, params2, test, seed=0)
    got = rows[PRETRAINED_NAME]["k6"]
    np.testing.assert_allclose([got["min_fde"], got["miss"], got["brier_min_fde"]],
                               [expected["min_fde6"], expected["mr6"], expected["brier_min_fde6"]], rtol=1e-12)
    assert result["reference"] == PRETRAINED_NAME and trained in result["differences"]
    assert PRETRAINED_NAME not in result["differences"] and "nearest neighbour" in result["differences"]
    table = (tmp_path / "results" / "results.md").read_text()
    lines = table.splitlines()
    first = lines.index(next(line for line in lines if line.startswith("| method | minADE6"))) + 2
    assert lines[first].startswith(f"| {PRETRAINED_NAME} | {got['min_ade']:.3f} | {got['min_fde']:.3f} |")
    assert lines[first + 1].startswith(f"| {trained} | {rows[trained]['k6']['min_ade']:.3f} |")
    assert f"## {PRETRAINED_NAME} - method: paired cluster bootstrap" in table
    barricade_part = table.split("## Barricade")[1]
    assert f"| {PRETRAINED_NAME} |" in barricade_part and f"| {trained} |" in barricade_part
    barricade = result["barricade"][PRETRAINED_NAME]
    assert 0 <= barricade["mass_before"] <= 1 and 0 <= barricade["plan_share_after"] <= 1
    for name in ("predictions.png", "barricade.png"):
        assert (tmp_path / "results" / "figures" / name).stat().st_size > 1000
    line = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("demo seconds"))
    for phase in ("checkpoint", "generate", "preprocess", "train", "stage 1", "stage 2 full", "grid BC", "agent BC",
                  "evaluate", "test metrics", "barricade", "results + figures", "total", "load average"):
        assert f"{phase} " in line, (phase, line)
