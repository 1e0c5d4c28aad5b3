"""Pytest plugin (tests/conftest.py loads it): a small simulated dataset with a trained policy
and its labeled rollouts, recorded and trained once per test session.

Each module gets its own copy of the bags (``sim_dataset``), because curation writes its
results and caches under the bag root; the checkpoint is shared, and no test writes to it.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from athena_ros.cli import main as cli

SIM_TASKS = ["lift_right", "lift_left"]


@pytest.fixture(scope="session")
def _sim_dataset_once(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("sim_dataset")
    bags, ckpt = root / "bags" / "tiny", root / "tiny_policy"
    assert cli(["record-sim", "--tasks", *SIM_TASKS, "--episodes", "3", "--out", str(bags)]) == 0
    assert cli(["train", "--bags", str(bags), "--out", str(ckpt), "--preset", "tiny",
                "--steps", "40", "--no-progress"]) == 0
    assert cli(["eval", "--checkpoint", str(ckpt), "--tasks", *SIM_TASKS, "--episodes", "2",
                "--workers", "1", "--save-rollouts", str(bags), "--no-progress"]) == 0
    return bags, ckpt


@pytest.fixture(scope="module")
def sim_dataset(_sim_dataset_once, tmp_path_factory) -> tuple[Path, Path]:
    """(bags, checkpoint): 3 demos per task of ``SIM_TASKS`` recorded in simulation with the
    default defect mix, a tiny policy trained 40 steps on them, and 2 labeled rollouts per task
    of it in the same dataset; the bags are this module's copy."""
    bags, ckpt = _sim_dataset_once
    copy = tmp_path_factory.mktemp("sim_dataset_copy") / "bags" / bags.name
    shutil.copytree(bags, copy)
    return copy, ckpt
