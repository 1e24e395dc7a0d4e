"""evaluate-real: the report says how many windows and that they are correlated; bad run folders are named."""
import pytest

from goirl_ref.real_eval import evaluate_real, results_markdown

ROW = {"k6": {"min_ade": 1.0, "min_fde": 2.0, "miss": 0.5, "brier_min_fde": 2.5, "brier": 0.5},
       "k1": {"min_ade": 3.0, "min_fde": 4.0, "miss": 1.0, "brier_min_fde": 4.0, "brier": 0.0}}


def test_results_markdown_states_counts_and_correlation():
    meta = {"command": "python -m goirl_ref evaluate-real", "run": "r", "logs": "l", "n_train": 96,
            "windows_per_log": {"3bffdcff-c3a7": 678, "adcf7d18-0510": 308}, "n_windows": 986, "n_evaluated": 980,
            "skipped": {"focal off the grid": 6}, "n_observed": 20, "n_future": 30, "stride": 10,
            "n_moving": 230, "moving_distance_m": 5.0}
    md = results_markdown({"meta": meta, "metrics": {"CV-1": ROW}, "metrics_moving": {"CV-1": ROW}})
    assert "Windows: 986 (3bffdcff: 678, adcf7d18: 308;" in md and "980 are evaluated" in md
    assert "**Overlapping windows are correlated**: consecutive windows of one log share 40 of their 50 steps" in md
    assert "230 of 980 windows" in md
    assert md.count("| CV-1 | 1.000 | 2.000 | 0.500 | 2.500 | 0.500 | 4.000 |") == 2
    md = results_markdown({"meta": {**meta, "stride": 50}, "metrics": {"CV-1": ROW}})
    assert "windows of one log share their agents (not their time steps)" in md and "Moving" not in md


def test_evaluate_real_names_a_folder_that_is_not_a_run(tmp_path):
    with pytest.raises(ValueError, match="not a run folder"):
        evaluate_real(tmp_path, tmp_path, tmp_path / "out")
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(ValueError, match="no train/ split"):
        evaluate_real(tmp_path, tmp_path, tmp_path / "out")
