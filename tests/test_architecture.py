"""The import graph of athena_ros: which package may import which, read from the source (ast).

The core packages never import rclpy, ROS messages or the nodes package (nodes are thin
adapters over the core, and the core runs without ROS); ``influence`` imports no other package
of the project; the core reaches a top-level module only when it is one of ``LEAVES``, which
import nothing of the project; and no package grows an import arrow that ``ALLOWED`` does not
list. Imports
inside functions count too: a lazy import is still an arrow.
"""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "athena_ros"
CORE = ("influence", "curation", "policy", "sim", "episodes")
ROS = ("rclpy", "rcl_interfaces", "builtin_interfaces", "athena_msgs", "std_msgs", "sensor_msgs",
       "geometry_msgs", "diagnostic_msgs", "rosgraph_msgs")
# package -> the project packages it may import (itself always). Editing this table is how a
# new arrow is agreed on; the top-level modules (cli.py) and nodes/ may import any package.
ALLOWED: dict[str, set[str]] = {
    "influence": set(),
    "episodes": set(),
    "sim": {"episodes"},
    "policy": {"episodes", "sim"},
    "curation": {"episodes", "influence", "policy"},
    "bench": {"curation", "episodes", "influence", "nodes", "policy", "sim"},
}


# Top-level modules every package may import: small helpers that import nothing of the project.
LEAVES = ("atomic", "progress")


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
        if package not in ALLOWED:
            continue  # nodes/, ros_layout/, the top-level modules
        for line, name in imports(path, root):
            parts = name.split(".")
            where = f"athena_ros/{rel.as_posix()}:{line} imports {name}"
            if package in CORE and parts[0] in ROS:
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
    ("influence/rta.py", "from athena_ros import cli\n", "top-level module cli"),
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
