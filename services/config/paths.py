"""Files a command writes or reads, checked before anything starts, with one clear line when they cannot be used.

Also the output-folder lock: two runs writing the same folder would overwrite each other's files
and, worse, mix their numbers; the second one refuses (an advisory ``flock``, released by the
kernel when its holder dies, so a killed run leaves no stale lock).
"""

from __future__ import annotations

import errno
import fcntl
import os
from pathlib import Path

LOCK_NAME = ".swarm-run.lock"


class PathError(ValueError):
    """A path a command cannot use, said in one line (exit status 2)."""


def _reason(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def writable_dir(path: Path, what: str = "output folder") -> Path:
    """Create ``path`` (and its parents) if needed; PathError unless files can be created in it."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise PathError(f"{what} {path}: a file is in the way") from None
    except OSError as exc:
        raise PathError(f"{what} {path}: cannot create it: {_reason(exc)}") from None
    if not path.is_dir():
        raise PathError(f"{what} {path}: not a folder")
    probe = path / f".swarm-probe-{os.getpid()}"
    try:
        with open(probe, "wb") as f:
            f.write(b"x")
            f.flush()
    except OSError as exc:
        raise PathError(f"{what} {path}: cannot write in it: {_reason(exc)}") from None
    finally:
        try:
            probe.unlink()
        except OSError:
            pass
    return path


def writable_file(path: Path, what: str = "output file") -> Path:
    """PathError unless ``path`` can be written as a regular file (its folder is created if needed).

    Refused: a folder, a device or other non-regular file (``/dev/full``), a path through a file, a
    folder that cannot be written. Nothing is left behind: the check writes into the folder, not
    into ``path``.
    """
    if path.exists() and not path.is_file():
        kind = "a folder" if path.is_dir() else "not a regular file"
        raise PathError(f"{what} {path}: {kind}")
    if path.exists() and not os.access(path, os.W_OK):
        raise PathError(f"{what} {path}: not writable")
    writable_dir(path.parent, f"folder of {what} {path}")
    return path


def readable_file(path: Path, what: str = "input file") -> Path:
    """PathError unless ``path`` is a readable, non-empty regular file."""
    if not path.exists():
        raise PathError(f"{what} {path}: no such file")
    if path.is_dir():
        raise PathError(f"{what} {path}: a folder, not a file")
    if not path.is_file():
        raise PathError(f"{what} {path}: not a regular file")
    try:
        with open(path, "rb") as f:
            if not f.read(1):
                raise PathError(f"{what} {path}: empty file")
    except OSError as exc:
        raise PathError(f"{what} {path}: cannot read it: {_reason(exc)}") from None
    return path


class OutputLock:
    """Hold ``folder``'s run lock while in ``with``; PathError if another live run holds it (unless ``force``)."""

    def __init__(self, folder: Path, force: bool = False) -> None:
        self.folder = folder
        self.force = force
        self._fd: int | None = None

    def __enter__(self) -> "OutputLock":
        path = self.folder / LOCK_NAME
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise PathError(f"output folder {self.folder}: cannot open its lock file {LOCK_NAME}: {_reason(exc)}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise PathError(f"output folder {self.folder}: cannot lock it: {_reason(exc)}") from None
            if self.force:
                return self
            raise PathError(
                f"output folder {self.folder} is in use by another run (pid {holder}); give another --out, or --force to share it"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing releases the lock
            self._fd = None
