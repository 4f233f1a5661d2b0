"""Atomic file writes: nothing half written, ever.

Every writer of the toolkit (calibration files, plans, reports, models, result directories,
benchmark outputs) goes through these helpers: the data is written to a temporary file in the
target's directory, flushed to disk, and renamed over the target with :func:`os.replace`, so a
reader sees either the old file or the new one. A failure removes the temporary file and
leaves the old file untouched. This module is a dependency-free leaf, usable from every package.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_directory", "atomic_write_bytes", "atomic_write_text"]


def atomic_write_bytes(
    path: str | os.PathLike[str], data: bytes, *, mode: int | None = None, fsync: bool = True
) -> Path:
    """Write ``data`` to ``path`` atomically.

    Parameters
    ----------
    path : path-like
        The target; its parent directory is created if needed.
    data : bytes
        The complete content.
    mode : int, optional
        File permissions; default: those of the file being replaced, else ``0o644``
        (``mkstemp`` alone would give ``0o600``).
    fsync : bool
        Flush to disk before the rename (default), so a power loss cannot leave an empty file.

    Returns
    -------
    Path
        The target path.
    """
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    if mode is None:
        mode = (p.stat().st_mode & 0o777) if p.exists() else 0o644
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=parent)
    try:
        os.chmod(tmp, mode)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return p


def atomic_write_text(
    path: str | os.PathLike[str],
    text: str,
    *,
    encoding: str = "utf-8",
    mode: int | None = None,
    fsync: bool = True,
) -> Path:
    """Write ``text`` to ``path`` atomically (newlines as given, no translation)."""
    return atomic_write_bytes(path, text.encode(encoding), mode=mode, fsync=fsync)


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Build a directory in a temporary sibling and rename it into place on success.

    Yields the temporary directory to write into. On success it replaces ``path`` (an
    existing directory is moved aside first and removed after the swap); on any error the
    temporary directory is removed and ``path`` is left as it was.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}."))
    try:
        yield tmp
        os.chmod(tmp, 0o755)
        if target.exists():
            old = target.with_name(f".{target.name}.old.{os.getpid()}")
            os.replace(target, old)
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
