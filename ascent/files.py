"""Writing files so that a kill or a full disk never leaves one half-written (no torch here: the
curve-drawing helper imports this without it)."""

from __future__ import annotations

import errno
import os
from pathlib import Path

from ascent.errors import AscentError

__all__ = ["atomic_write"]


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``path`` whole or not at all: a temporary file beside it, flushed, fsynced, renamed.
    A failure (a full or read-only disk) leaves the previous file intact and no temporary file,
    and is one line naming the file and the cause."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError as e:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        kept = " (the previous version is intact)" if path.exists() else ""
        raise AscentError(f"cannot write {path}: {e.strerror or e}{kept}; {_fix_for(e)}") from None


def _fix_for(e: OSError) -> str:
    if e.errno == errno.ENOSPC:
        return "free some space, then continue with ascent train --resume"
    if e.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        return "choose a writable directory"
    return "check the disk and the directory's permissions"
