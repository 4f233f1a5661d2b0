"""Scenarios: timed set-points for a plant of the family, run and checked.

A scenario is data: which plant, for how long, the inputs over time and the figures a run
must meet. It is a small TOML file (or a CSV of set-points only); the runner drives any
:class:`plant.family.PlantModel` through it and returns the trace and the checks.

TOML format
-----------
::

    [scenario]
    name = "start-run-stop"        # default: the file name
    model = "aero-diesel"          # plant registry name (the CLI's --model wins)
    description = "one line"
    duration_s = 18.0
    record_hz = 100.0              # trace rate (default: the plant's control rate)

    [parameters]                   # reset parameters of the plant (optional)
    starter_mode = "A"

    [initial]                      # inputs at t = 0 (optional)
    prop_speed_set_rpm = 2200

    [[setpoint]]                   # at t_s, set one or more inputs ...
    t_s = 3.0
    ramp_s = 1.0                   # ... ramping linearly over ramp_s (default 0: a step)
    fuel_cmd_pct = 100

    [[check]]                      # a figure the run must meet (see below)
    name = "idle speed"
    signal = "speed_rpm"
    kind = "mean"
    window_s = [2.5, 3.0]          # [start, end) in s; default the whole run
    target = 800.0
    tol = 10.0                     # or min = / max = (bounds of the measured value)
    when = ["prop_speed_rpm", "<", 2150]   # optional: only samples where this holds
    ref = "reference figure 5"     # optional: where the figure comes from

    [plot]                         # optional: panels of --plot, signals per panel
    panels = [["speed_rpm", "prop_speed_rpm"], ["rack_pct"]]

Set-point times must not decrease from one entry to the next, and a ramp of a signal must
end before that signal's next set-point. Set-points take effect at the first control task
(``plant.control_rate_hz``) at or after their time; ramps are sampled at that rate.

CSV format (set-points only): a header ``time_s,signal,value`` (optional fourth column
``ramp_s``), one set-point per line; the duration is the last set-point's end plus 1 s.

Check kinds (the measured value, compared with ``[target - tol, target + tol]`` or
``[min, max]``):

==================  ====================================================================
``mean``            mean of the samples
``all``             every sample (the reported value is the sample farthest out of range)
``max`` / ``min``   largest / smallest sample (and its time)
``at``              the sample at the window's start
``first_above``     first time the signal exceeds ``level`` (s)
``first_below``     first time the signal drops below ``level`` (s)
``settle``          time from which every later sample in the window stays within
                    ``level +/- band`` (s)
``step_max``        largest change between consecutive samples
``rise_max``        largest increase between consecutive samples (0: non-increasing)
==================  ====================================================================

Errors (unknown signal, a set-point that is not an input, a value out of the signal's range,
times out of order, a bad check) raise :class:`~plant.errors.FormatError` naming the file and
line.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import re
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from plant.errors import ConfigError, FormatError, UnknownNameError

log = logging.getLogger(__name__)

#: Directory of the shipped scenarios: ``<model>/<name>.toml`` or ``<name>.toml``.
SCENARIO_DIR = Path(__file__).parent / "data" / "scenarios"

CHECK_KINDS = (
    "mean",
    "all",
    "max",
    "min",
    "at",
    "first_above",
    "first_below",
    "settle",
    "step_max",
    "rise_max",
)
_OPS: dict[str, Callable[[np.ndarray, float], np.ndarray]] = {
    "<": np.less,
    "<=": np.less_equal,
    ">": np.greater,
    ">=": np.greater_equal,
}


# ==================================================================================================
# The data
# ==================================================================================================
@dataclass(frozen=True)
class SetPoint:
    """From ``t_s``, ``signal`` goes to ``value`` (linearly over ``ramp_s``)."""

    t_s: float
    signal: str
    value: float | str
    ramp_s: float = 0.0
    line: int | None = None


@dataclass(frozen=True)
class Check:
    """A figure of the run (see the module docstring for the kinds)."""

    name: str
    signal: str
    kind: str
    window_s: tuple[float, float] | None = None
    low: float = -math.inf
    high: float = math.inf
    level: float | None = None
    band: float | None = None
    when: tuple[str, str, float] | None = None
    ref: str = ""
    line: int | None = None
    centred: bool = False

    def expectation(self) -> str:
        """The pass condition as text (``800 +/- 10``, ``<= 2310``, ``in [15, 21]``)."""
        lo, hi = self.low, self.high
        if self.centred:
            return f"{_fmt((lo + hi) / 2.0)} +/- {_fmt((hi - lo) / 2.0)}"
        if lo == hi:
            return f"= {_fmt(lo)}"
        if math.isfinite(lo) and math.isfinite(hi):
            return f"in [{_fmt(lo)}, {_fmt(hi)}]"
        if math.isfinite(hi):
            return f"<= {_fmt(hi)}"
        if math.isfinite(lo):
            return f">= {_fmt(lo)}"
        return "(any)"


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario (see the module docstring)."""

    name: str
    duration_s: float
    setpoints: tuple[SetPoint, ...] = ()
    checks: tuple[Check, ...] = ()
    initial: Mapping[str, float | str] = field(default_factory=dict)
    parameters: Mapping[str, float | str] = field(default_factory=dict)
    model: str | None = None
    description: str = ""
    record_hz: float | None = None
    source: str = "<string>"
    plot_panels: tuple[tuple[str, ...], ...] = ()

    def signals_set(self) -> list[str]:
        """Input names the scenario sets, in first-use order."""
        names = list(self.initial)
        names += [s.signal for s in self.setpoints if s.signal not in names]
        return list(dict.fromkeys(names))


@dataclass
class CheckResult:
    """Outcome of one :class:`Check`: the measured value, its time if any, pass or fail."""

    check: Check
    value: float
    passed: bool
    time_s: float | None = None
    detail: str = ""

    def as_dict(self) -> dict[str, Any]:
        """Plain dict for JSON."""
        c = self.check
        return {
            "name": c.name,
            "signal": c.signal,
            "kind": c.kind,
            "window_s": list(c.window_s) if c.window_s else None,
            "value": None if math.isnan(self.value) else self.value,
            "time_s": self.time_s,
            "expected": c.expectation(),
            "low": c.low if math.isfinite(c.low) else None,
            "high": c.high if math.isfinite(c.high) else None,
            "passed": self.passed,
            "detail": self.detail,
            "ref": c.ref,
        }


@dataclass
class ScenarioResult:
    """Trace and checks of :func:`run_scenario`."""

    scenario: Scenario
    model: str
    trace: pd.DataFrame
    checks: list[CheckResult]
    wall_s: float
    clamped: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        """True when every check passed."""
        return all(c.passed for c in self.checks)


def _fmt(v: float) -> str:
    return f"{v:.4g}"


# ==================================================================================================
# Loading
# ==================================================================================================
def list_scenarios(model: str | None = None) -> list[str]:
    """Names of the shipped scenarios (those of ``model`` first, then the generic ones)."""
    names: list[str] = []
    dirs = ([SCENARIO_DIR / model] if model else []) + [SCENARIO_DIR]
    for d in dirs:
        if d.is_dir():
            names += sorted(p.stem for p in d.glob("*.toml"))
    return list(dict.fromkeys(names))


def find_scenario(name: str, model: str | None = None) -> Path:
    """The file of a shipped scenario ``name`` (for ``model``), or ``name`` as a path.

    Raises
    ------
    UnknownNameError
        Neither a file nor a shipped scenario (the message lists the shipped ones).
    """
    p = Path(name)
    if p.suffix.lower() in (".toml", ".csv") and p.is_file():
        return p
    for d in ([SCENARIO_DIR / model] if model else []) + [SCENARIO_DIR]:
        f = d / f"{name}.toml"
        if f.is_file():
            return f
    if not model:
        for f in sorted(SCENARIO_DIR.glob(f"*/{name}.toml")):
            return f
    raise UnknownNameError("scenario (file or shipped name)", name, list_scenarios(model))


def load_file(path: str | Path) -> Scenario:
    """Read a scenario file (``.toml`` or ``.csv``)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise FormatError(f"cannot read scenario: {exc.strerror}", path=str(p)) from None
    if p.suffix.lower() == ".csv":
        return loads_csv(text, name=p.stem, source=str(p))
    return loads(text, name=p.stem, source=str(p))


def load(fp: io.TextIOBase, *, name: str = "scenario", source: str = "<stream>") -> Scenario:
    """Read a TOML scenario from a text stream."""
    return loads(fp.read(), name=name, source=source)


def _header_lines(text: str, table: str) -> list[int]:
    """1-based line numbers of the ``[[table]]`` headers, in order."""
    pat = re.compile(rf"^\s*\[\[\s*{re.escape(table)}\s*\]\]\s*(#.*)?$")
    return [k + 1 for k, line in enumerate(text.splitlines()) if pat.match(line)]


def _key_line(text: str, section: str, key: str) -> int | None:
    """Line of ``key =`` inside ``[section]`` (first match), for error messages."""
    in_sec = False
    for k, line in enumerate(text.splitlines()):
        s = line.strip()
        if s.startswith("["):
            in_sec = s.strip("[] ") == section
        elif in_sec and re.match(rf"^{re.escape(key)}\s*=", s):
            return k + 1
    return None


def _num(v: Any, what: str, source: str, line: int | None) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise FormatError(f"{what}: {v!r} is not a finite number", path=source, line=line)
    return float(v)


def loads(text: str, *, name: str = "scenario", source: str = "<string>") -> Scenario:
    """Parse a TOML scenario (see the module docstring)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        raise FormatError(
            f"not valid TOML: {exc}", path=source, line=int(m.group(1)) if m else None
        ) from None
    unknown = sorted(set(doc) - {"scenario", "parameters", "initial", "setpoint", "check", "plot"})
    if unknown:
        raise FormatError(
            f"unknown section(s) {', '.join(unknown)}; valid: scenario, parameters, initial, "
            "setpoint, check, plot",
            path=source,
        )
    head = doc.get("scenario", {})
    bad = sorted(set(head) - {"name", "model", "description", "duration_s", "record_hz"})
    if bad:
        raise FormatError(
            f"[scenario]: unknown key(s) {', '.join(bad)}",
            path=source,
            line=_key_line(text, "scenario", bad[0]),
        )
    if "duration_s" not in head:
        raise FormatError("[scenario] needs duration_s", path=source)
    dur = _num(head["duration_s"], "duration_s", source, _key_line(text, "scenario", "duration_s"))
    if dur <= 0:
        raise FormatError(
            "duration_s must be positive",
            path=source,
            line=_key_line(text, "scenario", "duration_s"),
        )
    rec = head.get("record_hz")
    if rec is not None:
        rec = _num(rec, "record_hz", source, _key_line(text, "scenario", "record_hz"))
        if rec <= 0:
            raise FormatError(
                "record_hz must be positive",
                path=source,
                line=_key_line(text, "scenario", "record_hz"),
            )
    sp_lines = _header_lines(text, "setpoint")
    setpoints: list[SetPoint] = []
    for k, entry in enumerate(doc.get("setpoint", [])):
        setpoints += _parse_setpoint(entry, sp_lines[k] if k < len(sp_lines) else None, source, k)
    ck_lines = _header_lines(text, "check")
    checks = [
        _parse_check(entry, ck_lines[k] if k < len(ck_lines) else None, source, k)
        for k, entry in enumerate(doc.get("check", []))
    ]
    for sec in ("initial", "parameters"):
        for key, v in doc.get(sec, {}).items():
            if not isinstance(v, str):
                _num(v, f"[{sec}] {key}", source, _key_line(text, sec, key))
    sc = Scenario(
        plot_panels=_parse_panels(doc.get("plot", {}), text, source),
        name=str(head.get("name", name)),
        duration_s=dur,
        setpoints=tuple(setpoints),
        checks=tuple(checks),
        initial=dict(doc.get("initial", {})),
        parameters=dict(doc.get("parameters", {})),
        model=head.get("model"),
        description=str(head.get("description", "")),
        record_hz=rec,
        source=source,
    )
    _check_order(sc)
    return sc


def _parse_panels(plot: dict, text: str, source: str) -> tuple[tuple[str, ...], ...]:
    line = _key_line(text, "plot", "panels")
    bad = sorted(set(plot) - {"panels"})
    if bad:
        raise FormatError(f"[plot]: unknown key(s) {', '.join(bad)}; valid: panels", path=source)
    panels = plot.get("panels", [])
    ok = isinstance(panels, list) and all(
        isinstance(p, list) and p and all(isinstance(n, str) for n in p) for p in panels
    )
    if not ok:
        raise FormatError(
            "[plot] panels must be a list of lists of signal names", path=source, line=line
        )
    return tuple(tuple(p) for p in panels)


def _parse_setpoint(entry: dict, line: int | None, source: str, k: int) -> list[SetPoint]:
    where = f"setpoint {k + 1}"
    if "t_s" not in entry:
        raise FormatError(f"{where}: needs t_s", path=source, line=line)
    t = _num(entry["t_s"], f"{where}: t_s", source, line)
    ramp = _num(entry.get("ramp_s", 0.0), f"{where}: ramp_s", source, line)
    if t < 0 or ramp < 0:
        raise FormatError(f"{where}: t_s and ramp_s must not be negative", path=source, line=line)
    sigs = {k2: v for k2, v in entry.items() if k2 not in ("t_s", "ramp_s")}
    if not sigs:
        raise FormatError(f"{where}: sets no signal", path=source, line=line)
    out = []
    for sig, v in sigs.items():
        if not isinstance(v, str):
            v = _num(v, f"{where}: {sig}", source, line)
        elif ramp > 0:
            raise FormatError(f"{where}: {sig}: cannot ramp to {v!r}", path=source, line=line)
        out.append(SetPoint(t, sig, v, ramp, line))
    return out


def _parse_check(entry: dict, line: int | None, source: str, k: int) -> Check:
    where = f"check {k + 1}"
    valid = {
        "name",
        "signal",
        "kind",
        "window_s",
        "target",
        "tol",
        "min",
        "max",
        "level",
        "band",
        "when",
        "ref",
    }
    bad = sorted(set(entry) - valid)
    if bad:
        raise FormatError(
            f"{where}: unknown key(s) {', '.join(bad)}; valid: {', '.join(sorted(valid))}",
            path=source,
            line=line,
        )
    for key in ("signal", "kind"):
        if not isinstance(entry.get(key), str):
            raise FormatError(f"{where}: needs {key} (a string)", path=source, line=line)
    kind = entry["kind"]
    if kind not in CHECK_KINDS:
        raise FormatError(
            f"{where}: unknown kind {kind!r}; valid: {', '.join(CHECK_KINDS)}",
            path=source,
            line=line,
        )
    name = str(entry.get("name", f"{entry['signal']} {kind}"))
    where = f"check {k + 1} ({name})"
    window = None
    if "window_s" in entry:
        w = entry["window_s"]
        if not (isinstance(w, list) and len(w) == 2):
            raise FormatError(f"{where}: window_s must be [start, end]", path=source, line=line)
        window = (_num(w[0], where, source, line), _num(w[1], where, source, line))
        if window[1] < window[0]:
            raise FormatError(f"{where}: window_s end before start", path=source, line=line)
    lo, hi = -math.inf, math.inf
    if "target" in entry or "tol" in entry:
        if "target" not in entry or "tol" not in entry or "min" in entry or "max" in entry:
            raise FormatError(
                f"{where}: give target and tol together, or min / max", path=source, line=line
            )
        tgt = _num(entry["target"], where, source, line)
        tol = _num(entry["tol"], where, source, line)
        lo, hi = tgt - abs(tol), tgt + abs(tol)
    else:
        if "min" in entry:
            lo = _num(entry["min"], where, source, line)
        if "max" in entry:
            hi = _num(entry["max"], where, source, line)
    if lo == -math.inf and hi == math.inf:
        raise FormatError(f"{where}: needs target/tol or min/max", path=source, line=line)
    level = _num(entry["level"], where, source, line) if "level" in entry else None
    band = _num(entry["band"], where, source, line) if "band" in entry else None
    if kind in ("first_above", "first_below", "settle") and level is None:
        raise FormatError(f"{where}: kind {kind} needs level", path=source, line=line)
    if kind == "settle" and band is None:
        raise FormatError(f"{where}: kind settle needs band", path=source, line=line)
    when = None
    if "when" in entry:
        w = entry["when"]
        if not (isinstance(w, list) and len(w) == 3 and isinstance(w[0], str) and w[1] in _OPS):
            raise FormatError(
                f"{where}: when must be [signal, op, value], op one of {', '.join(_OPS)}",
                path=source,
                line=line,
            )
        when = (w[0], w[1], _num(w[2], where, source, line))
    return Check(
        name,
        entry["signal"],
        kind,
        window,
        lo,
        hi,
        level,
        band,
        when,
        str(entry.get("ref", "")),
        line,
        centred="target" in entry,
    )


def _check_order(sc: Scenario) -> None:
    last_t = -math.inf
    busy_until: dict[str, float] = {}
    for s in sc.setpoints:
        if s.t_s < last_t:
            raise FormatError(
                f"set-point of {s.signal} at t={s.t_s:g} s is before the previous one "
                f"(t={last_t:g} s): times must not decrease",
                path=sc.source,
                line=s.line,
            )
        last_t = s.t_s
        if s.t_s < busy_until.get(s.signal, -math.inf) - 1e-12:
            raise FormatError(
                f"set-point of {s.signal} at t={s.t_s:g} s starts before its previous ramp ends "
                f"(t={busy_until[s.signal]:g} s)",
                path=sc.source,
                line=s.line,
            )
        busy_until[s.signal] = s.t_s + s.ramp_s
        if s.t_s > sc.duration_s:
            log.warning("%s: set-point at t=%g s is after the end of the run", sc.name, s.t_s)


def loads_csv(text: str, *, name: str = "scenario", source: str = "<string>") -> Scenario:
    """Parse a CSV of set-points (``time_s,signal,value[,ramp_s]``)."""
    rows = list(csv.reader(io.StringIO(text)))
    head_at = next((k for k, r in enumerate(rows) if r and not r[0].startswith("#")), None)
    if head_at is None:
        raise FormatError("empty scenario CSV", path=source)
    header = [h.strip() for h in rows[head_at]]
    if header[:3] != ["time_s", "signal", "value"] or header[3:] not in ([], ["ramp_s"]):
        raise FormatError(
            "header must be time_s,signal,value[,ramp_s]", path=source, line=head_at + 1
        )
    sps = []
    for k in range(head_at + 1, len(rows)):
        r = [c.strip() for c in rows[k]]
        if not r or not any(r) or r[0].startswith("#"):
            continue
        line = k + 1
        if len(r) != len(header):
            raise FormatError(f"expected {len(header)} columns", path=source, line=line)
        try:
            t = float(r[0])
            ramp = float(r[3]) if len(r) > 3 and r[3] else 0.0
        except ValueError:
            raise FormatError("time_s / ramp_s must be numbers", path=source, line=line) from None
        try:
            v: float | str = float(r[2])
        except ValueError:
            v = r[2]
        if not math.isfinite(t) or t < 0 or not math.isfinite(ramp) or ramp < 0:
            raise FormatError("time_s / ramp_s must be >= 0", path=source, line=line)
        if isinstance(v, float) and not math.isfinite(v):
            raise FormatError(f"value {r[2]!r} is not finite", path=source, line=line)
        sps.append(SetPoint(t, r[1], v, ramp, line))
    end = max((s.t_s + s.ramp_s for s in sps), default=0.0) + 1.0
    sc = Scenario(name=name, duration_s=end, setpoints=tuple(sps), source=source)
    _check_order(sc)
    return sc


# ==================================================================================================
# Validation against a plant
# ==================================================================================================
def validate(sc: Scenario, plant: Any) -> None:
    """Check the scenario's names and values against ``plant``'s signals.

    Raises
    ------
    FormatError
        A set-point / initial value that is not an input of the plant or out of its range,
        a parameter that is not one, a check on an unknown signal (naming the line).
    """
    by_name = {s.name: s for s in plant.signals()}

    def need(name: str, causality: str | None, line: int | None, what: str) -> Any:
        sig = by_name.get(name)
        if sig is None or (causality and sig.causality != causality):
            valid = sorted(
                n for n, s in by_name.items() if not causality or s.causality == causality
            )
            kind = (
                f"an {causality}"
                if causality == "input"
                else (f"a {causality}" if causality else "a signal")
            )
            raise FormatError(
                f"{what}: {name!r} is not {kind} of {plant.name}; valid: {', '.join(valid)}",
                path=sc.source,
                line=line,
            )
        return sig

    def in_range(sig: Any, v: float | str, line: int | None, what: str) -> None:
        if isinstance(v, str):
            if v not in sig.values:
                raise FormatError(
                    f"{what}: {sig.name} = {v!r} is not one of "
                    f"{', '.join(sig.values) or '(numbers only)'}",
                    path=sc.source,
                    line=line,
                )
            return
        if not sig.min <= v <= sig.max:
            raise FormatError(
                f"{what}: {sig.name} = {v:g} is out of range [{sig.min:g}, {sig.max:g}] {sig.unit}",
                path=sc.source,
                line=line,
            )

    for name, v in sc.initial.items():
        in_range(need(name, "input", None, "[initial]"), v, None, "[initial]")
    for name, v in sc.parameters.items():
        in_range(need(name, "parameter", None, "[parameters]"), v, None, "[parameters]")
    for s in sc.setpoints:
        where = f"set-point at t={s.t_s:g} s"
        in_range(need(s.signal, "input", s.line, where), s.value, s.line, where)
    for panel in sc.plot_panels:
        for name in panel:
            need(name, None, None, "[plot] panels")
    for c in sc.checks:
        need(c.signal, None, c.line, f"check {c.name!r}")
        if c.when:
            need(c.when[0], None, c.line, f"check {c.name!r} (when)")


# ==================================================================================================
# Running
# ==================================================================================================
class _Schedule:
    """The set-point values over time (steps and linear ramps), per signal."""

    def __init__(self, sc: Scenario, start: Mapping[str, float | str]) -> None:
        self.segments: dict[str, list[tuple[float, float, float | str, float | str]]] = {}
        held = dict(start)
        for s in sc.setpoints:
            v0 = held.get(s.signal, s.value)
            self.segments.setdefault(s.signal, []).append((s.t_s, s.t_s + s.ramp_s, v0, s.value))
            held[s.signal] = s.value
        self.start = dict(start)

    def value(self, name: str, t: float) -> float | str | None:
        """Value of ``name`` at ``t`` (None before its first set-point and no start)."""
        v = self.start.get(name)
        for t0, t1, a, b in self.segments.get(name, ()):
            if t + 1e-12 < t0:
                break
            if t >= t1 or isinstance(b, str) or t1 <= t0:
                v = b
            else:
                v = float(a) + (float(b) - float(a)) * (t - t0) / (t1 - t0)
        return v


def run_scenario(
    sc: Scenario,
    plant: Any = None,
    *,
    model: str | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> ScenarioResult:
    """Run a scenario on a plant and evaluate its checks.

    Parameters
    ----------
    sc : Scenario
        The scenario (:func:`load_file`, :func:`loads`).
    plant : PlantModel, optional
        The plant to drive; default ``get_plant(model or sc.model)``. It is reset first, with
        the scenario's parameters and every other parameter at its ``start`` value.
    model : str, optional
        Registry name, overriding the scenario's ``model``.
    progress : callable, optional
        Called as ``progress(t_s, duration_s)`` about once per simulated second.

    Returns
    -------
    ScenarioResult
        The trace (``time_s``, every output, the inputs the scenario sets) at the record rate
        and the check results.
    """
    if plant is None:
        from plant.family import get_plant

        name = model or sc.model
        if not name:
            raise ConfigError(f"scenario {sc.name!r} names no model; give one", key="model")
        plant = get_plant(name)
    validate(sc, plant)
    t_wall = time.perf_counter()
    # every parameter to its start value unless the scenario sets it: a run does not depend
    # on how the plant was last reset
    defaults = {s.name: s.start for s in plant.parameters() if s.start is not None}
    plant.reset(**{**defaults, **dict(sc.parameters)})
    ctl_dt = 1.0 / plant.control_rate_hz
    rec_hz = sc.record_hz or plant.control_rate_hz
    every = max(1, round(plant.control_rate_hz / rec_hz))
    n_ticks = round(sc.duration_s / ctl_dt)
    start = {**plant.get(sc.signals_set()), **sc.initial}
    sched = _Schedule(sc, start)
    names = sc.signals_set()
    clamped: set[str] = set()
    current: dict[str, float | str] = {}
    out_names = [s.name for s in plant.outputs()]
    rows: list[list[float]] = []
    times: list[float] = []

    def record() -> None:
        vals = plant.get()
        rows.append(
            [vals[n] for n in out_names] + [float(_as_num(plant, n, current[n])) for n in names]
        )
        times.append(plant.time_s)

    next_progress = 1.0
    for k in range(n_ticks + 1):
        t = k * ctl_dt
        change = {}
        for n in names:
            v = sched.value(n, t)
            if v is not None and current.get(n) != v:
                change[n] = v
        if change:
            rep = plant.set(change)
            clamped.update(rep.clamped)
            current.update(change)
        if k % every == 0:
            record()
        if k == n_ticks:
            break
        plant.step(ctl_dt)
        if progress is not None and t >= next_progress:
            progress(t, sc.duration_s)
            next_progress += 1.0
    trace = pd.DataFrame(rows, columns=out_names + [f"{n}" for n in names])
    trace.insert(0, "time_s", np.round(np.asarray(times), 9))
    trace = trace.loc[:, ~trace.columns.duplicated()]
    results = evaluate(trace, sc.checks)
    wall = time.perf_counter() - t_wall
    if clamped:
        log.warning(
            "scenario %s: inputs clamped to their range: %s", sc.name, ", ".join(sorted(clamped))
        )
    return ScenarioResult(sc, plant.name, trace, results, wall, sorted(clamped))


def _as_num(plant: Any, name: str, v: float | str) -> float:
    if isinstance(v, str):
        return float(plant.signal(name).values.index(v))
    return float(v)


# ==================================================================================================
# Checks
# ==================================================================================================
def evaluate(trace: pd.DataFrame, checks: Sequence[Check]) -> list[CheckResult]:
    """Evaluate ``checks`` on a trace with a ``time_s`` column."""
    return [_evaluate(trace, c) for c in checks]


def _evaluate(trace: pd.DataFrame, c: Check) -> CheckResult:
    t = trace["time_s"].to_numpy(dtype=float)
    if c.signal not in trace:
        return CheckResult(c, math.nan, False, detail=f"signal {c.signal} not in the trace")
    v = trace[c.signal].to_numpy(dtype=float)
    sel = np.ones(t.shape, dtype=bool)
    if c.window_s:
        sel &= (t >= c.window_s[0] - 1e-9) & (t < c.window_s[1] - 1e-9)
    if c.when:
        name, op, ref = c.when
        sel &= _OPS[op](trace[name].to_numpy(dtype=float), ref)
    tt, vv = t[sel], v[sel]
    if vv.size == 0:
        if c.when:  # a condition that never holds: nothing to violate
            return CheckResult(c, math.nan, True, detail="condition never holds")
        return CheckResult(c, math.nan, False, detail="no samples in the window")
    value, at, detail = _measure(c, tt, vv)
    if c.kind == "all":
        ok = bool(np.all((vv >= c.low) & (vv <= c.high)))
        detail = f"samples {vv.min():.4g} .. {vv.max():.4g}"
    else:
        ok = bool(math.isfinite(value) and c.low <= value <= c.high)
    return CheckResult(c, float(value), ok, at, detail)


def _measure(c: Check, t: np.ndarray, v: np.ndarray) -> tuple[float, float | None, str]:
    k = c.kind
    if k == "mean":
        return float(v.mean()), None, f"{v.size} samples"
    if k == "all":
        lo, hi = c.low, c.high
        out = np.maximum(lo - v, v - hi)
        i = int(np.argmax(out))
        return float(v[i]), float(t[i]), ""
    if k == "max":
        i = int(np.argmax(v))
        return float(v[i]), float(t[i]), ""
    if k == "min":
        i = int(np.argmin(v))
        return float(v[i]), float(t[i]), ""
    if k == "at":
        return float(v[0]), float(t[0]), ""
    if k in ("first_above", "first_below"):
        hit = v > c.level if k == "first_above" else v < c.level
        if not hit.any():
            return math.nan, None, f"never {'above' if k == 'first_above' else 'below'} {c.level:g}"
        i = int(np.argmax(hit))
        return float(t[i]), float(t[i]), f"{v[i]:.4g} at {t[i]:.3f} s"
    if k == "settle":
        out = np.abs(v - c.level) > c.band
        if not out.any():
            return float(t[0]), float(t[0]), "inside from the start of the window"
        last = int(np.nonzero(out)[0][-1])
        if last == v.size - 1:
            return math.nan, None, f"not within {c.level:g} +/- {c.band:g} at the end"
        return float(t[last + 1]), float(t[last + 1]), ""
    dv = np.diff(v)
    if dv.size == 0:
        return 0.0, None, "one sample"
    if k == "step_max":
        i = int(np.argmax(np.abs(dv)))
        return float(abs(dv[i])), float(t[i + 1]), ""
    i = int(np.argmax(dv))  # rise_max
    return float(max(dv[i], 0.0)), float(t[i + 1]), ""


def format_checks(results: Sequence[CheckResult]) -> list[str]:
    """One line per check: name, measured value (and time), expectation, PASS / FAIL."""
    lines = []
    w = max((len(r.check.name) for r in results), default=10)
    for r in results:
        c = r.check
        val = "n/a" if math.isnan(r.value) else _fmt(r.value)
        at = f" at {r.time_s:.2f} s" if r.time_s is not None and c.kind not in _TIME_KINDS else ""
        unit = " s" if c.kind in _TIME_KINDS else ""
        win = f" [{c.window_s[0]:g}, {c.window_s[1]:g}) s" if c.window_s else ""
        status = "PASS" if r.passed else "FAIL"
        extra = f"  ({r.detail})" if r.detail and (not r.passed or c.kind == "all") else ""
        lines.append(
            f"  {status}  {c.name:<{w}}  {c.kind} {c.signal}{win}: {val}{unit}{at}, "
            f"expected {c.expectation()}{unit}{extra}"
        )
    return lines


_TIME_KINDS = ("first_above", "first_below", "settle")
