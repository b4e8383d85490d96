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

A set of files that belong together (a campaign's outputs) is replaced as one: :func:`atomic_set`
yields a temporary directory beside the destination; on a clean exit the two directories swap
places in one step, and the destination's other entries come along into the new one.

    with atomic_set("out", ("trials.csv", "summary.json")) as tmp:
        write(tmp / "trials.csv")
        write(tmp / "summary.json")
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Iterable, Iterator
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


# ---------------------------------------------------------------------- a set of files as one


@contextlib.contextmanager
def atomic_set(directory: str | os.PathLike[str], names: Iterable[str]) -> Iterator[Path]:
    """Yield a new, empty temporary directory beside ``directory``, for the files ``names``; on
    a clean exit those files replace their namesakes in ``directory`` together, in one step.

    - Until that step ``directory`` keeps what it held (an earlier complete set, or nothing);
      any exception in the block (KeyboardInterrupt included) removes the temporary directory
      and leaves ``directory`` untouched.
    - The step: the destination's other entries are hard-linked into the new directory, the two
      directories swap places (Linux ``renameat2(RENAME_EXCHANGE)``; elsewhere two renames, with
      ``directory`` absent for an instant), and whatever the new one still lacks (subdirectories,
      entries made meanwhile) is moved over. SIGINT and SIGTERM wait until it is done. Only the
      files ``names`` are replaced; the destination keeps its permissions.
    - A directory the swap cannot move (a mount point) gets the files one by one, each
      atomically but not as a set; :func:`atomic_set` then warns on stderr.
    - A hard kill can leave a hidden ``.DIR.new-*`` beside the destination, never a mix inside it.
    """
    names = tuple(names)
    dest = Path(os.path.realpath(directory))
    dest.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.new-", dir=dest.parent))
    try:
        yield tmp
        _fsync_dir(tmp)
        with _signals_held():
            os.chmod(tmp, os.stat(dest).st_mode & 0o7777)
            if not _swap(tmp, dest, names):
                print(
                    f"warning: {dest} could not be swapped; its files {', '.join(names)} were "
                    "replaced one by one",
                    file=sys.stderr,
                    flush=True,
                )
            shutil.rmtree(tmp, ignore_errors=True)  # now the previous set
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _swap(new: Path, dest: Path, names: tuple[str, ...]) -> bool:
    """Put the set in ``new`` in place of the one in ``dest`` (see :func:`atomic_set`); False if
    it could only be done file by file. Afterwards ``new`` holds what is to be discarded."""
    for entry in os.listdir(dest):
        if entry not in names:
            with contextlib.suppress(OSError):  # a directory, or no hard links here: moved below
                if os.path.isdir(dest / entry) and not os.path.islink(dest / entry):
                    continue
                os.link(dest / entry, new / entry, follow_symlinks=False)
    try:
        if not _exchange(new, dest):
            old = Path(tempfile.mkdtemp(prefix=f".{dest.name}.old-", dir=dest.parent))
            os.rmdir(old)
            os.rename(dest, old)
            try:
                os.rename(new, dest)
            except OSError:
                os.rename(old, dest)
                raise
            os.rename(old, new)
    except OSError as exc:
        if exc.errno not in (errno.EBUSY, errno.EXDEV, errno.EPERM, errno.EACCES):
            raise
        for name in names:  # a mount point, say: each file atomically, not the set
            if (new / name).exists():
                os.replace(new / name, dest / name)
        _fsync_dir(dest)
        return False
    for entry in os.listdir(new):
        if entry not in names and not os.path.lexists(dest / entry):
            os.rename(new / entry, dest / entry)
    _fsync_dir(dest)
    _fsync_dir(dest.parent)
    return True


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2); False where the system cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = (
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_uint,
    )
    renameat2.restype = ctypes.c_int
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM are delivered after the block (main thread only)."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(
        signal, "pthread_sigmask"
    ):
        yield
        return
    held = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
