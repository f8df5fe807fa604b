"""Crash-safe file writes: a kill mid-write never destroys the previous good file.

Every file the library writes for the user (checkpoints, scores, summaries, figures) goes through
:func:`atomic_write`: the bytes land in a temporary file in the same directory, are flushed and fsynced, and only
then replace the destination with :func:`os.replace` (atomic on POSIX and Windows for a same-filesystem rename).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator

__all__ = ["atomic_write"]


def _permissions(path: Path) -> int:
    try:
        return path.stat().st_mode & 0o7777
    except FileNotFoundError:
        umask = os.umask(0)  # the only portable way to read the umask is to set it
        os.umask(umask)
        return 0o666 & ~umask


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb", **open_kwargs) -> Iterator[IO]:
    """Open a temporary file next to ``path`` for writing; on success it atomically becomes ``path``.

    If the block raises (or the process is killed), ``path`` keeps its previous content and the temporary file
    is removed (a kill can leave a ``.<name>.*.tmp`` file behind, never a torn ``path``).

    Args:
        path: destination file; its directory must exist.
        mode: ``"wb"`` (binary) or ``"w"`` (text); extra keyword arguments go to :func:`open` (``newline=``, ...).

    Raises:
        FileNotFoundError / NotADirectoryError: the destination directory does not exist or is not a directory.
        ValueError: ``mode`` is not a write mode.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.exists():
        raise FileNotFoundError(f"cannot write {path}: directory {directory} does not exist")
    if not directory.is_dir():
        raise NotADirectoryError(f"cannot write {path}: {directory} is not a directory")
    if "b" not in mode:
        open_kwargs.setdefault("encoding", "utf-8")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        # mkstemp creates the file 0600; the result should have the permissions an ordinary open() would give
        # (the replaced file's, or 0666 less the umask), or a checkpoint shared in a group is unreadable to it.
        os.chmod(tmp, _permissions(path))
        with os.fdopen(fd, mode, **open_kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    # The rename itself is durable only once the directory entry is on disk.
    with contextlib.suppress(OSError):
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
