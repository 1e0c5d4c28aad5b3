"""tests/check_skips.py on the junit reports of real pytest runs: skips counted, allowed ones
pass, unexpected ones (or a known test skipping for another reason) fail, no tests fails."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests import check_skips

MODULES = {
    "test_mixed.py": (
        "import pytest\n\n"
        "def test_runs():\n    assert True\n\n"
        "@pytest.mark.parametrize('n', [1, 2])\n"
        "def test_param(n):\n    if n == 2:\n        pytest.skip('no CUDA device here')\n\n"
        "class TestGroup:\n    def test_in_class(self):\n        pytest.skip('needs a robot')\n"
    ),
    "test_module_skip.py": "import pytest\n\npytest.skip('no ROS here', allow_module_level=True)\n",
}


def _run_pytest(root: Path, files: dict[str, str]) -> tuple[int, Path]:
    tests = root / "tests"
    tests.mkdir(parents=True)
    for name, text in files.items():
        (tests / name).write_text(text)
    junit = root / "junit.xml"
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={junit}",
         "--rootdir", str(root), "tests"],
        cwd=root, capture_output=True, text=True, timeout=120,
    )
    return proc.returncode, junit


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("mixed")
    code, junit = _run_pytest(root, MODULES)
    assert code == 0
    return root, junit


def _allow(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "allow.txt"
    path.write_text(text)
    return path


def test_report_names_every_skip_by_node_id_and_reason(mixed) -> None:
    root, junit = mixed
    report = check_skips.read_report(junit, root)
    assert report.tests == 5 and report.failures == 0 and report.errors == 0
    assert sorted((s.test_id, s.reason) for s in report.skips) == [
        ("tests/test_mixed.py::TestGroup::test_in_class", "needs a robot"),
        ("tests/test_mixed.py::test_param[2]", "no CUDA device here"),
        ("tests/test_module_skip.py", "no ROS here"),
    ]


def test_allowlist_decides(mixed, tmp_path: Path, monkeypatch, capsys) -> None:
    root, junit = mixed
    monkeypatch.setattr(check_skips, "ROOT", root)
    everything = _allow(tmp_path, "# comment\n\n"
                        "tests/test_mixed.py::test_param[[]*] | *CUDA*\n"
                        "tests/test_mixed.py::TestGroup::* | needs a robot\n"
                        "tests/test_module_skip.py | no ROS*\n")
    assert check_skips.main([str(junit), str(everything)]) == 0
    out = capsys.readouterr().out
    assert "5 tests, 0 failed, 0 errors, 3 skipped" in out and "UNEXPECTED" not in out

    partial = _allow(tmp_path, "tests/test_mixed.py::* | *\n")
    assert check_skips.main([str(junit), str(partial)]) == 1
    out = capsys.readouterr().out
    assert "skip (UNEXPECTED): tests/test_module_skip.py: no ROS here" in out
    assert "1 unexpected skip(s)" in out

    # an allowed test that skips for another reason is not allowed
    other_reason = _allow(tmp_path, "tests/* | *CUDA*\n")
    assert check_skips.main([str(junit), str(other_reason)]) == 1
    assert "2 unexpected skip(s)" in capsys.readouterr().out

    assert check_skips.main([str(junit), str(_allow(tmp_path, ""))]) == 1


def test_no_tests_missing_report_and_bad_allowlist_fail(tmp_path: Path, capsys) -> None:
    code, junit = _run_pytest(tmp_path / "empty", {"test_nothing.py": "X = 1\n"})
    assert code == 5  # pytest: no tests collected
    allow = _allow(tmp_path, "")
    assert check_skips.main([str(junit), str(allow)]) == 1
    assert "no test ran" in capsys.readouterr().out
    assert check_skips.main([str(tmp_path / "missing.xml"), str(allow)]) == 1
    assert "cannot check the skips" in capsys.readouterr().out
    bad = _allow(tmp_path, "tests/test_x.py::test_y\n")
    assert check_skips.main([str(junit), str(bad)]) == 1
    assert "allow.txt:1: expected 'TEST_ID_PATTERN | REASON_PATTERN'" in capsys.readouterr().out


def test_the_repository_allowlist_parses() -> None:
    check_skips.read_allowlist(check_skips.ROOT / "tests" / "expected_skips.txt")
