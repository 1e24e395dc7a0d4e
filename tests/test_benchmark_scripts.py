"""Every script in ``benchmarks/`` imports (its ``main`` is not run): a renamed library function must
break this test, not the next person who runs the benchmark."""
import subprocess
import sys

from helpers import REPO

SCRIPTS = sorted(p.stem for p in (REPO / "benchmarks").glob("*.py"))


def test_every_benchmark_script_imports():
    assert {"bench_stage1", "bench_stage2", "profile_stage1", "profile_stage2", "readme_results"} <= set(SCRIPTS)
    code = ("import importlib, sys\n"
            f"sys.path.insert(0, {str(REPO / 'benchmarks')!r})\n"
            "failed = []\n"
            f"for name in {SCRIPTS!r}:\n"
            "    try:\n"
            "        importlib.import_module(name)\n"
            "    except Exception as exc:\n"
            "        failed.append(f'{name}: {type(exc).__name__}: {exc}')\n"
            "print('\\n'.join(failed))\n"
            "sys.exit(1 if failed else 0)\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
