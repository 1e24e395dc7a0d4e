"""The measured blocks of docs/benchmarks.md: ``bench_common.write_doc_block`` and what each benchmark script
writes into its block from a result dict (hand-made here; the measurements themselves are run by hand)."""
import pytest

from helpers import benchmark_script


def test_write_doc_block_replaces_exactly_the_block(tmp_path):
    common = benchmark_script("bench_common")
    doc = tmp_path / "doc.md"
    doc.write_text("intro\n<!-- bench:a -->\nold\n<!-- /bench:a -->\nmiddle\n<!-- bench:b -->\nkept\n"
                   "<!-- /bench:b -->\noutro")
    common.write_doc_block(doc, "a", "| new | table |\n\n")
    assert doc.read_text() == ("intro\n<!-- bench:a -->\n| new | table |\n<!-- /bench:a -->\nmiddle\n<!-- bench:b -->\n"
                               "kept\n<!-- /bench:b -->\noutro")
    common.write_doc_block(doc, "a", "again")                       # replaced, not appended to
    assert doc.read_text().count("again") == 1 and "new" not in doc.read_text() and "kept" in doc.read_text()


@pytest.mark.parametrize("body", ["no markers\n",
                                  "<!-- bench:a -->\nonly the opening one\n",
                                  "<!-- /bench:a -->\nclosing first\n<!-- bench:a -->\n",
                                  "<!-- bench:a -->\n<!-- /bench:a -->\n<!-- bench:a -->\n<!-- /bench:a -->\n"])
def test_write_doc_block_refuses_missing_duplicated_or_misordered_markers(tmp_path, body):
    common = benchmark_script("bench_common")
    doc = tmp_path / "doc.md"
    doc.write_text(body)
    with pytest.raises(ValueError) as err:
        common.write_doc_block(doc, "a", "text")
    message = str(err.value)
    assert "\n" not in message and str(doc) in message and "<!-- bench:a -->" in message
    assert doc.read_text() == body                                   # nothing written


def test_write_doc_block_other_tag(tmp_path):
    common = benchmark_script("bench_common")
    doc = tmp_path / "doc.md"
    doc.write_text("<!-- results:x -->\n<!-- /results:x -->\n")
    common.write_doc_block(doc, "x", "table", tag="results")
    assert doc.read_text() == "<!-- results:x -->\ntable\n<!-- /results:x -->\n"


def test_provenance_line_names_command_machine_load_and_a_quick_check():
    common = benchmark_script("bench_common")
    p = {"command": "python benchmarks/bench_x.py --quick", "date": "2030-01-02 03:04 UTC", "cpu": "Some CPU 9000",
         "cores": 2, "load_start": [0.25, 0.5, 0.5], "load_end": [1.5, 1, 1], "quick": True}
    line = common.provenance_line(p)
    assert "\n" not in line
    for part in ("2030-01-02 03:04 UTC", "`python benchmarks/bench_x.py --quick`", "Some CPU 9000 (2 cores)",
                 "load average 0.25 at the start and 1.50 at the end", "not a measurement"):
        assert part in line
    assert "not a measurement" not in common.provenance_line({**p, "quick": False})
    assert "not recorded" in common.provenance_line(None)
    started = common.start_provenance("bench_x.py", ["--reps", 3, "--doc", "my docs/b.md"], quick=False)
    assert started["command"] == "python benchmarks/bench_x.py --reps 3 --doc 'my docs/b.md'"
    assert started["cores"] >= 1 and len(started["load_start"]) == 3 and started["cpu"]
    assert "load_end" in common.end_provenance(started)


def test_benchmark_command_runs_a_script_as_python_benchmarks_script_would(tmp_path, monkeypatch):
    """``python -m goirl_ref benchmark NAME``: the script sees its own folder on sys.path (its sibling
    imports) and none of our arguments; both are restored afterwards."""
    import argparse
    import json
    import sys
    from goirl_ref import commands
    bench = tmp_path / "benchmarks"
    bench.mkdir()
    (bench / "bench_sibling_for_test.py").write_text("VALUE = 7\n")
    (bench / "bench_x.py").write_text("import json, sys\nfrom bench_sibling_for_test import VALUE\n"
                                      "if __name__ == '__main__':\n"
                                      "    open(sys.argv[0] + '.out', 'w').write(json.dumps([sys.argv, VALUE]))\n")
    monkeypatch.setattr(commands, "__file__", str(tmp_path / "goirl_ref" / "commands.py"))
    monkeypatch.setattr(sys, "argv", ["goirl_ref", "benchmark", "x"])
    monkeypatch.delitem(sys.modules, "bench_sibling_for_test", raising=False)
    path_before = list(sys.path)
    assert commands.benchmark_main(argparse.Namespace(names=["x"])) == 0
    sys.modules.pop("bench_sibling_for_test", None)
    assert json.loads((bench / "bench_x.py.out").read_text()) == [[str(bench / "bench_x.py")], 7]
    assert sys.argv == ["goirl_ref", "benchmark", "x"] and sys.path == path_before
    (bench / "bench_x.py.out").unlink()
    with pytest.raises(SystemExit, match="no benchmark"):                  # refused before anything runs
        commands.benchmark_main(argparse.Namespace(names=["x", "nope"]))
    assert not (bench / "bench_x.py.out").exists()
