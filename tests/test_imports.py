"""The package's import graph (every import, also inside functions): no circle, no lower layer importing
a top-level module, the experiments package's jobs importing only the jobs before them, and no argparse
outside the command line."""
import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "goirl_ref"
LOWER = ("scene", "nn", "irl", "encoder", "decoder")          # subpackages: the layers under the models
EXPERIMENT_JOBS = ("data", "training", "evaluation", "reports")  # goirl_ref.experiments, each on the ones before


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict:
    """{module: set of goirl_ref modules it imports}, from the source text (``ast``)."""
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    prefix = package.split(".")[:len(package.split(".")) - node.level + 1]
                    base = ".".join(prefix + ([node.module] if node.module else []))
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for target in targets:
                while target not in files and "." in target:
                    target = target.rpartition(".")[0]
                if target in files and target != name and not name.startswith(target + "."):
                    found.add(target)
        graph[name] = found
    return graph


def cycles(graph: dict) -> list:
    """Every import path from a module back to itself, as the list of modules on it (depth-first)."""
    found, done = [], set()

    def visit(name, path):
        if name in path:
            found.append(path[path.index(name):])
            return
        if name in done:
            return
        for dep in sorted(graph[name]):
            visit(dep, path + [name])
        done.add(name)

    for name in sorted(graph):
        visit(name, [])
    return found


def test_the_package_imports_without_a_circle():
    graph = import_graph()
    assert len(graph) > 40 and "goirl_ref.reward_probe" in graph["goirl_ref.experiments.reports"]
    assert cycles(graph) == []
    assert cycles({"a": {"b"}, "b": {"a"}}) == [["a", "b"]]               # the check finds one


def test_no_lower_layer_imports_a_top_level_module():
    graph = import_graph()
    top = {name for name in graph if name.count(".") >= 1 and name.split(".")[1] not in LOWER}  # experiments.* too
    upward = [(name, dep) for name, deps in graph.items() for dep in deps
              if name.split(".")[1] in LOWER and dep in top]
    assert upward == []


def test_the_experiment_jobs_import_only_the_jobs_before_them():
    graph = import_graph()
    package = "goirl_ref.experiments"
    jobs = [f"{package}.{job}" for job in EXPERIMENT_JOBS]
    assert sorted(name for name in graph if name.startswith(package + ".")) == sorted(jobs)
    assert set(jobs) <= graph[package]                                   # the package re-exports every job
    for i, job in enumerate(jobs):
        assert {dep for dep in graph[job] if dep.startswith(package + ".")} <= set(jobs[:i]), job
    # import_graph leaves out a module's own parent package, so a job reading the package itself (its
    # re-exports, a circle through __init__) is looked for here
    for job in EXPERIMENT_JOBS:
        nodes = ast.walk(ast.parse((PACKAGE / "experiments" / f"{job}.py").read_text()))
        itself = [node for node in nodes
                  if isinstance(node, ast.ImportFrom) and (node.module == package or node.level == 1 and not node.module)
                  or isinstance(node, ast.Import) and package in [a.name for a in node.names]]
        assert itself == [], f"{job} imports {package} itself"


def test_only_the_command_line_imports_argparse():
    users = sorted(_module_name(p) for p in PACKAGE.rglob("*.py")
                   if any(isinstance(node, ast.Import) and "argparse" in [a.name for a in node.names]
                          or isinstance(node, ast.ImportFrom) and node.module == "argparse"
                          for node in ast.walk(ast.parse(p.read_text()))))
    # the two toy-data writers are scripts of their own (``python -m goirl_ref.scene.synthetic.toy_data``,
    # ``python -m goirl_ref.scene.av2_toy_data``): each parses its own command line in its ``main``
    assert users == ["goirl_ref.__main__", "goirl_ref.scene.av2_toy_data", "goirl_ref.scene.synthetic.toy_data"]
