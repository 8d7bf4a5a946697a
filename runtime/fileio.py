"""Atomic output files: write to a temporary file beside the target, then rename.

A reader never sees a half-written file, and a failed run leaves no output.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

__all__ = ["OutputExistsError", "check_output", "atomic_writer", "atomic_write_bytes", "atomic_write_text"]


class OutputExistsError(FileExistsError):
    """The output exists and ``--force`` was not given."""


def check_output(path: str | Path, *, force: bool = False) -> Path:
    """Refuse to overwrite an existing output unless ``force``; returns the path.

    Call before any long work, so that a run is not wasted on a refused output.
    """
    path = Path(path)
    if path.exists() and not force:
        raise OutputExistsError(f"{path}: exists; pass --force to overwrite it")
    if path.parent and not path.parent.exists():
        raise FileNotFoundError(f"{path}: directory {path.parent} does not exist")
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_writer(path: str | Path, *, force: bool = False, text: bool = False):
    """Write a file atomically while streaming into it: ``with atomic_writer(p) as f: ...``.

    The data go to a temporary file beside ``path`` (same permissions a plain
    ``open(path, "w")`` would give: 0666 minus the umask), fsynced and renamed
    over ``path`` when the block ends without an exception; on an exception the
    temporary file is removed and ``path`` is untouched.
    """
    path = check_output(path, force=force)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with (os.fdopen(fd, "w", encoding="utf-8", newline="\n") if text else os.fdopen(fd, "wb")) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_bytes(path: str | Path, data: bytes, *, force: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (temp file + fsync + rename)."""
    with atomic_writer(path, force=force) as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str, *, force: bool = False) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"), force=force)
