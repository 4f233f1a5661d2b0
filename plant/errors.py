"""The toolkit's error hierarchy.

One root class, :class:`ToolkitError`, with domain subclasses that also inherit the matching
builtin, so callers can catch either (``except TimeoutError`` works for a transport timeout).
Errors carry context (the key, the frame, every problem found) as attributes.

This module is a leaf with no dependencies so every package (``plans`` included) can use it.

The CLI maps errors to exit codes: subclasses of :class:`ValueError` (bad input) exit 2,
everything else exits 1.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence


class ToolkitError(Exception):
    """Root of every error raised deliberately by the toolkit."""


class ConfigError(ToolkitError, ValueError):
    """Bad configuration or input: a campaign file, a CLI argument, a parameter.

    Parameters
    ----------
    message : str
        Human-readable one-line summary.
    problems : sequence of str, optional
        Every problem found (for files with several mistakes), each naming where and why.
    key : str, optional
        The key, field or signal the (first) problem is about.
    """

    def __init__(
        self, message: str, *, problems: Sequence[str] | None = None, key: str | None = None
    ) -> None:
        super().__init__(message)
        self.problems: list[str] = list(problems) if problems else [message]
        self.key = key


class SignalError(ConfigError):
    """Unknown signal name, or a NaN / infinite value for a signal."""

    def __init__(
        self, message: str, *, signal: str | None = None, valid: Iterable[str] | None = None
    ) -> None:
        super().__init__(message, key=signal)
        self.signal = signal
        self.valid = sorted(valid) if valid is not None else None


class UnknownNameError(ConfigError, KeyError):
    """A name (model preset, cycle, format, ...) that is not one of the valid ones."""

    def __init__(self, kind: str, name: str, valid: Iterable[str]) -> None:
        self.kind = kind
        self.name = name
        self.valid = sorted(valid)
        super().__init__(f"unknown {kind} {name!r}; valid: {', '.join(self.valid)}", key=name)

    def __str__(self) -> str:  # KeyError would quote the message otherwise
        return str(self.args[0])


class PlanError(ConfigError):
    """A DoE plan cannot be made or does not match its campaign."""


class FormatError(ToolkitError, ValueError):
    """A malformed calibration, plan or data file.

    Parameters
    ----------
    message : str
        What is wrong.
    path : str, optional
        File the error is in.
    line : int, optional
        1-based line number (text formats).
    element : str, optional
        Element path (XML formats), e.g. ``/MSRSW/SW-SYSTEMS/SW-SYSTEM[1]``.
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | None = None,
        line: int | None = None,
        element: str | None = None,
    ) -> None:
        where = []
        if path:
            where.append(str(path))
        if line is not None:
            where.append(f"line {line}")
        if element:
            where.append(element)
        full = f"{': '.join([', '.join(where), message]) if where else message}"
        super().__init__(full)
        self.path = path
        self.line = line
        self.element = element


class PlantError(ToolkitError, RuntimeError):
    """The plant simulation failed (diverged, not ready, wrong state)."""


class OperatingPointError(PlantError, ValueError):
    """A requested operating point cannot be reached (e.g. torque above full load)."""


class TransportError(ToolkitError, OSError):
    """A link fault: socket or bus error, closed transport, stream stopped."""


class TransportTimeout(TransportError, TimeoutError):
    """No (valid) answer within the timeout."""


class StreamStale(TransportError):
    """The measurement stream stopped: no new data within the allowed age."""


class FrameError(TransportError, ValueError):
    """A frame failed a check (length, CRC, counter, id, authentication).

    Parameters
    ----------
    reason : str
        Short machine-readable reason, used as the counter key (``"crc"``, ``"length"``...).
    frame : bytes, optional
        The offending bytes.
    """

    def __init__(
        self, reason: str, message: str | None = None, *, frame: bytes | None = None
    ) -> None:
        super().__init__(message or reason)
        self.reason = reason
        self.frame = frame


class RemoteError(ToolkitError, RuntimeError):
    """The plant answered a command with an error code."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(f"plant refused the command (code {code}): {message}")
        self.code = code


class BenchError(ToolkitError, RuntimeError):
    """The bench run failed (limit abort, lost plant, store problem)."""


class StoreError(ToolkitError, RuntimeError):
    """The measurement store is unusable or belongs to another campaign."""


class ModelError(ToolkitError, ValueError):
    """A surrogate model cannot be fitted or used (too few points, NaN, not fitted)."""


class OptimisationError(ToolkitError, RuntimeError):
    """An optimisation found no feasible solution; ``binding`` names the constraints and
    ``least`` gives, for an unreachable budget, the least value that could be reached."""

    def __init__(
        self, message: str, *, binding: Sequence[str] = (), least: dict | None = None
    ) -> None:
        super().__init__(message)
        self.binding = list(binding)
        self.least = dict(least or {})
