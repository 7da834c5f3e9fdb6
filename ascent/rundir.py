"""A run directory's life: created empty (or replaced with ``--force``, ascent's own files only),
locked for as long as one process trains in it, and removed again if the run fails to start."""

from __future__ import annotations

import errno
import json
import os
import shutil
from datetime import datetime
from pathlib import Path
from typing import Any

from ascent.errors import AscentError
from ascent.files import atomic_write

__all__ = ["RUN_FILES", "RUN_DIRS", "prepare", "RunLock", "is_run_file", "remove_failed_start", "remove_temporary_files",
           "foreign_files", "seed_dirs", "read_seeds_file", "write_seeds_file"]

RUN_FILES = ("config.toml", "episodes.csv", "updates.csv", "evaluations.csv", "model.safetensors", "model.json",
             "best_model.safetensors", "best_model.json", "checkpoint.safetensors", "checkpoint.json", "run.json",
             "curves.png", "diagnostics.csv", "diagnostics.png", ".lock")
"""Every file a run writes into its directory (and its temporary files, ``.NAME.tmp``)."""
RUN_DIRS = ("tb", "wandb")
LOCK = ".lock"


def is_run_file(name: str) -> bool:
    return name in RUN_FILES or (name.startswith(".") and name.endswith(".tmp") and name[1:-4] in RUN_FILES)


def foreign_files(run_dir: Path) -> list[str]:
    """What in ``run_dir`` ascent did not write."""
    return sorted(p.name + ("/" if p.is_dir() else "") for p in run_dir.iterdir()
                  if not (is_run_file(p.name) or (p.name in RUN_DIRS and p.is_dir())))


def default_name(algo: str, env_id: str, seed: int) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{algo}-{env_id.split(':')[-1].replace('/', '-')}-s{seed}-{stamp}"


def prepare(run_dir: Path, force: bool) -> tuple[RunLock, bool]:
    """Create (or, with ``force``, clear) ``run_dir`` and lock it; (the lock, whether this call
    created the directory). Refuses a directory in use, a non-empty one without ``force``, and with
    ``force`` one that holds anything ascent did not write."""
    if run_dir.exists() and not run_dir.is_dir():
        raise AscentError(f"run directory {run_dir} is a file; choose another --out")
    created = not run_dir.exists()
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise AscentError(f"cannot create run directory {run_dir}: {e.strerror}; choose another --out") from None
    had_lock = (run_dir / LOCK).exists()
    lock = RunLock(run_dir)  # before looking inside: two fresh runs cannot both find it empty
    try:
        contents = [p for p in run_dir.iterdir() if p.name != LOCK]
        if contents:
            if not force:
                raise AscentError(f"run directory {run_dir} is not empty; pass --resume {run_dir} to continue it, "
                                  "--force to replace it, or choose another --out")
            foreign = foreign_files(run_dir)
            if foreign:
                shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
                raise AscentError(f"--force refuses to clear {run_dir}: it holds files ascent did not write "
                                  f"({shown}); move them or choose another --out")
            for p in contents:
                shutil.rmtree(p) if p.is_dir() else p.unlink()
    except BaseException:
        lock.release()
        if not had_lock:  # leave the directory as it was found
            (run_dir / LOCK).unlink(missing_ok=True)
            if created:
                run_dir.rmdir()
        raise
    return lock, created


def remove_failed_start(run_dir: Path, created: bool) -> None:
    """Undo ``prepare`` for a run that failed before its first update: its own files go, and the
    directory too where ``prepare`` created it."""
    for name in RUN_FILES:
        (run_dir / name).unlink(missing_ok=True)
    if created:
        try:
            run_dir.rmdir()
        except OSError:
            pass


class RunLock:
    """An exclusive ``flock`` on ``RUN_DIR/.lock``, held for the life of the run."""

    def __init__(self, run_dir: Path) -> None:
        import fcntl

        self.path = run_dir / LOCK
        try:
            self._fd: int | None = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise AscentError(f"cannot write to run directory {run_dir}: {e.strerror}") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(self._fd)
            self._fd = None
            if e.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise AscentError(f"run directory {run_dir} is in use by another ascent process; wait for it "
                                  "to finish or choose another --out") from None
            raise AscentError(f"cannot lock run directory {run_dir}: {e.strerror}") from None

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()


def remove_temporary_files(run_dir: Path) -> None:
    """Remove the ``.NAME.tmp`` files a kill mid-write leaves behind. Only with the run's lock held:
    another process's temporary file is a write in progress."""
    for name in RUN_FILES:
        (run_dir / f".{name}.tmp").unlink(missing_ok=True)


def write_seeds_file(run_dir: Path, record: dict[str, Any]) -> None:
    """A multi-seed run's ``seeds.json``: its algorithm, env and seeds (a text run's config too)."""
    atomic_write(run_dir / "seeds.json", json.dumps(record).encode())


def read_seeds_file(run_dir: str | Path) -> dict[str, Any] | None:
    """``write_seeds_file``'s record, or None where ``run_dir`` is not a multi-seed run (no
    readable ``seeds.json`` with a list of seeds)."""
    try:
        record = json.loads((Path(run_dir) / "seeds.json").read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and isinstance(record.get("seeds"), list) else None


def seed_dirs(run_dir: str | Path) -> list[Path] | None:
    """A multi-seed run's seed directories (``OUT/seed_k`` for each seed its ``seeds.json`` names,
    in that order, made or not yet), or None where ``run_dir`` is not a multi-seed run."""
    record = read_seeds_file(run_dir)
    return None if record is None else [Path(run_dir) / f"seed_{s}" for s in record["seeds"]]
