"""The README's "Bring your own policy" commands run as written: its first ``bash`` block is
extracted from README.md and run by bash in a fresh folder that holds the plug-in package (as
a user's folder would), with athena-ros on PATH."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def section_blocks(title: str = "### Bring your own policy") -> list[tuple[str, str]]:
    """(language, body) of every fenced block of the README section ``title``."""
    text = (REPO / "README.md").read_text()
    start = text.index(title)
    end = min(i for i in (text.find("\n## ", start + 1), text.find("\n### ", start + 1))
              if i > 0)
    return re.findall(r"```(\w*)\n(.*?)```", text[start:end], flags=re.S)


def test_the_section_documents_what_a_user_needs() -> None:
    text = "".join(body for _, body in section_blocks())
    section = (REPO / "README.md").read_text().split("### Bring your own policy")[1][:9000]
    for needed in ("PYTHONPATH", "athena_ros.adapters", "load_episodes", "qpos", "noise_shape",
                   "MultiheadAttention", "min_coverage", "act(observation)", "policy_runner",
                   "token", "--save-rollouts"):
        assert needed in section, needed
    assert "athena-ros curate" in text and "ros2 run athena_ros curator" in text


def test_readme_commands_run_as_written(tmp_path: Path) -> None:
    lang, script = next((lang, body) for lang, body in section_blocks() if lang == "bash")
    assert "athena-ros curate" in script and "--adapter" in script
    (tmp_path / "tests").symlink_to(REPO / "tests")  # the user's folder holds the plug-in
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}"
           f"{os.environ.get('PATH', '')}", "OMP_NUM_THREADS": "1"}
    env.pop("PYTHONPATH", None)
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "lift_right: kept 2 of 3" in done.stdout
    result = json.loads((tmp_path / "lab" / "bags_report" / "curation_athena.json").read_text())
    assert result["rollouts_used"] == 2 and result["coverage"]["share"] >= 0.9
