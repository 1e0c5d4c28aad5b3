"""The user's own trainer (the finetuner's ``trainer``): a command with the retained list's path
substituted, or a ``module:function``; what it wrote is the checkpoint, a failure is named."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import pytest

from athena_ros.policy.external import (
    TrainerError,
    checkpoint_summary,
    is_callable_spec,
    retained_document,
    run_trainer,
)

WRITE = ("import json, pathlib, sys; d = json.loads(pathlib.Path(sys.argv[1]).read_text()); "
         "o = pathlib.Path(sys.argv[2]); o.mkdir(); "
         "(o / 'config.json').write_text(json.dumps({'step': len(d['kept']), 'loss_ema': 0.5}))")


def _document(tmp_path: Path) -> dict:
    return retained_document(tmp_path / "ds", ["b", "a"], tmp_path / "ckpt", {"method": "x"})


def _python(code: str, *args: str) -> str:
    return " ".join(shlex.quote(w) for w in (sys.executable, "-c", code)) + " " + " ".join(args)


def test_a_command_gets_the_list_and_writes_the_checkpoint(tmp_path: Path) -> None:
    out = run_trainer(_python(WRITE, "{retained}", "{out}"), _document(tmp_path), tmp_path / "w")
    assert out == (tmp_path / "ckpt").resolve()
    assert checkpoint_summary(out) == (2, 0.5)  # it read the two kept ids
    listing = json.loads((tmp_path / "w" / "retained.json").read_text())
    assert listing["kept"] == ["a", "b"] and listing["method"] == "x"


def test_without_the_placeholder_the_list_is_the_last_argument(tmp_path: Path) -> None:
    code = ("import pathlib, sys; o = pathlib.Path(sys.argv[1]); o.mkdir(); "
            "(o / 'list').write_text(sys.argv[2])")
    out = run_trainer(_python(code, "{out}"), _document(tmp_path), tmp_path / "w")
    assert (out / "list").read_text() == str(tmp_path / "w" / "retained.json")


def test_a_failing_or_silent_command_is_named(tmp_path: Path) -> None:
    with pytest.raises(TrainerError, match="exited 3: no GPU here"):
        run_trainer(_python("import sys; sys.exit('no GPU here') if 0 else "
                            "(sys.stderr.write('no GPU here'), sys.exit(3))"),
                    _document(tmp_path), tmp_path / "w")
    with pytest.raises(TrainerError, match="wrote no checkpoint"):
        run_trainer(_python("pass", "{retained}"), _document(tmp_path), tmp_path / "w")


def trainer_function(document: dict, out: Path) -> Path:
    """A trainer given as module:function (this test module's)."""
    target = Path(str(out) + "-mine")
    target.mkdir()
    (target / "kept").write_text(",".join(document["kept"]))
    return target


def test_a_module_function_is_called_with_the_list(tmp_path: Path) -> None:
    spec = f"{__name__}:trainer_function"
    assert is_callable_spec(spec) and not is_callable_spec("python train.py {retained}")
    out = run_trainer(spec, _document(tmp_path), tmp_path / "w")
    assert out.name == "ckpt-mine" and (out / "kept").read_text() == "a,b"
    assert checkpoint_summary(out)[0] == 0  # not one of ours: no steps known
    with pytest.raises(TrainerError, match="cannot import"):
        run_trainer(f"{__name__}:no_such_function", _document(tmp_path), tmp_path / "w")
