"""Check: stage-2 outputs and gradients are the same bits in two checkouts (a speed-up must not move a float64 bit).

``record OUT.npz`` runs, on four preprocessed toy scenes (``toy_data/``) with seeded random parameters, for the
configs ``small_da2`` (full, paper), ``small`` (no_bezier, no_recurrent, no_refine, no_p_mcmc) and ``paper``
(full, paper), in float64 and float32: the prediction path (``model.predict_from_stage1``, L = n_plans_eval and
601), a training step (``model.stage2_loss_and_grads``: loss and every gradient) and the decoded demonstration
(``model.decode_demonstration``); and the benchmark's random inputs (``bench_stage2.make_inputs``: ``predict`` at
L = 600 and a training step at L = 64). ``compare A.npz B.npz`` lists every array that is not ``np.array_equal``.

    git stash / checkout the base;  PYTHONPATH=$PWD python benchmarks/stage2_bits.py record /tmp/base.npz
    back on the branch;             PYTHONPATH=$PWD python benchmarks/stage2_bits.py record /tmp/new.npz
    python benchmarks/stage2_bits.py compare /tmp/base.npz /tmp/new.npz      # exit 1 if a float64 array differs

BLAS runs on one thread (as every command of the package does).
"""
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CASES = (("small_da2", "full"), ("small_da2", "paper"), ("small", "no_bezier"), ("small", "no_recurrent"),
         ("small", "no_refine"), ("small", "no_p_mcmc"), ("paper", "full"), ("paper", "paper"))
ZERO_INIT = ("proposal.phi.1.", "proposal.oneshot.1.", "refine.reg.")     # zero-initialised output layers


def model_arrays(out: dict, scenarios) -> None:
    """The model-level prediction, training step and decoded demonstration of every case into ``out``."""
    from goirl_ref import model as m
    from goirl_ref.scene.preprocess import preprocess
    for name, ablation in CASES:
        for dtype in ("float64", "float32"):
            base = m.GoIRLConfig.named(name, ablation)
            config = replace(base, stage2=replace(base.stage2, dtype=dtype))
            rng = np.random.default_rng(0)
            scenes = [preprocess(s, config.preprocess) for s in scenarios]
            params1, params2 = m.init_goirl(rng, config)
            params2 = {k: (0.3 * rng.normal(size=v.shape) if k.startswith(ZERO_INIT) and not v.any() else v)
                       for k, v in params2.items()}
            grids = (scenes[0].coarse_grid, scenes[0].fine_grid)
            s1out = m.stage1_outputs(params1, scenes, config)
            tag = f"{name}/{ablation}/{dtype}"
            for n_plans in (None, 601):
                outputs = m.predict_from_stage1(params2, s1out, grids, config, np.random.default_rng(1), n_plans)[2]
                for field, value in outputs["stage2"]._asdict().items():
                    if value is not None:
                        out[f"{tag}/predict{n_plans}/{field}"] = value
            gt = m.focal_future(scenes, config.stage2.t_f)[0]
            loss, _, grads = m.stage2_loss_and_grads(params2, s1out, gt, grids, config, np.random.default_rng(2))
            out[f"{tag}/train/loss"] = np.array(loss)
            out.update({f"{tag}/train/grad/{k}": v for k, v in grads.items()})
            out[f"{tag}/demo/trajectory"], out[f"{tag}/demo/proposal"] = m.decode_demonstration(params2, s1out, grids,
                                                                                                 config)
            print(tag, flush=True)


def bench_arrays(out: dict) -> None:
    """``predict`` at L = 600 and a training step at L = 64 on bench_stage2's random inputs, paper switches."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_stage2 import as_float32, load_twin, make_inputs, numpy_step
    from goirl_ref.decoder import Stage2Config, init_stage2, predict
    from goirl_ref.model import PAPER_SWITCHES
    twin = load_twin()
    for dtype in ("float64", "float32"):
        config = replace(Stage2Config(), **PAPER_SWITCHES, dtype=dtype)
        rng = np.random.default_rng(0)
        train, infer = make_inputs(rng, twin, 2, 64), make_inputs(rng, twin, 1, 600)
        if dtype == "float32":
            train, infer = as_float32(train), as_float32(infer)
        params = init_stage2(rng, config, 128, 32, 32)
        gt = twin.random_gt(rng, 2, config.t_f).astype(dtype)
        for field, value in predict(params, infer, config)._asdict().items():
            if value is not None:
                out[f"bench/{dtype}/predict/{field}"] = value
        loss, grads = numpy_step(params, train, gt, config)
        out[f"bench/{dtype}/train/loss"] = np.array(loss)
        out.update({f"bench/{dtype}/train/grad/{k}": v for k, v in grads.items()})


def record(path) -> None:
    from threadpoolctl import threadpool_limits
    from goirl_ref.scene.npz import load_scenario_npz
    scenarios = [load_scenario_npz(f) for f in sorted((ROOT / "toy_data").glob("*.npz"))[:4]]
    out = {}
    with threadpool_limits(1):
        model_arrays(out, scenarios)
        bench_arrays(out)
    np.savez(path, **out)
    print(f"wrote {len(out)} arrays to {path}")


def compare(path_a, path_b) -> int:
    """Prints the arrays that differ (dtype, largest difference relative to the largest |value|); returns the
    number of them recorded in a float64 run."""
    a, b = np.load(path_a), np.load(path_b)
    if set(a.files) != set(b.files):
        raise ValueError(f"stage2_bits: the files hold different arrays: {sorted(set(a.files) ^ set(b.files))[:5]}")
    differ = [k for k in a.files if a[k].dtype != b[k].dtype or not np.array_equal(a[k], b[k])]
    for k in differ:
        x, y = a[k].astype(np.float64), b[k].astype(np.float64)
        print(f"  {k}: {a[k].dtype} / {b[k].dtype}, max |difference| / max |value| "
              f"{np.max(np.abs(x - y)) / max(np.max(np.abs(x)), 1e-300):.2e}")
    n64 = sum(1 for k in differ if "/float64/" in k)
    print(f"{len(a.files)} arrays: {len(differ)} differ, {n64} of them float64")
    return n64


def main():
    if len(sys.argv) == 3 and sys.argv[1] == "record":
        record(sys.argv[2])
    elif len(sys.argv) == 4 and sys.argv[1] == "compare":
        sys.exit(1 if compare(sys.argv[2], sys.argv[3]) else 0)
    else:
        raise SystemExit(__doc__.split("\n\n")[2])


if __name__ == "__main__":
    main()
