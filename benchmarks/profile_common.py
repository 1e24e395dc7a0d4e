"""Shared by profile_stage1.py / profile_stage2.py: cProfile a callable, aggregate by function.

Two tables, both sorted by time: (1) every ``goirl_ref`` function by *cumulative* time (the op including
what it calls: ``pointda_forward`` contains its ``linear_forward`` calls), (2) every function, NumPy's
and SciPy's C routines included, by *own* time (time not spent in a callee: where the CPU actually is).
"""
import cProfile
import pstats
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _name(key):
    filename, line, func = key
    path = Path(filename)
    if "goirl_ref" in path.parts:
        rel = Path(*path.parts[path.parts.index("goirl_ref"):])
        return f"{rel.with_suffix('')}.{func}".replace("/", "."), True
    if filename == "~":                                           # a C function: "<method 'at' of ...>"
        return func, False
    return f"{path.name}:{line}({func})", False


def profile(fn, reps=1):
    """Run ``fn`` ``reps`` times under cProfile. Returns rows (name, calls, own s, cumulative s, is_ours)
    per call of ``fn`` (times divided by ``reps``) and the total seconds per call."""
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(reps):
        fn()
    prof.disable()
    stats = pstats.Stats(prof).stats
    rows = []
    for key, (_, ncalls, tottime, cumtime, _) in stats.items():
        name, ours = _name(key)
        rows.append((name, ncalls / reps, tottime / reps, cumtime / reps, ours))
    total = sum(r[2] for r in rows)
    return rows, total


def table(rows, total, title, n_cum=30, n_own=25):
    """Markdown: the goirl_ref functions by cumulative time, then all functions by own time."""
    lines = [f"## {title}", "", f"Total profiled time per step: {total:.3f} s (cProfile adds overhead to "
             "Python-level calls; the C kernels' share is what matters).", "",
             "### goirl_ref functions by cumulative time (incl. callees)", "",
             "| function | calls | cumulative s | % of step | own s |", "|---|---:|---:|---:|---:|"]
    ours = sorted((r for r in rows if r[4]), key=lambda r: -r[3])[:n_cum]
    lines += [f"| `{n}` | {c:.0f} | {cum:.3f} | {100 * cum / total:.1f} | {own:.3f} |" for n, c, own, cum, _ in ours]
    lines += ["", "### all functions by own time (where the CPU is)", "",
              "| function | calls | own s | % of step |", "|---|---:|---:|---:|"]
    for n, c, own, _, _ in sorted(rows, key=lambda r: -r[2])[:n_own]:
        lines.append(f"| `{n}` | {c:.0f} | {own:.3f} | {100 * own / total:.1f} |")
    return "\n".join(lines) + "\n"


def write(path, header, body):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(header + "\n" + body)
    print(f"wrote {path}")
