"""Benchmark: peak memory and step time of training with the scenes in memory and in the scene cache.

For each size of the training split (``--sizes``) and each way of holding the scenes, one fresh process
does what ``train`` / ``run`` do before and during training: lists the train and val splits and
preprocesses them (``experiments.prepare_split``: ``memory`` keeps every Scenario and SceneInputs in
lists, the stage-1 memo a dict; ``cache`` builds the scene cache in ``<data>/scene_cache/`` and keeps the
memo in a ``RowStore`` file; ``cache, reused`` opens the folder the ``cache`` process wrote, as the next
run on the same data does), trains stage 1 for ``--steps`` steps of 4 scenes, then stage 2 for
``--steps`` steps on the stage-1 memo of the scenes those steps draw. It reports the process's peak
resident set (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) after preparing and at the end, the
preparation time, the wall time per stage-1 and stage-2 step (the one validation at the last step
included) and what the cache adds to a step: reading 4 training scenes (``scenes[i]``) and the 4 rows
of the memo (``Stage1Memo.rows``), mean of 20 batches. All rows print side by side with the load average,
and below them the size of one scene's stage-1 memo row and of one scene file of the cache.

The training split of size N holds N files that cycle through ``--base`` generated scenes (hard links
named anew), so a large split costs no generation time; every file is read, preprocessed and held
separately, as distinct scenes would be.

    python benchmarks/bench_memory.py [--sizes 500 5000] [--base 500] [--steps 4] [--config small_da2]
        [--json PATH] [--doc docs/benchmarks.md]
    python benchmarks/bench_memory.py --quick        # 40 and 400 scenes, 2 steps: about 2 minutes
    python benchmarks/bench_memory.py --render benchmarks/results/bench_memory.json [--doc docs/benchmarks.md]

Data goes to ``--data-root`` (default: a temporary folder, removed at the end). Writes
benchmarks/results/bench_memory.json (``--json``: the rows, the settings, and the command, date, CPU model,
cores and load average at the start and end); ``--doc FILE`` also writes the table and that line between
``<!-- bench:memory -->`` and ``<!-- /bench:memory -->`` of FILE; ``--render JSON`` measures nothing and
writes the block of a saved result. A ``--quick`` block says it is a check that the script runs.
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_common import end_provenance, provenance_line, start_provenance, write_doc_block

MODES = ("memory", "cache", "cache, reused")
RESULTS = Path(__file__).resolve().parent / "results" / "bench_memory.json"
BLOCK = "memory"            # docs/benchmarks.md: <!-- bench:memory --> ... <!-- /bench:memory -->


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024       # Linux: kilobytes


def _mean_ms(fn, batches) -> float:
    t0 = time.perf_counter()
    for idx in batches:
        fn(idx)
    return 1e3 * (time.perf_counter() - t0) / len(batches)


def child(data: Path, mode: str, steps: int, config_name: str) -> dict:
    """One measurement in this (fresh) process; returns the figures as a dict."""
    from threadpoolctl import threadpool_limits

    from goirl_ref import commands, experiments as ex, model

    config = model.GoIRLConfig.named(config_name)
    settings = ex.RunSettings(stage1_steps=steps, stage2_steps=steps, batch_size=4, validate_every=steps,
                              checkpoint_every=steps, n_val=8)
    root = commands.scene_cache_root(mode != "memory", data)
    t0 = time.perf_counter()
    splits = {split: ex.prepare_split(ex.load_split_scenarios(data, split, lazy=root is not None), config, root)
              for split in ("train", "val")}
    out = {"prepare_s": time.perf_counter() - t0, "peak_after_prepare_mb": _peak_mb()}
    (train, _, _), (val, _, _) = splits["train"], splits["val"]
    with tempfile.TemporaryDirectory() as run, threadpool_limits(1):
        t0 = time.perf_counter()
        params1 = ex.train_stage1(train, val, config, run, settings, progress=False)
        out["stage1_step_s"] = (time.perf_counter() - t0) / steps
        memo = ex.Stage1Memo(params1, train, config, settings.batch_size)
        t0 = time.perf_counter()
        ex.train_stage2(params1, train, val, config, run, settings, cache=memo, progress=False)
        out["stage2_step_s"] = (time.perf_counter() - t0) / steps
        rng = np.random.default_rng(0)
        out["read_scenes_ms"] = _mean_ms(lambda idx: [train[int(i)] for i in idx],
                                         [rng.choice(len(train), 4, replace=False) for _ in range(20)])
        encoded = np.array(sorted(memo.done._where if hasattr(memo.done, "_where") else memo.done))
        out["memo_rows_ms"] = _mean_ms(memo.rows, [rng.choice(encoded, 4) for _ in range(20)])
        row = memo.done[int(encoded[0])]
        out["memo_row_mb"] = sum(a.nbytes for v in row.values() for a in (v if isinstance(v, tuple) else [v])
                                 if isinstance(a, np.ndarray)) / 2**20
    if root is not None:                                # the scene files of the training split on disk
        out["scene_file_kb"] = sum(f.stat().st_size for f in train.folder.glob("scene_*.bin")) / len(train) / 1024
    out["peak_mb"] = _peak_mb()
    return out


def make_data(root: Path, sizes, base: int) -> dict:
    """``root/base`` generated (``base`` training scenes, 8 val, 4 test) and ``root/n<size>``: a train split of
    ``size`` hard links cycling through the base scenes, val linked as it is. Returns {size: folder}."""
    from goirl_ref.scene.synthetic.dataset import generate_dataset
    generate_dataset(root / "base", n_train=base, n_val=8, n_test=4, seed=0, progress=False, report=False)
    folders = {}
    for size in sizes:
        folder = root / f"n{size}"
        for split, n in (("train", size), ("val", None)):
            sources = sorted((root / "base" / split).glob("*.npz"))
            (folder / split).mkdir(parents=True, exist_ok=True)
            for k in range(len(sources) if n is None else n):
                target = folder / split / f"scene_{k:06d}.npz"
                if not target.exists():
                    os.link(sources[k % len(sources)], target)
        folders[size] = folder
    return folders


def table(rows: list) -> str:
    lines = ["| train scenes | scenes held | peak RSS after prepare (MB) | peak RSS (MB) | prepare (s) | "
             "stage-1 step (s) | stage-2 step (s) | read 4 scenes (ms) | memo rows, 4 scenes (ms) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['size']} | {r['mode']} | {r['peak_after_prepare_mb']:.0f} | {r['peak_mb']:.0f} | "
                     f"{r['prepare_s']:.1f} | {r['stage1_step_s']:.2f} | {r['stage2_step_s']:.2f} | "
                     f"{r['read_scenes_ms']:.2f} | {r['memo_rows_ms']:.2f} |")
    return "\n".join(lines)


def summary(result: dict) -> list:
    """The lines the script prints and its doc block holds: the setting, the table, one memo row's and one
    scene file's size, and each way's peak RSS from the small to the large split."""
    st, rows = result["settings"], result["rows"]
    small, large = st["sizes"]
    lines = [f"Config {st['config']}; {st['steps']} steps of 4 scenes per stage; train splits of {small} and {large} "
             f"files cycling through {st['base']} generated scenes; one process per row; {result['seconds']:.0f} s in "
             "all.", "", table(rows), "",
             f"A stage-1 memo row (one scene's stage-1 outputs): {rows[0]['memo_row_mb']:.2f} MB; a scene file of "
             f"the cache: {rows[1]['scene_file_kb']:.0f} kB on disk (mean over the {rows[1]['size']} training scenes)."]
    for mode in MODES:
        a, b = (next(r for r in rows if r["size"] == s and r["mode"] == mode) for s in (small, large))
        lines.append(f"{mode}: peak RSS x{b['peak_mb'] / a['peak_mb']:.2f} from {small} to {large} training scenes.")
    return lines


def markdown(result: dict) -> str:
    """The block of docs/benchmarks.md: the provenance line, then ``summary`` (the list items as a list)."""
    lines = summary(result)
    head, rest = lines[:-len(MODES)], lines[-len(MODES):]
    return "\n".join([provenance_line(result.get("provenance")), ""] + head + [""] + [f"- {x}" for x in rest]) + "\n"


def measure(args) -> dict:
    """Every row, each in a fresh process, on data made for it; the result dict ``summary`` reads."""
    t0 = time.time()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folders = make_data(Path(args.data_root or tmp), args.sizes, args.base)
        for size, data in folders.items():
            for mode in MODES:
                cmd = [sys.executable, __file__, "--child", str(data), mode, "--steps", str(args.steps),
                       "--config", args.config]
                res = subprocess.run(cmd, capture_output=True, text=True)
                if res.returncode:
                    raise SystemExit(f"bench_memory: {mode} at {size} scenes failed:\n{res.stderr}")
                rows.append({"size": size, "mode": mode, **json.loads(res.stdout.strip().splitlines()[-1])})
    return {"settings": {"config": args.config, "steps": args.steps, "sizes": list(args.sizes), "base": args.base},
            "rows": rows, "seconds": time.time() - t0}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs=2, default=[500, 5000], metavar=("SMALL", "LARGE"))
    parser.add_argument("--base", type=int, default=500, help="distinct generated training scenes")
    parser.add_argument("--steps", type=int, default=4, help="steps of 4 scenes per stage")
    parser.add_argument("--config", default="small_da2")
    parser.add_argument("--quick", action="store_true", help="--sizes 40 400 --base 40 --steps 2")
    parser.add_argument("--data-root", default=None)
    parser.add_argument("--json", type=Path, default=RESULTS, help="result file (default benchmarks/results/"
                                                                   "bench_memory.json)")
    parser.add_argument("--doc", type=Path, default=None, help="a markdown file with the bench:memory markers")
    parser.add_argument("--render", type=Path, default=None, metavar="JSON",
                        help="measure nothing: print the block of a saved bench_memory.json (and write it to --doc)")
    parser.add_argument("--child", nargs=2, metavar=("DATA", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.base, args.steps = [40, 400], 40, 2
    if args.child:
        print(json.dumps(child(Path(args.child[0]), args.child[1], args.steps, args.config)))
        return 0
    if args.render is not None:
        result = json.loads(args.render.read_text())
    else:
        provenance = start_provenance("bench_memory.py", argv, args.quick)
        result = measure(args)
        result["provenance"] = end_provenance(provenance)
        p = result["provenance"]
        print(f"load average {p['load_start'][0]:.2f} at the start, {p['load_end'][0]:.2f} at the end")
        print("\n".join(summary(result)))
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    text = markdown(result)
    if args.render is not None or args.doc is not None:
        print(text)
    if args.doc is not None:
        write_doc_block(args.doc, BLOCK, text)
        print(f"updated {args.doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
