"""The README's figure: the pre-trained checkpoint's six modes on committed toy junction scenes.

    python benchmarks/readme_figure.py [--out docs/figures/predictions.png] [--n 3]

Loads ``toy_data/checkpoint`` (``checkpoint.load_pretrained``), predicts on the committed toy scenes
(``checkpoint.toy_split``, plan seed ``checkpoint.TOY_PLAN_SEED``, as ``toy_metrics`` does) and draws, with
``viz.plot_prediction_scene``, the ``n`` scenes whose focal car turns (else any), fitted to what they show.
The figure is this script's output: rerun it after re-writing the checkpoint.
"""
import argparse
import sys
from pathlib import Path

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from goirl_ref import model, viz  # noqa: E402
from goirl_ref.checkpoint import PRETRAINED_NAME, TOY_PLAN_SEED, load_pretrained, toy_split  # noqa: E402
from goirl_ref.experiments import Stage1Memo, goirl_predict_all  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def pick_scenes(scenes, n: int) -> list:
    """Indices of up to ``n`` scenes, those whose ground truth turns left or right first, in file order."""
    turning = [i for i, s in enumerate(scenes) if viz.ground_truth_maneuver(s) in ("left", "right")]
    rest = [i for i in range(len(scenes)) if i not in turning]
    return (turning + rest)[:n]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "figures" / "predictions.png")
    parser.add_argument("--n", type=int, default=3, help="scenes in the figure (default 3)")
    args = parser.parse_args(argv)
    if args.n < 1:
        parser.error(f"--n must be at least 1, got {args.n}")
    config, params1, params2 = load_pretrained()
    scenes, _ = toy_split(config)
    with threadpool_limits(1):
        pred, prob = goirl_predict_all(params2, Stage1Memo(params1, scenes, config), scenes, config,
                                       seed=TOY_PLAN_SEED, progress=False)
    gt, _ = model.focal_future(scenes, config.stage2.t_f)
    picked = pick_scenes(scenes, args.n)
    fig, axes = plt.subplots(1, len(picked), figsize=(4.6 * len(picked), 4.8), squeeze=False)
    for ax, i in zip(axes[0], picked):
        view = viz.fit_view(scenes[i].agent_history[0], gt[i], pred[i])
        viz.plot_prediction_scene(scenes[i], pred[i], prob[i], ax=ax, ground_truth=gt[i], method=PRETRAINED_NAME,
                                  view=view)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out} ({len(picked)} scenes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
