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


def test_bench_memory_data_and_child(tmp_path):
    """bench_memory's split of N files cycles through the base scenes, and one child measurement runs
    through the scene cache (its folder beside the data) and reports every column of the table."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    import bench_memory

    folders = bench_memory.make_data(tmp_path, [6], base=4)
    train = sorted((folders[6] / "train").glob("*.npz"))
    base = sorted((tmp_path / "base" / "train").glob("*.npz"))
    assert len(train) == 6 and [p.read_bytes() for p in train] == [base[k % 4].read_bytes() for k in range(6)]
    row = bench_memory.child(folders[6], "cache", steps=1, config_name="small_da2")
    assert len(list((folders[6] / "scene_cache").iterdir())) == 2           # train and val
    assert row["peak_mb"] >= row["peak_after_prepare_mb"] > 0 and row["read_scenes_ms"] > 0
    assert row["memo_row_mb"] > 0.1 and 1 < row["scene_file_kb"] < 1000
    assert "| 6 | cache |" in bench_memory.table([{"size": 6, "mode": "cache", **row}])
