"""Output safety: never replace what the project did not write, never leave temp files behind.

* :func:`guard_directory` refuses (``ConfigError``, exit 2, naming the path) to replace a
  directory unless it is empty or holds the project's own manifest of the same kind
  (:data:`KINDS`); with ``force`` the old one is moved aside to a visible
  ``NAME.old-YYYYmmdd-HHMMSS`` instead of being deleted. A regular file in the way is
  refused the same way.
* :func:`guard_run_directory` does the same for a ``calibrate run`` directory (empty, or one
  holding a previous run's plan / store).
* :func:`safe_name` turns a campaign name into one path component (no separators, no
  ``..``, no leading dot, at most 80 characters) for the default run directory.
* :func:`sweep_stale` removes the temporary files and directories that the atomic writers
  of :mod:`plant.fileio` leave beside a target when the process is killed (SIGKILL): the next
  write of the same target finds and removes them. SIGTERM is turned into an exception by
  the CLI so the writers' own clean-up runs.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from plant.errors import ConfigError

log = logging.getLogger(__name__)

__all__ = [
    "KINDS",
    "PNG_METADATA",
    "aside",
    "check_png",
    "guard_directory",
    "guard_file",
    "guard_run_directory",
    "safe_name",
    "sweep_stale",
]

#: A temporary file or directory older than this is not being written any more.
STALE_S = 60.0


def _json_field(path: Path, key: str) -> object:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc.get(key) if isinstance(doc, dict) else None


def _is_models(d: Path) -> bool:
    return _json_field(d / "manifest.json", "format") == "hil-calibrate.fitted-set"


def _is_result(d: Path) -> bool:
    return (d / "calibration.json").is_file() and bool(_json_field(d / "result.json", "campaign"))


#: Directory kinds the project replaces whole: what it is called, the manifest that marks
#: it as the project's own, and the test.
KINDS: dict[str, tuple[str, str, Callable[[Path], bool]]] = {
    "models": ("fitted-model directory", "manifest.json", _is_models),
    "result": ("optimisation result directory", "result.json + calibration.json", _is_result),
}


def aside(p: Path) -> Path:
    """Move ``p`` to a visible ``NAME.old-YYYYmmdd-HHMMSS`` beside it; returns the new path."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    target = p.with_name(f"{p.name}.old-{stamp}")
    i = 1
    while target.exists():
        target = p.with_name(f"{p.name}.old-{stamp}-{i}")
        i += 1
    os.replace(p, target)
    log.warning("moved %s aside to %s", p, target)
    return target


def guard_directory(path: str | os.PathLike[str], kind: str, *, force: bool = False) -> None:
    """Check that ``path`` may be replaced by a new directory of ``kind`` (see the module).

    Raises
    ------
    ConfigError
        ``path`` is a file, or a non-empty directory without the project's manifest of this
        kind, and ``force`` is not set.
    """
    what, manifest, is_own = KINDS[kind]
    p = Path(path)
    if not os.path.lexists(p):
        return
    if p.is_dir() and not p.is_symlink():
        if not any(p.iterdir()) or is_own(p):
            return
        why = f"is a directory without hil-calibrate's {manifest} (not our {what})"
    else:
        why = "exists and is not a directory"
    if force:
        aside(p)
        return
    raise ConfigError(
        f"{str(p)!r} {why}; refusing to replace it: choose another path, or force to move it aside",
        key=kind,
    )


#: Bytes every file the project writes carries near its start (a DCM comment, the CDFX
#: company name, the JSON format and CSV provenance rows).
MARKER = b"hil-calibrate"
#: How much of an existing file is searched for :data:`MARKER`.
MARKER_SPAN = 1 << 16


def guard_file(path: str | os.PathLike[str], *, force: bool = False, flag: str = "-o") -> None:
    """Check that file ``path`` may be replaced: absent, empty, or written by hil-calibrate
    (:data:`MARKER` in its first or last :data:`MARKER_SPAN` bytes); with ``force`` another file is
    moved aside to a visible ``NAME.old-YYYYmmdd-HHMMSS``.

    Raises
    ------
    ConfigError
        ``path`` is a directory or not a regular file, or a file the project did not write
        and ``force`` is not set.
    """
    p = Path(path)
    if not os.path.lexists(p):
        return
    if p.is_dir():
        raise ConfigError(f"{flag}: {str(p)!r} is a directory; give a file name", key=flag)
    if not p.is_file():
        raise ConfigError(f"{flag}: {str(p)!r} is not a regular file", key=flag)
    with open(p, "rb") as fh:
        head = fh.read(MARKER_SPAN)
        size = fh.seek(0, os.SEEK_END)
        if size > MARKER_SPAN:  # formats that keep metadata in a footer (Parquet)
            fh.seek(max(MARKER_SPAN, size - MARKER_SPAN))
            head += fh.read(MARKER_SPAN)
    if not head or MARKER in head:
        return
    if force:
        aside(p)
        return
    raise ConfigError(
        f"{flag}: {str(p)!r} exists and was not written by hil-calibrate; refusing to replace "
        "it: choose another path, or --force to move it aside",
        key=flag,
    )


#: Files whose presence marks a directory as a previous ``calibrate run``.
RUN_MARKERS = ("plan.csv", "store.db")


def guard_run_directory(path: str | os.PathLike[str], *, force: bool = False) -> None:
    """Check that ``calibrate run`` may write into ``path``: absent, empty, or a previous run
    (it holds ``plan.csv`` or ``store.db``); ``force`` writes into any directory (the run
    writes only its own files there; foreign directories in its way are moved aside).

    Raises
    ------
    ConfigError
        ``path`` is a file, or a non-empty directory of something else.
    """
    p = Path(path)
    if not os.path.lexists(p):
        return
    if not p.is_dir():
        raise ConfigError(f"{str(p)!r} exists and is not a directory", key="output")
    if force or not any(p.iterdir()) or any((p / m).exists() for m in RUN_MARKERS):
        return
    raise ConfigError(
        f"{str(p)!r} is a non-empty directory that holds no previous run (no "
        f"{' or '.join(RUN_MARKERS)}); refusing to write into it: choose another directory, "
        "or force",
        key="output",
    )


_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_name(name: str, *, limit: int = 80) -> str:
    """``name`` as one harmless path component: characters other than letters, digits,
    ``.``, ``_``, ``-`` become ``_``, leading dots / dashes / underscores are dropped, ``..``
    is broken up, and the result is at most ``limit`` characters (``campaign`` if empty)."""
    s = _UNSAFE.sub("_", name).replace("..", "_")
    s = s.lstrip("._-")[:limit].rstrip("._-")
    return s or "campaign"


def sweep_stale(target: str | os.PathLike[str], *, older_than_s: float = STALE_S) -> list[Path]:
    """Remove what a killed atomic write of ``target`` left beside it.

    :mod:`plant.fileio` writes ``.NAME.<8 random>.tmp`` files, ``.NAME.<8 random>``
    directories, and moves a replaced directory to ``.NAME.old.<pid>``; those not touched for
    ``older_than_s`` seconds belong to no live writer. Nothing else is touched (an editor's
    ``.NAME.swp`` stays). Returns what was removed.
    """
    p = Path(target)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        return []
    name = re.escape(p.name)
    tmp_file = re.compile(rf"\.{name}\.[A-Za-z0-9_]{{8}}\.tmp")
    tmp_dir = re.compile(rf"\.{name}\.([A-Za-z0-9_]{{8}}|old\.[0-9]+)")
    now = time.time()
    removed = []
    for q in parent.iterdir():
        is_dir = q.is_dir() and not q.is_symlink()
        pattern = tmp_dir if is_dir else tmp_file
        if not pattern.fullmatch(q.name):
            continue
        try:
            if now - q.lstat().st_mtime < older_than_s:
                continue
            shutil.rmtree(q) if is_dir else q.unlink()
        except OSError as exc:  # another process removed it, or we may not: leave it
            log.debug("could not remove stale %s: %s", q, exc)
            continue
        log.info("removed %s (left by an interrupted write)", q)
        removed.append(q)
    return removed


#: Matplotlib ``savefig(metadata=...)`` of every PNG the project writes: the writer's mark in
#: the PNG's text chunk (near the start of the file), so :func:`guard_file` knows our plots.
PNG_METADATA = {"Software": "hil-calibrate"}


def check_png(path: str | None, *, flag: str = "--plot", force: bool = False) -> Path | None:
    """A ``--plot FILE.png`` checked before the work: a ``.png`` name in an existing folder,
    not a file hil-calibrate did not write (:func:`guard_file`); None when not given."""
    if path is None:
        return None
    out = Path(path)
    if out.suffix.lower() != ".png":
        raise ConfigError(f"{flag} {path}: must be a .png file", key=flag)
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(f"{flag} {path}: directory {str(parent)!r} does not exist", key=flag)
    guard_file(out, force=force, flag=flag)
    return out
