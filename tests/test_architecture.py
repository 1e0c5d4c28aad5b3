"""The import graph of athena_ros: which package may import which, read from the source (ast).

The core packages never import rclpy, ROS messages, the nodes package or the cli package
(nodes and cli are edges: adapters over the core, which runs without ROS and without a command
line); the nodes never import the cli; ``influence`` imports no other package of the project;
the core reaches a top-level module only when it is one of ``LEAVES``, which import nothing of
the project; and no package grows an import arrow that ``ALLOWED`` does not list. Imports
inside functions count too: a lazy import is still an arrow. The cli package holds one module
per verb of its ``VERBS`` table, and the README's Layout names every room of the tree.
"""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "athena_ros"
CORE = ("influence", "curation", "policy", "sim", "episodes")
ROS = ("rclpy", "rcl_interfaces", "builtin_interfaces", "athena_msgs", "std_msgs", "sensor_msgs",
       "geometry_msgs", "diagnostic_msgs", "rosgraph_msgs")
# package -> the project packages it may import (itself always). Editing this table is how a
# new arrow is agreed on; the edges (nodes/, cli/) may import any package but each other's
# direction is fixed: cli -> nodes, never nodes -> cli.
ALLOWED: dict[str, set[str]] = {
    "influence": set(),
    "episodes": set(),
    "sim": {"episodes"},
    "policy": {"episodes", "sim"},
    "curation": {"episodes", "influence", "policy"},
    # A benchmark drives the verbs as a user does (``python -m athena_ros.cli`` in a process of
    # its own), never by importing the cli.
    "bench": {"curation", "episodes", "influence", "nodes", "policy", "sim"},
}
# Packages that never import the cli (the core and the nodes).
NO_CLI = (*CORE, "nodes")


# Top-level modules every package may import: small helpers that import nothing of the project.
LEAVES = ("atomic", "config_files", "lifetime", "progress", "request_fields")


def _module_name(path: Path, root: Path) -> list[str]:
    parts = ["athena_ros", *path.relative_to(root).with_suffix("").parts]
    return parts[:-1] if parts[-1] == "__init__" else parts


def imports(path: Path, root: Path) -> list[tuple[int, str]]:
    """(line, absolute dotted name) of every import in ``path``, relative ones resolved."""
    tree = ast.parse(path.read_text(encoding="utf8"), str(path))
    here = _module_name(path, root)
    is_package = path.name == "__init__.py"
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here if is_package else here[:-1]
                base = base[:len(base) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            out.append((node.lineno, module))
            out += [(node.lineno, f"{module}.{a.name}") for a in node.names]
    return out


def violations(root: Path = PACKAGE) -> list[str]:
    """Every import in the package at ``root`` that breaks the rules above."""
    found = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        package = rel.parts[0] if len(rel.parts) > 1 else None
        if package not in ALLOWED and package not in NO_CLI:
            continue  # cli/, ros_layout/, the top-level modules
        for line, name in imports(path, root):
            parts = name.split(".")
            where = f"athena_ros/{rel.as_posix()}:{line} imports {name}"
            if package in NO_CLI and parts[:2] == ["athena_ros", "cli"]:
                found.append(f"{where}: {'the core' if package in CORE else package} never "
                             "imports the cli")
            elif package not in ALLOWED:
                continue  # nodes/ may import any other package
            elif package in CORE and parts[0] in ROS:
                found.append(f"{where}: the core never imports ROS")
            elif parts[0] == "athena_ros" and len(parts) > 1 and parts[1] != package:
                target = parts[1]
                if package in CORE and target == "nodes":
                    found.append(f"{where}: the core never imports the nodes")
                elif (root / target).is_dir() and target not in ALLOWED[package]:
                    found.append(f"{where}: {package} -> {target} is not an allowed arrow")
                elif (package in CORE and (root / f"{target}.py").is_file()
                      and target not in LEAVES):
                    found.append(f"{where}: {package} -> the top-level module {target} is not "
                                 "an allowed arrow (only LEAVES)")
    for leaf in LEAVES:  # a leaf the core shares imports nothing of the project
        path = root / f"{leaf}.py"
        found += [f"athena_ros/{leaf}.py:{line} imports {name}: a leaf imports no project module"
                  for line, name in imports(path, root) if name.split(".")[0] == "athena_ros"]
    return found


def test_the_import_graph_keeps_its_shape() -> None:
    assert violations() == []


def test_the_influence_engine_imports_no_other_package() -> None:
    assert ALLOWED["influence"] == set()
    assert "sim" not in ALLOWED["episodes"]


@pytest.mark.parametrize(("module", "planted", "reason"), [
    ("episodes/facts.py", "import rclpy\n", "never imports ROS"),
    ("curation/job.py", "def _late():\n    from rclpy.node import Node\n", "never imports ROS"),
    ("policy/model.py", "from athena_msgs.msg import CurationResult\n", "never imports ROS"),
    ("curation/select.py", "from athena_ros.nodes import publish\n", "never imports the nodes"),
    ("influence/score.py", "from athena_ros.episodes import facts\n", "influence -> episodes"),
    ("episodes/ids.py", "from ..sim import env\n", "episodes -> sim"),
    ("atomic.py", "from athena_ros.episodes import facts\n", "a leaf imports no project"),
    ("influence/rta.py", "from athena_ros import cli\n", "the core never imports the cli"),
    ("episodes/tag.py", "def _late():\n    from athena_ros.cli import main\n",
     "the core never imports the cli"),
    ("nodes/loop.py", "from athena_ros.cli import loop\n", "nodes never imports the cli"),
    ("nodes/doctor.py", "from ..cli.doctor import run\n", "nodes never imports the cli"),
    ("sim/survey.py", "from athena_ros.policy import model\n", "sim -> policy"),
])
def test_a_planted_import_is_caught(tmp_path: Path, module: str, planted: str,
                                    reason: str) -> None:
    copy = tmp_path / "athena_ros"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__", "lib"))
    assert violations(copy) == []
    with open(copy / module, "a", encoding="utf8") as fh:
        fh.write("\n" + planted)
    found = violations(copy)
    assert len(found) >= 1 and all(module in v and reason in v for v in found), found


def test_a_planted_top_level_module_is_caught(tmp_path: Path) -> None:
    copy = tmp_path / "athena_ros"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__", "lib"))
    (copy / "extra.py").write_text("")
    with open(copy / "curation" / "select.py", "a", encoding="utf8") as fh:
        fh.write("\nfrom athena_ros import extra\n")
    found = violations(copy)
    assert len(found) == 1 and "the top-level module extra" in found[0], found


def test_every_verb_is_one_module_of_the_cli_package() -> None:
    """``athena_ros/cli/`` holds one module per verb of ``VERBS`` (``record-sim`` ->
    ``record_sim.py``) and nothing else; a verb module defines ``add_arguments`` and ``run``,
    and no other public function or class (the work lives in the core or the nodes)."""
    from athena_ros.cli import VERBS, module_name

    modules = {p.stem for p in (PACKAGE / "cli").glob("*.py")} - {"__init__", "__main__"}
    assert modules == {module_name(v).rsplit(".", 1)[1] for v in VERBS}
    for stem in sorted(modules):
        tree = ast.parse((PACKAGE / "cli" / f"{stem}.py").read_text(encoding="utf8"))
        public = {n.name for n in tree.body
                  if isinstance(n, ast.FunctionDef | ast.ClassDef) and not n.name.startswith("_")}
        assert public == {"add_arguments", "run"}, (stem, public)


# Size limits: a file over MAX_FILE lines or a function over MAX_FUNCTION lines says that
# something else lives in it. An entry of OVER (name -> its lines today) lets one be over
# until it is split; it may not grow.
MAX_FILE, MAX_FUNCTION = 400, 100
OVER: dict[str, int] = {}


def sizes(root: Path = PACKAGE) -> dict[str, int]:
    """Lines of every file, and of every function as ``file:function``, in ``root``."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        rel = f"athena_ros/{path.relative_to(root).as_posix()}"
        text = path.read_text(encoding="utf8")
        out[rel] = text.count("\n")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                name = f"{rel}:{node.name}"
                out[name] = max(out.get(name, 0), node.end_lineno - node.lineno + 1)
    return out


def test_no_file_over_400_lines_and_no_function_over_100() -> None:
    measured = sizes()
    too_long = {name: n for name, n in measured.items()
                if n > (MAX_FUNCTION if ":" in name else MAX_FILE) and n > OVER.get(name, 0)}
    assert too_long == {}
    assert all(name in measured for name in OVER), "an entry of OVER names nothing: delete it"


def layout_paths(readme: str) -> set[str]:
    """The paths in the first column of the README's Layout table, each from the repo root."""
    section = readme.split("\n## Layout\n", 1)[1].split("\n## ", 1)[0]
    rows = [line.split("|")[1] for line in section.splitlines() if line.startswith("| `")]
    return {path for cell in rows for path in re.findall(r"`([^`]+)`", cell)}


def test_the_readme_layout_matches_the_tree() -> None:
    """Every room of the repository (a top-level entry, a package or module of athena_ros/)
    has a line in the README's Layout, and every path there is in ``git ls-files``."""
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"],
                           cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    files = [f for f in files if (REPO / f).exists()]
    named = layout_paths((REPO / "README.md").read_text(encoding="utf8"))
    missing = sorted(p for p in named if not any(
        f == p.rstrip("/") or f.startswith(p.rstrip("/") + "/") for f in files))
    assert missing == [], f"the README Layout names what is not in the tree: {missing}"
    rooms = {f.split("/")[0] + ("/" if "/" in f else "") for f in files}
    rooms -= {"README.md", ".gitignore", "athena_ros/"}
    rooms |= {"/".join(f.split("/")[:2]) + ("/" if f.count("/") > 1 else "")
              for f in files if f.startswith("athena_ros/")}
    rooms -= {"athena_ros/__init__.py", "athena_ros/py.typed"}
    unnamed = sorted(r for r in rooms
                     if not any(n == r or (r.endswith("/") and n.startswith(r)) for n in named))
    assert unnamed == [], f"rooms without a line in the README Layout: {unnamed}"


def test_every_progress_bar_goes_through_the_progress_switch() -> None:
    # a bar made with tqdm directly ignores --no-progress and redraws every step into a log
    direct = [f"athena_ros/{p.relative_to(PACKAGE).as_posix()}:{line}"
              for p in sorted(PACKAGE.rglob("*.py")) if p.name != "progress.py"
              for line, name in imports(p, PACKAGE) if name.split(".")[0] == "tqdm"]
    assert direct == [], direct


def module_graph(root: Path = PACKAGE) -> dict[str, set[str]]:
    """Module -> the project modules it imports, lazy imports included. ``from P import m``
    of a submodule ``m`` is an arrow to ``P.m`` alone (the package's ``__init__`` runs first
    whatever it imports, so that is no arrow back), ``from P import name`` one to ``P``."""
    modules = {".".join(_module_name(p, root)): p for p in sorted(root.rglob("*.py"))}

    def owner(name: str) -> str:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name

    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        pairs = imports(path, root)
        targets = set()
        for k, (line, imported) in enumerate(pairs):
            children = [n for ln, n in pairs[k + 1:] if ln == line and n.startswith(imported + ".")
                        and n.count(".") == imported.count(".") + 1]
            if children and all(c in modules for c in children):
                continue  # `from P import m1, m2`: the submodules' own pairs follow
            targets.add(owner(imported))
        graph[name] = targets - {"", name}
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def package_imports(graph: dict[str, set[str]]) -> set[tuple[str, str]]:
    """(importing module, imported module) pairs whose top packages differ."""
    def top(m: str) -> str:
        return m.split(".")[1] if m.count(".") else m

    return {(a, b) for a, targets in graph.items() for b in targets if top(a) != top(b)}


def test_no_import_cycle_and_nothing_but_the_bench_verb_imports_bench() -> None:
    """No two modules of athena_ros import each other, directly or around a loop, imports
    inside functions included; the benchmarks are a top layer: only ``cli/bench.py`` (the
    ``bench`` verb) reaches them, and they never import the cli."""
    graph = module_graph()
    assert import_cycles(graph) == []
    into_bench = sorted(a for a, b in package_imports(graph)
                        if b.startswith("athena_ros.bench") and a != "athena_ros.cli.bench")
    assert into_bench == []
    assert sorted(b for a, b in package_imports(graph) if a.startswith("athena_ros.bench")
                  and b.startswith("athena_ros.cli")) == []


def test_a_planted_cycle_is_found(tmp_path: Path) -> None:
    copy = tmp_path / "athena_ros"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__", "lib"))
    with open(copy / "curation" / "select.py", "a", encoding="utf8") as fh:
        fh.write("\ndef _late():\n    from athena_ros.curation import job\n")
    cycles = import_cycles(module_graph(copy))
    assert any({"athena_ros.curation.select", "athena_ros.curation.job"} <= set(c)
               for c in cycles), cycles


PLANTED_METHOD = '''"""``shortest_first``: a planted method (tests/test_architecture.py)."""

import numpy as np

from athena_ros.curation.methods.registry import Method, register
from athena_ros.curation.scoring import ScoringInput, demo_scorer


def score(inp: ScoringInput) -> np.ndarray:
    return -np.array([len(a) for a in inp.actions], dtype=float)


METHOD = register(Method("shortest_first", "planted: shorter demos first",
                         demo_scorer(score), family="baseline", fallback_rho=0.5))
'''


def test_a_planted_method_reaches_every_door(tmp_path: Path) -> None:
    """One module in curation/methods/ is a method: curate's choices and help, the node's
    validation and the benchmark's list take it, and a curation runs with it."""
    import json
    import os
    import sys

    copy = tmp_path / "athena_ros"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__", "lib"))
    (copy / "curation" / "methods" / "shortest_first.py").write_text(PLANTED_METHOD)
    assert import_cycles(module_graph(copy)) == []
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "ATHENA_NO_PROGRESS": "1"}

    def run(*argv: str) -> str:
        done = subprocess.run([sys.executable, *argv], env=env, capture_output=True,
                              text=True, cwd=tmp_path, timeout=300)
        assert done.returncode == 0, done.stdout + done.stderr
        return done.stdout

    assert "shortest_first: planted" in run("-m", "athena_ros.cli", "curate", "--help")
    probe = ("from athena_ros.curation.request import CurationRequest as R;"
             "from athena_ros.bench.quality_defs import METHODS;"
             "r = R.from_parameters({'method': 'shortest_first', 'ratio': -1.0}, 'd');"
             "r.check(); print(r.resolved().ratio, 'shortest_first' in METHODS)")
    assert run("-c", probe).split() == ["0.5", "True"]
    bags = tmp_path / "bags"
    run("-m", "athena_ros.cli", "record-sim", "--tasks", "lift_right", "--episodes", "4",
        "--out", str(bags), "--no-progress")
    run("-m", "athena_ros.cli", "curate", "--bags", str(bags), "--method", "shortest_first",
        "--out", str(tmp_path / "r.json"))
    result = json.loads((tmp_path / "r.json").read_text())
    lengths = {d["episode_id"]: -d["score"] for d in result["demos"]}
    kept = [d["episode_id"] for d in result["demos"] if d["kept"]]
    assert result["method"] == "shortest_first" and result["ratio"] == 0.5 and len(kept) == 2
    assert max(lengths[k] for k in kept) <= min(v for k, v in lengths.items() if k not in kept)
