"""Choose the kinematic mix's traffic settings by how close its scenes come to the real logs.

    python benchmarks/mix_realism.py --out OUT [--seed 7] [--n 300] [--jobs 2] \
        [--real-maps toy_data/argoverse2/scenario --real-map-share 0.15] [--real-logs DIR] [--doc docs/studies.md]

``--focal-mix real`` fixes the shares of the five focal kinds; what it leaves open is the traffic those
focals are drawn from: how many cars stand parked (``parked_density``), how many stop and wait
(``stop_share``), and whether moving picks favour junction decisions (``junction_share``). For every
candidate of ``CANDIDATES`` the script generates the validation split of ``--seed`` (``--n`` scenes,
the settings of the README's dataset run otherwise) and scores it against the real sensor-log windows
with ``realism.realism_distance`` (speed, acceleration and distance travelled as distributions; focal
kinds, where stationary focals stand and the manoeuvres as shares). The candidate with the smallest
total is the one ``recording.MIX_TRAFFIC`` / ``MIX_RECORDING`` hold.

No model is trained or scored: the choice reads generated validation scenes and the real logs'
track statistics, never a forecasting result. Writes ``OUT/mix_realism.{json,md}`` (one row per
candidate, best first) and ``OUT/<candidate>/`` (its generated split); rerunning resumes. ``--doc``
also writes the table between the ``<!-- bench:mix-realism -->`` markers of that markdown file.
"""
import argparse
import itertools
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import write_doc_block  # noqa: E402
from goirl_ref.scene.npz import load_generated_split
from goirl_ref.scene.synthetic import realism
from goirl_ref.scene.synthetic.dataset import generate_dataset

STOP_SHARES = (0.1, 0.2, 0.4)
PARKED_DENSITIES = (1 / 640, 1 / 320, 1 / 160)
JUNCTION_SHARES = (0.0, 0.85)
CANDIDATES = [dict(stop_share=s, parked_density=p, junction_share=j)
              for s, p, j in itertools.product(STOP_SHARES, PARKED_DENSITIES, JUNCTION_SHARES)]


def name_of(candidate: dict) -> str:
    return (f"stop{candidate['stop_share']:g}_park1in{round(1 / candidate['parked_density'])}"
            f"_junction{candidate['junction_share']:g}")


def score(args, candidate: dict, real: dict) -> dict:
    """Generate one candidate's validation split (resumable) and its ``realism_distance`` to ``real``."""
    folder = Path(args.out) / name_of(candidate)
    maps = dict(real_maps=args.real_maps, real_map_share=args.real_map_share) if args.real_maps else {}
    generate_dataset(folder, n_train=0, n_val=args.n, n_test=0, seed=args.seed, progress=False, report=False,
                     focal_mix="real", stop_wait=(2.0, 30.0), **maps, **candidate)
    samples = realism.focal_samples(load_generated_split(folder / "val"))
    return dict(name=name_of(candidate), settings=candidate, distance=realism.realism_distance(samples, real),
                summary=realism.summarize(samples))


def markdown(rows: list, command: str) -> str:
    terms = [*realism.DISTANCE_SAMPLES, *realism.DISTANCE_SHARES]
    head = "| candidate | " + " | ".join(terms) + " | total |\n|---|" + "---|" * (len(terms) + 1) + "\n"
    body = "".join(f"| {r['name']} | " + " | ".join(f"{r['distance'][t]:.3f}" for t in terms)
                   + f" | {r['distance']['total']:.3f} |\n" for r in rows)
    return (head + body + f"\nRealism distance of each candidate's validation split to the real logs' windows "
            f"(`realism.realism_distance`; smaller is closer), best first; made by `{command}`.\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--seed", type=int, default=7, help="data seed (its validation split is generated)")
    parser.add_argument("--n", type=int, default=300, help="validation scenes per candidate")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--real-maps", default="toy_data/argoverse2/scenario")
    parser.add_argument("--real-map-share", type=float, default=0.15)
    parser.add_argument("--real-logs", default=str(realism.REAL_LOGS_DIR))
    parser.add_argument("--doc", default=None, help="also write the table into this markdown file")
    args = parser.parse_args(argv)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    real = realism.focal_samples(realism.real_windows(args.real_logs))
    jobs = (itertools.repeat(args), CANDIDATES, itertools.repeat(real))
    if args.jobs == 1:
        rows = list(map(score, *jobs))
    else:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            rows = list(pool.map(score, *jobs))
    rows.sort(key=lambda r: r["distance"]["total"])
    command = "python benchmarks/mix_realism.py " + " ".join(argv if argv is not None else sys.argv[1:])
    out = Path(args.out)
    (out / "mix_realism.json").write_text(json.dumps(dict(command=command, real=realism.summarize(real),
                                                          candidates=rows), indent=1) + "\n")
    (out / "mix_realism.md").write_text("# Kinematic mix: realism of each candidate\n\n" + markdown(rows, command))
    if args.doc:
        write_doc_block(args.doc, "mix-realism", markdown(rows, command))
    print(markdown(rows, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
