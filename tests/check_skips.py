"""Count the skips of a pytest run and fail on any that ``tests/expected_skips.txt`` does not allow.

Usage: ``python tests/check_skips.py JUNIT_XML [ALLOWLIST]`` after
``make test PYTEST_ARGS="--junitxml=JUNIT_XML"`` (what ``.ci/run`` does). Prints the number of
tests, failures, errors and skips, every skip with its reason, and exits 1 when a skip matches
no allowlist line, when the report is missing or unreadable, or when no test ran at all
(pytest's exit 5 writes a report with zero tests).

Allowlist lines: ``TEST_ID_PATTERN | REASON_PATTERN``, both fnmatch patterns (``*``, ``?``);
the first is matched against the pytest node id (``tests/test_x.py::test_y[param]``, or
``tests/test_x.py`` for a whole module skipped at import), the second against the skip's reason.
Both must match, so an allowed skip that starts skipping for another reason is caught.
Blank lines and lines starting with ``#`` are ignored.
"""

from __future__ import annotations

import ast
import fnmatch
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Skip:
    test_id: str
    reason: str


@dataclass(frozen=True)
class Allowed:
    id_pattern: str
    reason_pattern: str

    def matches(self, skip: Skip) -> bool:
        return fnmatch.fnmatchcase(skip.test_id, self.id_pattern) and fnmatch.fnmatchcase(
            skip.reason, self.reason_pattern
        )


def read_allowlist(path: Path) -> list[Allowed]:
    """Parse the allowlist; a line without both fields is an error naming it."""
    allowed = []
    for number, line in enumerate(path.read_text(encoding="utf8").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        test_id, sep, reason = (part.strip() for part in line.partition(" | "))
        if not sep or not test_id or not reason:
            raise ValueError(f"{path}:{number}: expected 'TEST_ID_PATTERN | REASON_PATTERN'")
        allowed.append(Allowed(test_id, reason))
    return allowed


def node_id(classname: str, name: str, root: Path | None = None) -> str:
    """The pytest node id behind a junit (classname, name): the longest dotted prefix of
    ``classname.name`` that is a ``.py`` file under ``root`` becomes its path."""
    root = ROOT if root is None else root
    # a module skipped at collection: no classname, the module's dotted name as the name
    parts = [p for p in classname.split(".") if p] + [name] if classname else name.split(".")
    for cut in range(len(parts), 0, -1):
        path = Path(*parts[:cut]).with_suffix(".py")
        if (root / path).is_file():
            rest = parts[cut:]
            return "::".join([path.as_posix(), *rest])
    return "::".join(parts)


def _reason(element: ET.Element) -> str:
    """The skip reason pytest wrote: ``message``, or for a module skipped at collection the
    reason in the text ``(path, line, 'Skipped: reason')``."""
    message = element.get("message") or ""
    if message == "collection skipped":
        try:
            message = str(ast.literal_eval(element.text or "")[2])
        except (ValueError, SyntaxError, IndexError, TypeError):
            message = element.text or message
    return message.removeprefix("Skipped: ").strip()


@dataclass
class Report:
    tests: int
    failures: int
    errors: int
    skips: list[Skip]


def read_report(path: Path, root: Path | None = None) -> Report:
    """Totals and skips of a junit XML file written by ``pytest --junitxml``."""
    tree = ET.parse(path)
    cases = list(tree.getroot().iter("testcase"))
    skips, failures, errors = [], 0, 0
    for case in cases:
        test_id = node_id(case.get("classname", ""), case.get("name", ""), root)
        failures += len(case.findall("failure"))
        errors += len(case.findall("error"))
        skips += [Skip(test_id, _reason(s)) for s in case.findall("skipped")]
    return Report(len(cases), failures, errors, skips)


def check(report: Report, allowed: list[Allowed]) -> list[Skip]:
    """The skips no allowlist line allows."""
    return [s for s in report.skips if not any(a.matches(s) for a in allowed)]


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not 1 <= len(args) <= 2:
        print(__doc__)
        return 2
    junit = Path(args[0])
    allowlist = Path(args[1]) if len(args) > 1 else ROOT / "tests" / "expected_skips.txt"
    try:
        report = read_report(junit)
        allowed = read_allowlist(allowlist)
    except (OSError, ET.ParseError, ValueError) as exc:
        print(f"check_skips: cannot check the skips: {exc}")
        return 1
    print(f"check_skips: {report.tests} tests, {report.failures} failed, {report.errors} errors,"
          f" {len(report.skips)} skipped")
    unexpected = check(report, allowed)
    for skip in report.skips:
        tag = "UNEXPECTED" if skip in unexpected else "allowed"
        print(f"  skip ({tag}): {skip.test_id}: {skip.reason}")
    if report.tests == 0:
        print("check_skips: no test ran (pytest exit 5?); a CI run must run the suite")
        return 1
    if unexpected:
        print(f"check_skips: {len(unexpected)} unexpected skip(s); fix the cause or, if the skip "
              f"is legitimate here, add 'TEST_ID_PATTERN | REASON_PATTERN' to {allowlist}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
