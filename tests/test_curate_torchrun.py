"""``athena-ros curate --launcher torchrun --nproc 2`` equals the one-process run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from athena_ros.cli import main as cli


@pytest.mark.slow
def test_torchrun_curation_equals_one_process(sim_dataset, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(Path(__file__).resolve().parents[1])  # ranks run `-m athena_ros.cli`
    bags, ckpt = sim_dataset
    results, stores = {}, {}
    for name, extra in (("one", []), ("two", ["--launcher", "torchrun", "--nproc", "2"])):
        stores[name] = tmp_path / f"store_{name}"
        config = tmp_path / f"{name}.yaml"
        config.write_text(f"store:\n  root: {stores[name]}\nhessian:\n  rank: 8\n")
        out = tmp_path / f"{name}.json"
        assert cli(["curate", "--bags", str(bags), "--checkpoint", str(ckpt), "--ratio", "0.5",
                    "--method", "global", "--config", str(config), "--out", str(out),
                    *extra]) == 0
        results[name] = json.loads(out.read_text())
    one, two = results["one"], results["two"]
    assert [d["episode_id"] for d in one["demos"]] == [d["episode_id"] for d in two["demos"]]
    assert [d["kept"] for d in one["demos"]] == [d["kept"] for d in two["demos"]]
    np.testing.assert_allclose([d["score"] for d in two["demos"]],
                               [d["score"] for d in one["demos"]], rtol=1e-4, atol=1e-12)
    files = {name: sorted(p.relative_to(root) for p in root.rglob("*.npy"))
             for name, root in stores.items()}
    assert files["one"] and files["one"] == files["two"]
    for rel in files["one"]:
        assert np.array_equal(np.load(stores["one"] / rel), np.load(stores["two"] / rel))
