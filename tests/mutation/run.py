"""``make mutate``: plant each bug of ``mutants.yaml`` in a scratch copy of the repository, one at
a time, run the tests listed for it, and report the mutants no test caught (survivors).

The scratch copy holds the files git tracks plus untracked ones it does not ignore; the tests run
with this checkout's ``.venv`` interpreter, from the scratch root, with ``PYTHONPATH`` set to it.
So everything imports the mutated copy: pytest itself (``pythonpath = ["."]``), ``python -c``
subprocesses, the ``athena-ros`` console script and the node executables of
``.venv/lib/athena_ros`` (they run ``python -m athena_ros.nodes.NAME``), not the copy
``make setup`` installed into the venv. The run checks that before planting anything.

Before the mutants, the listed tests run once on the unmutated copy: a mutant only counts as
caught if its tests pass without it. Exit status 0 when every mutant was caught, 1 otherwise
(a survivor, a mutant whose original text is not in its file exactly once, a failing baseline).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
MUTANTS = Path(__file__).with_name("mutants.yaml")


@dataclass(frozen=True)
class Mutant:
    id: str
    file: str
    original: str
    replacement: str
    tests: tuple[str, ...]
    description: str


def load_mutants(path: Path = MUTANTS) -> list[Mutant]:
    """The mutant list; every entry needs all fields, ids are unique."""
    entries = yaml.safe_load(path.read_text(encoding="utf8"))
    mutants = []
    for k, e in enumerate(entries):
        missing = {"id", "file", "original", "replacement", "tests", "description"} - set(e)
        if missing:
            raise ValueError(f"{path}: entry {k} lacks {sorted(missing)}")
        if e["original"] == e["replacement"]:
            raise ValueError(f"{path}: mutant {e['id']} changes nothing")
        mutants.append(Mutant(e["id"], e["file"], e["original"], e["replacement"],
                              tuple(e["tests"]), " ".join(e["description"].split())))
    ids = [m.id for m in mutants]
    if len(set(ids)) != len(ids):
        raise ValueError(f"{path}: duplicate mutant ids")
    return mutants


def copy_repository(dest: Path) -> None:
    """Tracked files plus untracked, not ignored ones (work in progress is mutated too)."""
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                         cwd=REPO, check=True, capture_output=True).stdout
    for name in sorted({n for n in out.decode().split("\0") if n}):
        src = REPO / name
        if src.is_file():
            target = dest / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, target)


def environment(scratch: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(scratch), *filter(None, [env.get("PYTHONPATH")])])
    env["PATH"] = os.pathsep.join([str(REPO / ".venv" / "bin"), env.get("PATH", "")])
    env.setdefault("AMENT_PREFIX_PATH", str(REPO / ".venv"))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def check_imports(python: str, scratch: Path, env: dict[str, str]) -> None:
    """The core, a node module and the console script all resolve to the scratch copy."""
    probe = ("import athena_ros, athena_ros.curation.job as j, athena_ros.nodes.common as n;"
             "print(athena_ros.__file__); print(j.__file__); print(n.__file__)")
    elsewhere = tempfile.gettempdir()  # a node started with another cwd still gets the copy
    for cwd in (scratch, elsewhere):
        out = subprocess.run([python, "-c", probe], cwd=cwd, env=env, check=True,
                             capture_output=True, text=True).stdout.split()
        wrong = [p for p in out if not Path(p).resolve().is_relative_to(scratch.resolve())]
        if wrong:
            raise SystemExit(f"mutate: {wrong} imported instead of the scratch copy {scratch}")
    script = REPO / ".venv" / "bin" / "athena-ros"
    if script.exists():
        first = script.read_text(encoding="utf8", errors="replace").splitlines()[0]
        if "python" not in first:
            raise SystemExit(f"mutate: {script} is not a Python entry point ({first!r})")


def run_tests(python: str, tests: tuple[str, ...], scratch: Path, env: dict[str, str],
              timeout: float) -> tuple[int | None, str]:
    """pytest exit status (None on timeout) and its output tail."""
    cmd = [python, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    try:
        proc = subprocess.run(cmd, cwd=scratch, env=env, capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        return None, out[-2000:]
    return proc.returncode, (proc.stdout + proc.stderr)[-4000:]


def first_failure(output: str) -> str:
    found = re.findall(r"^(?:FAILED|ERROR) (\S+)", output, re.M)
    return found[0] if found else output.strip().splitlines()[-1] if output.strip() else "?"


def plant(scratch: Path, m: Mutant) -> str:
    """Write the mutant into the copy; returns the original file text to restore."""
    path = scratch / m.file
    text = path.read_text(encoding="utf8")
    count = text.count(m.original)
    if count != 1:
        raise LookupError(f"{m.file}: the original text occurs {count} times (expected once); "
                          "update the mutant to the current code")
    path.write_text(text.replace(m.original, m.replacement), encoding="utf8")
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="+", default=None, help="run only these mutant ids")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--timeout", type=float, default=900.0,
                        help="seconds per test run (a mutant whose tests hang counts as caught)")
    parser.add_argument("--no-baseline", action="store_true",
                        help="skip the unmutated run of the listed tests")
    parser.add_argument("--keep", action="store_true", help="keep the scratch copy")
    args = parser.parse_args(argv)

    mutants = load_mutants()
    if args.only:
        unknown = set(args.only) - {m.id for m in mutants}
        if unknown:
            parser.error(f"unknown mutant ids {sorted(unknown)}")
        mutants = [m for m in mutants if m.id in args.only]
    if args.list:
        for m in mutants:
            print(f"{m.id:28s} {m.file}: {m.description}")
        return 0
    python = str(REPO / ".venv" / "bin" / "python")
    if not Path(python).exists():
        python = sys.executable
    scratch = Path(tempfile.mkdtemp(prefix="athena_mutate_"))
    try:
        copy_repository(scratch)
        env = environment(scratch)
        check_imports(python, scratch, env)
        print(f"mutate: {len(mutants)} mutants in {scratch}", flush=True)
        if not args.no_baseline:
            tests = tuple(dict.fromkeys(t for m in mutants for t in m.tests))
            t0 = time.monotonic()
            code, out = run_tests(python, tests, scratch, env, args.timeout * 2)
            if code != 0:
                print(f"mutate: the listed tests fail without any mutant (exit {code}):\n{out}")
                return 1
            print(f"mutate: baseline passes ({time.monotonic() - t0:.0f} s)", flush=True)
        survivors, broken = [], []
        for m in mutants:
            t0 = time.monotonic()
            try:
                original = plant(scratch, m)
            except LookupError as exc:
                broken.append(m.id)
                print(f"  STALE     {m.id}: {exc}", flush=True)
                continue
            try:
                code, out = run_tests(python, m.tests, scratch, env, args.timeout)
            finally:
                (scratch / m.file).write_text(original, encoding="utf8")
            seconds = time.monotonic() - t0
            if code == 0:
                survivors.append(m.id)
                print(f"  SURVIVED  {m.id} ({seconds:.0f} s): {m.description}", flush=True)
            elif code == 5:
                broken.append(m.id)
                print(f"  NO TESTS  {m.id}: pytest collected nothing from {list(m.tests)}")
            else:
                how = "timed out" if code is None else f"exit {code}, {first_failure(out)}"
                print(f"  caught    {m.id} ({seconds:.0f} s): {how}", flush=True)
        print(f"mutate: {len(mutants) - len(survivors) - len(broken)} caught, "
              f"{len(survivors)} survived{', ' + str(len(broken)) + ' broken' if broken else ''}"
              + (f": {', '.join(survivors + broken)}" if survivors or broken else ""))
        return 1 if survivors or broken else 0
    finally:
        if args.keep:
            print(f"mutate: scratch copy kept at {scratch}")
        else:
            shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
