"""Does a brief stage-1 training teach the reward drivability? The reward ordering by cell class.

Trains stage 1 briefly (STEPS, default 70) on 96 synthetic junction scenes (the ``small`` config) and
prints the mean stage-1 reward per coarse cell class (``goirl_ref.reward_probe.reward_ordering``:
demonstrated, road ahead, off-road, blocked, before / after blocking) on 40 scenes of
``junction_barricade_set(seed=7)``, at initialisation and after training.

    python benchmarks/reward_probe.py [STEPS]
"""
from __future__ import annotations

import argparse
import sys
import tempfile

import numpy as np
from threadpoolctl import threadpool_limits

from goirl_ref import experiments as ex, model
from goirl_ref.reward_probe import ordering_table, reward_ordering
from goirl_ref.scene import synthetic
from goirl_ref.scene.barricade import block
from goirl_ref.scene.barricade_data import junction_barricade_set
from goirl_ref.scene.preprocess import preprocess


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("steps", nargs="?", type=int, default=70, help="stage-1 training steps")
    steps = parser.parse_args(argv).steps
    with threadpool_limits(1):
        rng = np.random.default_rng(0)
        pool = (synthetic.make_scenarios(rng, 48, layout="t_junction")
                + synthetic.make_scenarios(rng, 48, layout="crossing")
                + synthetic.make_scenarios(rng, 16, layout="y_split"))
        pool = [pool[i] for i in np.random.default_rng(1).permutation(len(pool))]
        train_s, val_s = pool[:96], pool[96:]
        test, cases, counts = junction_barricade_set(40, seed=7)
        print("junction set:", counts)
        base = model.GoIRLConfig.named("small")
        settings = ex.RunSettings(stage1_steps=steps, batch_size=4, lr=3e-3, validate_every=steps, n_val=16, seed=0)
        test_scenes, kept, _ = ex.prepare(test, base)
        by_id = {id(s): c for s, c in zip(test, cases)}
        blocked = [preprocess(block(s, by_id[id(s)].polygon), base.preprocess) for s in kept]
        regions = [sc.to_agent_frame(by_id[id(s)].polygon) for s, sc in zip(kept, test_scenes)]
        train_scenes, _, _ = ex.prepare(train_s, base)
        val_scenes, _, _ = ex.prepare(val_s, base)
        params1 = ex.train_stage1(train_scenes, val_scenes, base, tempfile.mkdtemp(prefix="probe_"), settings,
                                  progress=False)
        init = model.init_goirl(np.random.default_rng([0, 1]), base)[0]
        for tag, p in (("init", init), (f"{steps} steps (best val)", params1)):
            r = reward_ordering(p, test_scenes, base, blocked, regions)
            print(f"\n{tag}: blocked change {r['blocked_change']:+.3f}, {r['n_scenes']} scenes")
            print(ordering_table(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
