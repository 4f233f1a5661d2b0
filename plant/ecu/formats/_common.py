"""Helpers shared by the calibration-file codecs (number formatting, text escaping)."""

from __future__ import annotations

import contextlib
import gc
import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from plant.errors import FormatError

_FLOAT_RE = re.compile(r"^[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?$")


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector while a large file is converted.

    Reading builds millions of small objects (XML elements, tokens, labels) that are all
    alive until the end; each automatic full collection would scan all of them again, which
    more than doubles the read time of a 50 000-label CDFX file. Nothing read here forms
    reference cycles that need collecting meanwhile. The previous state is restored on exit.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def fmt_float(v: float) -> str:
    """Shortest text that reads back to exactly ``v`` (Python ``repr``)."""
    return repr(float(v))


def parse_float(
    token: str,
    *,
    path: str | None = None,
    line: int | None = None,
    element: str | None = None,
    what: str = "number",
) -> float:
    """Parse one finite decimal number strictly; FormatError (with the location) otherwise."""
    if not _FLOAT_RE.match(token):
        raise FormatError(f"bad {what} {token!r}", path=path, line=line, element=element)
    v = float(token)
    if not math.isfinite(v):
        raise FormatError(
            f"{what} {token!r} is out of range", path=path, line=line, element=element
        )
    return v


def parse_floats(
    tokens: list, *, path: str | None = None, line: int | None = None, element: str | None = None
) -> list[float]:
    """Parse many finite numbers (fast path), FormatError naming the first bad one."""
    try:
        out = [float(t) for t in tokens]
    except ValueError:
        out = None
    if out is not None and all(map(math.isfinite, out)) and not any("_" in t for t in tokens):
        return out
    for t in tokens:
        parse_float(str(t), path=path, line=line, element=element)
    raise FormatError("bad numbers", path=path, line=line, element=element)  # pragma: no cover


_ESC = {"\\": "\\\\", '"': '\\"', "\n": "\\n", "\r": "\\r", "\t": "\\t"}
_UNESC = {"\\": "\\", '"': '"', "n": "\n", "r": "\r", "t": "\t"}
_NEEDS_ESC = re.compile(r'[\\"\n\r\t]')


def quote(text: str) -> str:
    """Double-quote ``text`` with backslash escapes for ``\\ " \\n \\r \\t``."""
    if _NEEDS_ESC.search(text):
        text = _NEEDS_ESC.sub(lambda m: _ESC[m.group(0)], text)
    return f'"{text}"'


def tokenize(line: str, *, path: str | None, lineno: int) -> list[str | Quoted]:
    """Split a line into bare tokens (``str``) and quoted strings (:class:`Quoted`)."""
    if '"' not in line:
        return list(line.split())
    out: list[str | Quoted] = []
    i, n = 0, len(line)
    while i < n:
        c = line[i]
        if c.isspace():
            i += 1
            continue
        if c == '"':
            buf: list[str] = []
            i += 1
            while True:
                if i >= n:
                    raise FormatError("unterminated quoted string", path=path, line=lineno)
                c = line[i]
                if c == "\\":
                    if i + 1 >= n:
                        raise FormatError("unterminated quoted string", path=path, line=lineno)
                    nxt = line[i + 1]
                    if nxt not in _UNESC:
                        raise FormatError(
                            f"unknown escape \\{nxt} in a quoted string", path=path, line=lineno
                        )
                    buf.append(_UNESC[nxt])
                    i += 2
                    continue
                if c == '"':
                    i += 1
                    break
                buf.append(c)
                i += 1
            out.append(Quoted("".join(buf)))
            continue
        j = i
        while j < n and not line[j].isspace() and line[j] != '"':
            j += 1
        out.append(line[i:j])
        i = j
    return out


class Quoted(str):
    """A token that was written in double quotes (so it is text, never a keyword)."""

    __slots__ = ()


def bare_message(exc: FormatError) -> str:
    """The message of ``exc`` without the ``path, line N, element: `` prefix."""
    where = [str(w) for w in (exc.path, f"line {exc.line}" if exc.line else None, exc.element) if w]
    prefix = f"{', '.join(where)}: " if where else ""
    text = str(exc)
    return text[len(prefix) :] if prefix and text.startswith(prefix) else text


@dataclass(frozen=True)
class Skipped:
    """A label a reader could not represent: its name, where it is and why."""

    name: str
    line: int | None
    reason: str
    element: str | None = None

    def __str__(self) -> str:
        where = f"line {self.line}" if self.line is not None else (self.element or "?")
        return f"{where}: {self.name}: {self.reason}"


class UnsupportedContentError(FormatError):
    """Labels a reader cannot represent; ``skipped`` lists every one (line and reason).

    Reading with ``skip_unsupported=True`` (CLI ``--skip-unsupported``) reads the rest.
    """

    def __init__(self, skipped: Sequence[Skipped], *, path: str | None = None) -> None:
        first = skipped[0]
        hint = "; --skip-unsupported (skip_unsupported=True) reads the other labels"
        if len(skipped) == 1:
            msg = first.reason + hint
        else:
            listed = "; ".join(
                f"{f'line {s.line}' if s.line is not None else s.element}: {s.reason}"
                for s in skipped
            )
            msg = f"{len(skipped)} labels cannot be read: {listed}{hint}"
        super().__init__(msg, path=path, line=first.line, element=first.element)
        self.skipped: list[Skipped] = list(skipped)
