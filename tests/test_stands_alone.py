"""The repository stands alone; nothing cites a design file it lacks."""

from __future__ import annotations

import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_no_file_cites_design_md() -> None:
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"],
                           cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    needle = "DESIGN" + ".md"  # spelled so that this file does not cite it
    assert "README.md" in files and not (REPO / needle).exists()
    citing = [f for f in files if (REPO / f).is_file()
              and needle in (REPO / f).read_text(encoding="utf8", errors="replace")]
    assert not citing, f"cite {needle}, which is not in the repository: {citing}"
