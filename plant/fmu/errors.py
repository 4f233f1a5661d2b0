"""Errors of the FMU adapter (subclasses of the toolkit's hierarchy in :mod:`plant.errors`)."""

from __future__ import annotations

from plant.errors import ConfigError, FormatError, PlantError


class FmuFileError(FormatError):
    """An FMU that cannot be used: missing, not a zip, no or bad ``modelDescription.xml``,
    an unsupported FMI version or kind, no binary for this platform (bad input: exit 2)."""


class FmuConnectionError(ConfigError):
    """A co-simulation connection list that is wrong (unknown port, unit mismatch, loop)."""


class FmuStepError(PlantError):
    """An FMU returned fmi2Discard, fmi2Error or fmi2Fatal (or raised) during a call.

    Attributes
    ----------
    instance : str
        Instance name.
    function : str
        The FMI function, e.g. ``fmi2DoStep``.
    status : str
        ``"discard"``, ``"error"``, ``"fatal"`` or ``"exception"``.
    time_s : float or None
        Communication point of the failed step.
    """

    def __init__(
        self, instance: str, function: str, status: str, time_s: float | None, detail: str = ""
    ) -> None:
        at = f" at t = {time_s:.6g} s" if time_s is not None else ""
        more = f": {detail}" if detail else ""
        super().__init__(f"FMU {instance!r}: {function} returned {status}{at}{more}")
        self.instance = instance
        self.function = function
        self.status = status
        self.time_s = time_s


class FmuTerminated(FmuStepError):
    """The FMU asked to stop (fmi2Discard with ``fmi2Terminated``): a clean end, not a crash."""


class FmuTimeout(FmuStepError, TimeoutError):
    """An FMU call did not return within its time limit (the instance is abandoned)."""
