"""Shared by the benchmark scripts: the torch twins in float32 (bench_stage1.py / bench_stage2.py), and the
marked block of a markdown file a script writes its measured table into, with the line that says where and
how it was measured (bench_irl / bench_stage1 / bench_stage2 / bench_memory ``--doc``, readme_results.py)."""
import json
import os
import platform
import shlex
import time
from pathlib import Path


class Float32Torch:
    """``torch`` with ``float64`` meaning ``float32``: a twin (which names torch.float64 explicitly) in float32."""
    def __init__(self, torch):
        self._torch = torch

    def __getattr__(self, name):
        return self._torch.float32 if name == "float64" else getattr(self._torch, name)


# ------------------------------------------------------------------------------------ doc blocks

def write_doc_block(path, name: str, text: str, tag: str = "bench") -> None:
    """Replace what stands between ``<!-- TAG:NAME -->`` and ``<!-- /TAG:NAME -->`` in the file ``path`` with
    ``text`` (one newline after the opening marker and before the closing one); the rest stays byte for byte.
    A file without exactly one of each marker, the opening one first, is a ValueError naming file and marker."""
    path = Path(path)
    begin, end = f"<!-- {tag}:{name} -->", f"<!-- /{tag}:{name} -->"
    doc = path.read_text()
    if doc.count(begin) != 1 or doc.count(end) != 1 or doc.index(begin) > doc.index(end):
        raise ValueError(f"{path} needs one '{begin}' line before one '{end}' line")
    head, rest = doc.split(begin)
    path.write_text(head + begin + "\n" + text.strip("\n") + "\n" + end + rest.split(end, 1)[1])


# ------------------------------------------------------------------------------------ where and how

def cpu_model() -> str:
    """The ``model name`` of /proc/cpuinfo (else ``platform.processor()``, else "unknown")."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load_average() -> list:
    """The 1, 5 and 15-minute load averages, rounded to 0.01."""
    return [round(x, 2) for x in os.getloadavg()]


def start_provenance(script: str, argv, quick: bool = False) -> dict:
    """What a measurement records before it starts: the exact command (``python benchmarks/SCRIPT ARGV``),
    the date (UTC), the CPU model, the core count and the load average; ``quick``: a check, not a measurement.
    ``end_provenance`` adds the load average at the end."""
    return {"command": shlex.join(["python", f"benchmarks/{script}", *map(str, argv)]),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpu": cpu_model(),
            "cores": os.cpu_count(), "load_start": load_average(), "quick": bool(quick)}


def end_provenance(provenance: dict) -> dict:
    return {**provenance, "load_end": load_average()}


def provenance_line(provenance) -> str:
    """One line: date, command, CPU model, cores, load average at start and end (and, for ``--quick``, that
    the block is a check that the script runs, not a measurement). ``None`` (a result saved before the
    scripts recorded this): says so."""
    if not provenance:
        return "Command, date, machine and load were not recorded with this result."
    p = provenance
    quick = " **`--quick`: a check that the script runs, not a measurement.**" if p.get("quick") else ""
    return (f"Measured {p['date']} by `{p['command']}` on {p['cpu']} ({p['cores']} cores), load average "
            f"{p['load_start'][0]:.2f} at the start and {p['load_end'][0]:.2f} at the end.{quick}")


def add_result_args(parser, results: Path, block: str) -> None:
    """``--json`` (the result file, default ``results``), ``--doc`` (a markdown file with the ``bench:BLOCK``
    markers) and ``--render JSON`` (measure nothing, show a saved result) of a benchmark script."""
    parser.add_argument("--json", type=Path, default=results,
                        help=f"result file (default benchmarks/results/{results.name})")
    parser.add_argument("--doc", type=Path, default=None, help=f"a markdown file with the bench:{block} markers")
    parser.add_argument("--render", type=Path, default=None, metavar="JSON",
                        help=f"measure nothing: print the block of a saved {results.name} (and write it to --doc)")


def measure_or_load(args, script: str, argv, measure, report) -> dict:
    """The result of a benchmark script run with ``add_result_args``: the saved ``--render`` file, or
    ``measure()`` with its provenance (``start_provenance`` / ``end_provenance``), printed by
    ``report(result)`` and written to ``--json``."""
    if args.render is not None:
        return json.loads(args.render.read_text())
    provenance = start_provenance(script, argv, args.quick)
    result = measure()
    result["provenance"] = end_provenance(provenance)
    report(result)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.json}")
    return result


def publish(args, block: str, text: str) -> None:
    """Print a script's markdown ``text`` and, with ``--doc``, write it into that file's ``bench:BLOCK``."""
    print(text)
    if args.doc is not None:
        write_doc_block(args.doc, block, text)
        print(f"updated {args.doc}")
