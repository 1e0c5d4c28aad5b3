"""Smoke test: both benchmarks' --quick runs write well-formed JSON and their RESULTS.md tables."""

from __future__ import annotations

import json
import math

import pytest

from athena_ros.bench.common import update_section
from athena_ros.cli import main


@pytest.mark.slow
def test_quick_benchmarks_write_json_and_tables(tmp_path):
    results = tmp_path / "RESULTS.md"
    results.write_text("# results\n\n## Other section\n\nkept as is\n")
    for name in ("featurize", "hessian"):
        out = tmp_path / f"{name}.json"
        assert main(["bench", name, "--quick", "--out", str(out), "--results", str(results)]) == 0
        payload = json.loads(out.read_text())
        assert {"command", "machine", "date", "results", "summary"} <= payload.keys()
        assert payload["command"].startswith("athena-ros ") and payload["summary"]
        for row in payload["results"]:
            assert row["peak_rss_mb"] > 0 and row["incremental_rss_mb"] >= 0
        for s in payload["summary"]:
            numbers = [v for v in s.values() if isinstance(v, int | float)]
            assert numbers and all(math.isfinite(v) and v >= 0 for v in numbers)
    text = results.read_text()
    assert "## Other section\n\nkept as is" in text
    for heading in ("## Featurization: ATHENA vs dense", "## Hessian stage: RTA vs dense"):
        assert text.count(heading) == 1
    h = json.loads((tmp_path / "hessian.json").read_text())["summary"][0]
    assert h["dense_agreement_top50"] == 1.0


def test_update_section_replaces_only_its_own_section(tmp_path):
    path = tmp_path / "R.md"
    update_section(path, "A", "first")
    update_section(path, "B", "bee")
    update_section(path, "A", "second")
    text = path.read_text()
    assert text.count("## A") == 1 and "second" in text and "first" not in text
    assert text.index("## A") < text.index("## B") and "bee" in text
