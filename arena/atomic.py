"""Atomic file output: a reader sees the old file or the complete new one, never a half-written one.

Write to a temporary file in the destination's directory (same file system, so the rename is
atomic), flush and fsync it, then ``os.replace`` it over the destination and fsync the directory.
Any exception inside the ``with`` block (KeyboardInterrupt included) removes the temporary file
and leaves the destination untouched. A hard kill can leave a hidden ``.NAME.*.tmp`` beside the
destination, never a truncated destination.

    with atomic_write("out/trials.csv", newline="") as f:
        f.write(...)

    with atomic_path("out/fig5.png") as tmp:  # for writers that want a path (savefig)
        fig.savefig(tmp, format="png")
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(directory: Path) -> None:
    """Make the rename itself durable (best effort: not every platform can open a directory)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _unlink_quietly(path: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[str]:
    """Yield a temporary path beside ``path``; on a clean exit it replaces ``path`` atomically.

    The temporary name keeps ``path``'s suffix so that tools which infer a format from it work.
    """
    dest = Path(path)
    directory = dest.parent if str(dest.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=f"{dest.suffix}.tmp", dir=directory)
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        # mkstemp creates 0600; give the result the permissions a plain open() would
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, dest)
    except BaseException:
        _unlink_quietly(tmp)
        raise
    _fsync_dir(directory)


@contextlib.contextmanager
def atomic_write(
    path: str | os.PathLike[str],
    mode: str = "w",
    *,
    encoding: str | None = "utf-8",
    newline: str | None = None,
) -> Iterator[IO]:
    """Open a temporary file for writing; on a clean exit it replaces ``path`` atomically.

    ``mode`` is "w" (text) or "wb" (binary); text files default to UTF-8.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write: mode must be 'w' or 'wb', not {mode!r}")
    binary = mode == "wb"
    with atomic_path(path) as tmp:
        with open(
            tmp, mode, encoding=None if binary else encoding, newline=None if binary else newline
        ) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
