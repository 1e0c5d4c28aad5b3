"""Writing a curation's report files so that crashes and concurrent runs never tear them.

The files of one report (``curation_<method>.json`` and its plots) are written under an
exclusive lock of the report directory (``.curation_<method>.lock``, an ``fcntl.flock`` that
the kernel releases if the writer dies), each replaced atomically
(:func:`athena_ros.atomic.write_atomic`), the result JSON last. Two runs writing the
same report at once therefore leave the set of one of them; a run killed midway leaves each
file old or new, never partial, and a rerun rewrites them. A full disk is a
:class:`CurationError` naming the file; the files not yet replaced keep their old contents.
"""

from __future__ import annotations

import errno
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from athena_ros.atomic import clean_temporaries, locked, write_atomic
from athena_ros.curation.usable import CurationError


def figure_bytes(fig: Any, dpi: int = 100) -> bytes:
    """A matplotlib figure as PNG bytes (the figure is closed)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def write_files(lock_file: Path, files: Sequence[tuple[Path, str | bytes]]) -> None:
    """Replace each ``(path, data)`` atomically, in order, holding ``lock_file``."""
    try:
        clean_temporaries(lock_file.parent)
        with locked(lock_file):
            for path, data in files:
                write_atomic(path, data, f"report.{path.name}")
    except OSError as exc:
        full = exc.errno in (errno.ENOSPC, errno.EDQUOT)
        raise CurationError(
            f"cannot write the curation report in {lock_file.parent}: {exc.strerror or exc}"
            f"{' (free space and run again)' if full else ''}; files not yet written keep "
            "their earlier contents") from None
