"""Command line of goirl-ref: ``python -m goirl_ref {demo,generate,train,evaluate,run,convert-sensor-logs,evaluate-real,checkpoint,benchmark} --help``.

This module parses; ``commands.<command>_main`` runs each command. A ``ValueError`` (bad input: a
missing folder, a malformed file, a config that does not fit) prints one line, ``goirl_ref <command>:
error: <message>``, to stderr and exits with status 2; ``--debug`` (before or after the command) shows
the traceback instead."""
from __future__ import annotations

import argparse
import sys


def _add_data_args(p, default_data="data/synthetic"):
    p.add_argument("--data", default=default_data,
                   help="folder of a generated dataset (train/ val/ test/ splits of .npz scenes)")
    p.add_argument("--av2-dir", default=None,
                   help="folder of real Argoverse 2 scenarios (train/ val/ test/ with one folder per "
                        "scenario) to use instead of --data")
    p.add_argument("--no-scene-cache", action="store_true",
                   help="hold every preprocessed scene (and its stage-1 outputs) in memory instead of the scene "
                        "cache: by default they are kept on disk in <data>/scene_cache/ (or <av2-dir>/scene_cache/), "
                        "read one batch at a time and reused by the next command on the same data and config "
                        "(same numbers either way)")
    p.add_argument("--scene-cache-dir", default=None, metavar="DIR",
                   help="keep the scene cache in DIR instead of beside the data (e.g. data on a read-only disk)")


DEBUG_HELP = "on an error, show the full traceback instead of one line"
ALLOW_STALE_HELP = ("go on with a data folder whose manifest says it was made with other settings or "
                    "other generator code (mixed or stale data; the results then do not match the code)")


def _add_allow_stale(p):
    p.add_argument("--allow-stale", action="store_true", help=ALLOW_STALE_HELP)


def _add_window_args(p):
    p.add_argument("--n-observed", type=int, default=20)
    p.add_argument("--n-future", type=int, default=30)
    p.add_argument("--stride", type=int, default=10, help="sweeps between window starts")


def build_parser() -> argparse.ArgumentParser:
    from goirl_ref.model import ABLATIONS, CONFIG_NAMES, RUN_CONFIG
    from goirl_ref.parallel import BACKENDS
    config_help = (f"model of a new run folder (default {RUN_CONFIG}: the small widths on a 2-m drivable-area "
                   "lattice; small: the same on the paper's 1-m lattice; paper: the paper's widths, App. A); a "
                   "folder keeps the one it was trained with and refuses another")
    backend_help = ("where --workers shards run: loky (processes on this machine, the default) or dask (the "
                    "workers of a Dask cluster; needs dask and distributed installed, and --scheduler)")
    scheduler_help = "address of the Dask scheduler for --backend dask, e.g. tcp://HOST:8786"
    parser = argparse.ArgumentParser(prog="python -m goirl_ref", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    debug = argparse.ArgumentParser(add_help=False)        # --debug also after the command
    debug.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", required=True)

    def add_command(name, **kwargs):
        return sub.add_parser(name, parents=[debug], **kwargs)

    p = add_command("demo", help="generate a small set, train both stages briefly, evaluate them beside the "
                                 "pre-trained checkpoint (toy_data/checkpoint), write figures and a results "
                                 "table (about 2 minutes on 2 cores)")
    p.add_argument("--out", default="runs/demo", help="output folder")
    p.add_argument("--seed", type=int, default=0)

    p = add_command("generate", help="write synthetic train/val/test splits and a realism report")
    p.add_argument("--out", default="data/synthetic")
    p.add_argument("--n-train", type=int, default=2000)
    p.add_argument("--n-val", type=int, default=300)
    p.add_argument("--n-test", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--focal-mix", choices=("synthetic", "real"), default="synthetic",
                   help="focal kinematics: moving cars only (synthetic), or the shares of moving / slow / starting "
                        "/ stopping / parked focals measured on real Argoverse 2 logs (real)")
    p.add_argument("--real-maps", default=None, metavar="PATH",
                   help="an Argoverse 2 log_map_archive_*.json or a folder of them: traffic runs on crops of "
                        "these real maps join the layout mix (with --real-map-share)")
    p.add_argument("--real-map-share", type=float, default=0.0, metavar="F",
                   help="share of the traffic runs on real-map crops, in [0, 1] (default 0: synthetic layouts only)")
    _add_allow_stale(p)

    p = add_command("train", help="train stage 1 (encoders + reward, MaxEnt) or stage 2 (decoder)")
    _add_data_args(p)
    p.add_argument("--stage", choices=("1", "2", "bc", "bc_grid"), required=True,
                   help="1: encoders + reward head (MaxEnt); 2: decoder on the frozen stage 1; bc: the "
                        "behaviour-cloning baseline on the agent feature (its own encoder, from scratch, "
                        "stage-1 + stage-2 steps); bc_grid: behaviour cloning on the frozen stage 1's grid "
                        "features (needs a trained stage 1, stage-2 steps)")
    p.add_argument("--run", default="runs/default", help="run folder (checkpoints, logs); resumes if present")
    p.add_argument("--config", default=None, choices=CONFIG_NAMES,
                   help=config_help)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--validate-every", type=int, default=None, help="steps between validations (default 150)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None,
                   help="stage 1: worker processes sharing each minibatch (data-parallel; default 1)")
    p.add_argument("--backend", default=None, choices=BACKENDS, help=backend_help)
    p.add_argument("--scheduler", default=None, metavar="ADDRESS", help=scheduler_help)
    p.add_argument("--dtype", default=None, choices=("float64", "float32"),
                   help="float type of both stages for a new run folder (default float64; a folder keeps "
                        "the one it was trained in)")
    p.add_argument("--ablation", default="full", choices=tuple(ABLATIONS),
                   help="stage 2 only: the switches of the paper's Table 4")
    _add_allow_stale(p)

    p = add_command("run", help="the scaled-down dataset run: stage 1, stage 2 for the chosen variants, both "
                                "BCs, evaluation on test, the barricade experiment")
    _add_data_args(p)
    p.add_argument("--run", default="runs/dataset")
    p.add_argument("--config", default=None, choices=CONFIG_NAMES,
                   help=config_help)
    p.add_argument("--steps", type=int, default=None, help="steps of every training (default: RunSettings)")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--validate-every", type=int, default=None, help="steps between validations (default 150)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None,
                   help="stage 1: worker processes sharing each minibatch (data-parallel; default 1)")
    p.add_argument("--backend", default=None, choices=BACKENDS, help=backend_help)
    p.add_argument("--scheduler", default=None, metavar="ADDRESS", help=scheduler_help)
    p.add_argument("--dtype", default=None, choices=("float64", "float32"),
                   help="float type of both stages for a new run folder (default float64; a folder keeps "
                        "the one it was trained in)")
    p.add_argument("--ablations", nargs="+", default=None, choices=tuple(ABLATIONS) + ("all",),
                   help="stage-2 variants to train (default: full paper; all: every row of the ablation "
                        "table, Table 4 and the miniature's levers)")
    p.add_argument("--side-by-side", action="store_true",
                   help="train the agent BC beside the GoIRL stages and run the barricade experiment beside the test "
                        "metrics, in a second process (same numbers; for one run on an idle 2-core machine)")
    _add_allow_stale(p)

    p = add_command("evaluate", help="metrics of GoIRL and the baselines: JSON + markdown + figures")
    _add_data_args(p)
    p.add_argument("--run", default="runs/default")
    p.add_argument("--split", default="test", choices=("val", "test"))
    p.add_argument("--out", default=None, help="results folder (default: <run>/results)")
    p.add_argument("--seed", type=int, default=0)
    _add_allow_stale(p)

    p = add_command("convert-sensor-logs", help="Argoverse 2 sensor logs -> AV2 motion-forecasting scenario "
                                                "folders OUT_DIR/test/<id>/ (read them with --av2-dir OUT_DIR)")
    p.add_argument("in_dir", help="one sensor log or a folder of them")
    p.add_argument("out_dir")
    _add_window_args(p)

    p = add_command("evaluate-real", help="metrics of a trained run on real Argoverse 2 sensor-log windows")
    p.add_argument("--run", required=True, help="trained run folder (demo or run)")
    p.add_argument("--logs", required=True, help="one sensor log or a folder of them")
    p.add_argument("--out", required=True, help="results folder (results.json, results.md)")
    p.add_argument("--data", default=None, help="the run's generated data (default: <run>/data)")
    p.add_argument("--seed", type=int, default=0)
    _add_window_args(p)

    p = add_command("checkpoint", help="write toy_data/checkpoint (the pre-trained GoIRL, its meta.json and README) "
                                       "from a finished `run` folder and the data it was trained on")
    p.add_argument("--run", required=True, help="a finished `python -m goirl_ref run` folder (float64, one named "
                                                "config)")
    p.add_argument("--data", required=True, help="the generated data folder it was trained on (its manifest.json)")
    p.add_argument("--out", default=None, help="checkpoint folder (default: toy_data/checkpoint of the source "
                                               "checkout)")

    p = add_command("benchmark", help="run the NumPy-vs-torch benchmarks in benchmarks/")
    p.add_argument("names", nargs="*", default=[], help="irl, stage1, stage2 (default: all)")
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    args = build_parser().parse_args(argv)
    args.command_line = "python -m goirl_ref " + " ".join(argv)     # recorded in the results (also in-process)
    try:
        return run_command(args)
    except ValueError as exc:
        if args.debug:
            raise
        message = " ".join(str(exc).split())                 # one line, whatever the message holds
        print(f"goirl_ref {args.command}: error: {message}", file=sys.stderr)
        return 2


def run_command(args) -> int:
    """Run the parsed command, ``commands.<command>_main(args)`` with dashes as underscores (errors
    propagate; ``main`` turns a ValueError into one line)."""
    from goirl_ref import commands
    return getattr(commands, args.command.replace("-", "_") + "_main")(args) or 0


if __name__ == "__main__":
    sys.exit(main())
