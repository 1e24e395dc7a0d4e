"""Does a brief stage-1 training teach the reward drivability? The reward ordering by cell class.

Trains stage 1 briefly (STEPS, default 70) on 96 synthetic junction scenes, three times (the paper's
configuration, ``occupancy_channel``, ``barricade_augment = 0.5``), and prints the mean stage-1 reward
per coarse cell class (``goirl_ref.reward_probe.reward_ordering``: demonstrated, road ahead, off-road,
blocked, before / after blocking) on 40 scenes of ``junction_barricade_set(seed=7)``, at initialisation
and after training.

    python benchmarks/reward_probe.py [STEPS]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import replace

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
    parser.add_argument("steps", nargs="?", type=int, default=70, help="stage-1 steps of each training")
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
        for name, s1 in (("paper", {}), ("occupancy_channel", {"occupancy_channel": True}),
                         ("barricade_augment=0.5", {"barricade_augment": 0.5})):
            config = replace(base, stage1=replace(base.stage1, **s1))
            train_scenes, _, _ = ex.prepare(train_s, config)
            val_scenes, _, _ = ex.prepare(val_s, config)
            run = tempfile.mkdtemp(prefix="probe_")
            # barricade_augment > 0: train_stage1 blocks the training scenarios itself (augment_barricades, seed 0)
            params1 = ex.train_stage1(train_scenes, val_scenes, config, run, settings, progress=False,
                                      scenarios=train_s)
            init = model.init_goirl(np.random.default_rng([0, 1]), config)[0]
            for tag, p in (("init", init), (f"{steps} steps (best val)", params1)):
                r = reward_ordering(p, test_scenes, config, blocked, regions)
                print(f"\n{name}, {tag}: blocked change {r['blocked_change']:+.3f}, {r['n_scenes']} scenes")
                print(ordering_table(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
