"""Atomic file writes: a file is replaced whole or not at all, whatever stops the writer."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: name prefix of the temporary files of atomic writes (a killed writer's are removed by the next training)
TMP_PREFIX = ".tmp_"


def atomic_write(path: Path, write: Callable[[Path], Any], before_rename: Callable[[Path], Any] | None = None) -> Path:
    """Write ``path`` with ``write(tmp)`` on a temporary file beside it, fsync it, then rename it.

    A crash, a kill or a full disk at any point leaves the old ``path`` whole (or no file), never
    half a file.

    :param path: the file to (re)place
    :param write: writes the temporary file it is given
    :param before_rename: called with the complete temporary file just before the rename
    :return: ``path``
    """
    path = Path(path)
    tmp = path.with_name(f"{TMP_PREFIX}{os.getpid()}_{path.name}"[:255])
    try:
        write(tmp)
        with tmp.open("rb") as file:
            os.fsync(file.fileno())
        if before_rename is not None:
            before_rename(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (:func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: tmp.write_text(text))
