"""Point the ROS wheels' generated cmake export files at this interpreter's headers.

The PyPI ``ros-jazzy-*`` message wheels ship ``share/*/cmake/*__rosidl_generator_pyExport.cmake``
files that name the wheel builder's include directories
(``/opt/python/cp311-cp311/include/python3.11`` and its numpy include). Building any interface
package against them (athena_msgs) fails until they name this interpreter's ``sysconfig``
include and ``numpy.get_include()`` (README "Stack notes"). Idempotent; run again after any
reinstall of message wheels.

Usage: python fix_cmake_exports.py PREFIX
"""

from __future__ import annotations

import re
import sys
import sysconfig
from pathlib import Path

import numpy

_PYTHON_INCLUDE = re.compile(r"/opt/python/cp3\d+-cp3\d+/include/python3\.\d+")
_NUMPY_INCLUDE = re.compile(
    r"/opt/python/cp3\d+-cp3\d+/lib/python3\.\d+/site-packages/numpy/(?:_core|core)/include"
)


def fix_exports(prefix: Path) -> list[Path]:
    """Rewrite every export file under ``prefix/share`` that names foreign include dirs."""
    python_include = sysconfig.get_paths()["include"]
    numpy_include = numpy.get_include()
    changed = []
    for path in sorted(prefix.glob("share/*/cmake/*__rosidl_generator_pyExport.cmake")):
        text = path.read_text()
        fixed = _NUMPY_INCLUDE.sub(numpy_include, _PYTHON_INCLUDE.sub(python_include, text))
        if fixed != text:
            path.write_text(fixed)
            changed.append(path)
    return changed


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    prefix = Path(sys.argv[1]).resolve()
    if not (prefix / "share").is_dir():
        print(f"fix_cmake_exports: {prefix}/share does not exist", file=sys.stderr)
        return 1
    changed = fix_exports(prefix)
    print(f"fix_cmake_exports: rewrote {len(changed)} export file(s) under {prefix}/share")
    return 0


if __name__ == "__main__":
    sys.exit(main())
