"""benchmarks/barricade_levers.py: the validation scores a run kept, and the mean ± sd over seeds."""
import json
from pathlib import Path

import numpy as np
import pytest
from helpers import benchmark_script



def _script():
    return benchmark_script("barricade_levers")


def _fake_run(folder: Path, nll_best_step, s2_best_step):
    """A run folder holding only the stage logs validation_of reads: step 10 and 20 of each stage."""
    for stage, best, entries in (
            ("stage1", nll_best_step, [{"step": 10, "nll": 5.0}, {"step": 20, "nll": 4.0}]),
            ("stage2_full", s2_best_step, [{"step": 10, "min_fde6": 2.5, "mr6": 0.5, "brier_min_fde6": 3.0},
                                           {"step": 20, "min_fde6": 2.0, "mr6": 0.25, "brier_min_fde6": 2.75}])):
        (folder / stage).mkdir(parents=True)
        (folder / stage / "best.json").write_text(json.dumps({"score": 0.0, "step": best}))
        (folder / stage / "log.json").write_text(json.dumps({"validation": entries}))


def test_validation_of_reads_the_kept_steps(tmp_path):
    bl = _script()
    _fake_run(tmp_path / "a", 20, 10)
    assert bl.validation_of(tmp_path / "a") == {"nll": 4.0, "min_fde6": 2.5, "mr6": 0.5, "brier_min_fde6": 3.0}
    _fake_run(tmp_path / "b", 30, 10)
    with pytest.raises(ValueError, match="names step 30"):
        bl.validation_of(tmp_path / "b")


def test_combine_gives_mean_and_sd_over_seeds(tmp_path):
    bl = _script()
    dirs = []
    for seed, (nll, fde, before, after) in enumerate([(4.0, 2.0, 0.2, 0.1), (5.0, 3.0, 0.4, 0.3)]):
        row = {"validation": {"nll": nll, "min_fde6": fde, "mr6": 0.5, "brier_min_fde6": fde + 0.5},
               "metrics": {"GoIRL": {"k6": {"min_fde": fde, "miss": 0.5, "brier_min_fde": fde + 0.5}}},
               "barricade": {"GoIRL": {"mass_before": before, "mass_after": after}}}
        d = tmp_path / f"s{seed}"
        d.mkdir()
        (d / "barricade_levers.json").write_text(json.dumps({"meta": {"seed": seed}, "rows": {"default": row}}))
        dirs.append(d)
    text = bl.combine(dirs, tmp_path / "out")
    table = json.loads((tmp_path / "out" / "barricade_levers_seeds.json").read_text())["table"]["default"]
    assert table["val stage-1 NLL"] == [4.0, 5.0]
    np.testing.assert_allclose(table["relative drop"], [0.5, 0.25])
    assert f"4.500 ± {np.std([4.0, 5.0], ddof=1):.3f}" in text          # mean ± sample sd of the two seeds
    assert "| default |" in (tmp_path / "out" / "barricade_levers_seeds.md").read_text()
    with pytest.raises(ValueError, match="another seed"):
        bl.combine([dirs[0], dirs[0]], tmp_path / "out2")


def test_reused_steps_reads_what_the_stages_were_trained_with(tmp_path):
    """--reuse refuses a run trained at other sizes than the study's (e.g. the dataset run's 1200 steps)."""
    bl = _script()
    assert (bl.LEVER_SETTINGS.stage1_steps, bl.LEVER_SETTINGS.stage2_steps, bl.LEVER_SETTINGS.validate_every) == \
        (250, 300, 50)                                # experiments.STUDY_SETTINGS (docs/studies.md)
    for stage, steps in (("stage1", 750), ("stage2_full", 600)):
        (tmp_path / stage).mkdir()
        (tmp_path / stage / "log.json").write_text(json.dumps(
            {"config": {"stage1_steps": 750, "stage2_steps": steps, "validate_every": 150}, "validation": []}))
    assert bl.reused_steps(tmp_path) == {"stage1_steps": 750, "stage2_steps": 600, "validate_every": 150}
    assert bl.reused_steps(tmp_path / "missing") == {}


def test_variants_change_only_the_grids():
    """``default`` is the small config; ``coarse_da`` the 2-m lattice; ``fine_mdp`` 2-m MDP cells, 50 x 50."""
    from goirl_ref.model import GoIRLConfig
    bl = _script()
    small = GoIRLConfig.named("small")
    assert bl.VARIANTS == ("default", "fine_mdp", "coarse_da")
    assert bl.variant_config("default") == small and bl.describe("default") == "none (the paper)"
    assert bl.variant_config("coarse_da") == GoIRLConfig.named("small_da2")
    fine = bl.variant_config("fine_mdp")
    assert (fine.preprocess.coarse_factor, fine.stage1.coarse_size, fine.stage1.horizon) == (2, 50, 30)
    assert bl.describe("coarse_da") == "da_resolution=2.0, adaptor_max_distance=1.5"
