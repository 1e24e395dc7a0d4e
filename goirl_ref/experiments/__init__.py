"""The paper's experiments in miniature: training both stages, baselines, ablations, the barricade.

Everything a command of ``python -m goirl_ref`` runs lives in this package; ``model.py`` holds the maths.
Each module does one job and imports only the ones before it::

    data        a split's scenarios read and preprocessed, the stage-1 memo (``Stage1Memo``)
    training    ``RunSettings``; stage 1, stage 2 and both BCs, each kept by validation; their predictions
    evaluation  every trained model and the baselines on the test scenes (``evaluate_all``), the row names
    reports     results.json / results.md / per_scene.npz, the paired bootstrap, the barricade table

Their public names are re-exported here (``from goirl_ref import experiments as ex; ex.evaluate_all(...)``).

Run folder layout (all resumable: a rerun skips or continues what is there)::

    <run>/config.json                 GoIRLConfig + run settings
    <run>/stage1/                     checkpoint.npz, log.json, best.npz (picked by validation NLL)
    <run>/stage2_<ablation>/          the same for each decoder variant (Table 4), best by val brier-minFDE6
    <run>/bc/                         agent-feature BC (from scratch), best by val brier-minFDE6
    <run>/bc_grid/                    grid BC on the frozen stage 1, best by val brier-minFDE6
    <run>/results/                    results.json, results.md, per_scene.npz, figures/*.png

"Picked by validation": every ``validate_every`` steps the model is scored on the validation split and
the best parameters so far are kept in ``best.npz``; the test split is only read by ``evaluate``.
"""
from goirl_ref.experiments import data, training, evaluation, reports  # noqa: F401
from goirl_ref.experiments.data import Stage1Memo, load_split_scenarios, prepare, prepare_split  # noqa: F401
from goirl_ref.experiments.training import (  # noqa: F401
    STUDY_SETTINGS, RunSettings, bc_grid_predict_all, bc_predict_all, kept_validation, load_best, log_steps,
    stage1_shard_loss, train_bc, train_bc_grid, train_stage1, train_stage2, training_record,
)
from goirl_ref.experiments.evaluation import (  # noqa: F401
    BC_NAMES, CV_FIT, FIGURE_METHODS, LANE_ROUTES, SNAPPED, demonstration_fde_all, evaluate_all, fit_cv_grid,
    goirl_predict_all,
)
from goirl_ref.experiments.reports import (  # noqa: F401
    BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, barricade_table, bootstrap_differences, split_per_scene, training_table,
    write_results,
)
