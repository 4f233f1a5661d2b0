"""Calibration data: the labels an ECU is calibrated with.

A :class:`CalibrationData` is an ordered collection of :class:`Label` objects (scalars, texts,
booleans, value blocks, curves, maps and shared axes), plus the functions the labels belong to
and the provenance of the data (tool version, campaign, model hash). It is the model every
calibration file format in :mod:`plant.ecu.formats` reads and writes, losslessly.

Conventions
-----------
* Values are physical values; units are strings carried alongside (``unit`` of the label for
  its values, ``Axis.unit`` for breakpoints).
* A curve's value has ``len(x)`` entries; a map's value has shape ``(len(y), len(x))``: one row
  per y breakpoint, as DCM (``ST/Y`` then ``WERT`` row) and CDFX (one ``VG`` per y) store it.
* An axis with a ``name`` is a *shared* axis (DCM ``GRUPPEN*`` / ``STUETZSTELLENVERTEILUNG``,
  CDFX ``COM_AXIS``). If the same :class:`CalibrationData` also holds an ``axis`` label of that
  name, breakpoints and unit must agree (checked on :meth:`CalibrationData.add`).
* ``fixed`` marks a curve or map with fixed axes (DCM ``FESTKENNLINIE`` / ``FESTKENNFELD``,
  CDFX ``FIX_AXIS``); a label's axes are either fixed or shared, not both.
* Numbers must be finite; numeric axes strictly monotonic: increasing, or decreasing (ASAP2
  ``MONOTONY STRICT_DECREASE``; :attr:`Axis.monotony` says which, and the plant's ECU refuses
  a decreasing axis where it needs an increasing one). An axis may also be a *text* axis
  (DCM ``ST_TX/X``, CDFX ``VT`` breakpoints of a verbal conversion table): distinct strings.
* Values of a value block, curve or map are either all numbers or all texts (DCM ``TEXT``
  rows, CDFX ``VT``: the verbal values of an enumeration); a ``value`` label may hold one
  text (DCM ``FESTWERT`` with ``TEXT``). A ``text`` label is an ASCII string characteristic
  (DCM ``TEXTSTRING``, CDFX ``ASCII``).
* ``function`` may name several functions separated by single blanks (a label referenced by
  more than one ``FUNKTION``); :attr:`Label.functions` gives them as a tuple.
* Violations raise :class:`~plant.errors.ConfigError` naming the label.
"""

from __future__ import annotations

import difflib
import logging
import math
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np

from plant.errors import ConfigError, UnknownNameError

log = logging.getLogger(__name__)

__all__ = [
    "KINDS",
    "Axis",
    "CalibrationData",
    "Label",
    "LabelNotFoundError",
    "check_name",
    "variant_pairs",
    "variant_text",
]

Kind = Literal["value", "text", "boolean", "value_block", "curve", "map", "axis"]

#: Every label kind, in a stable order.
KINDS: tuple[str, ...] = get_args(Kind)

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\[\]]*$")
#: a criterion pair: a bare value (printable, no quote, not ending in a comma, which is the
#: DCM list separator) or a quoted one (no quote, backslash or line break inside)
_CRIT = r'[A-Za-z_][A-Za-z0-9_.\[\]]*=(?:[!#-~]*[!#-+\--~]|"[^"\\\n\r]*")'
_VARIANT_RE = re.compile(rf"^{_CRIT}(?: {_CRIT})*$")
_PAIR_RE = re.compile(r'([A-Za-z_][A-Za-z0-9_.\[\]]*)=(?:"([^"]*)"|([!#-~]+))')


def check_name(name: object, what: str = "label name") -> str:
    """Return ``name`` if it is a valid A2L-style identifier, else raise ConfigError.

    Parameters
    ----------
    name : object
        The candidate name.
    what : str
        What the name is, for the message (``"label name"``, ``"function name"``...).

    Returns
    -------
    str
        The name.
    """
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ConfigError(
            f"invalid {what} {name!r}: must start with a letter or '_' and contain only "
            "letters, digits, '_', '.', '[' and ']'",
            key=str(name),
        )
    return name


def _check_text(value: object, what: str, label: str, *, single_line: bool = False) -> str:
    if not isinstance(value, str):
        raise ConfigError(
            f"label {label!r}: {what} must be a string, got {type(value).__name__}", key=label
        )
    if single_line and ("\n" in value or "\r" in value):
        raise ConfigError(f"label {label!r}: {what} must be one line", key=label)
    return value


def _is_text_array(values: Any) -> bool:
    """True for a non-empty (nested) sequence or array whose every leaf is a str."""
    if isinstance(values, np.ndarray):
        return values.dtype.kind == "U" and values.size > 0
    if isinstance(values, str | bytes) or not isinstance(values, Sequence) or not values:
        return False
    return all(_is_text_array(v) if not isinstance(v, str) else True for v in values)


def _text_array(values: Any, what: str, label: str | None) -> np.ndarray:
    where = f"label {label!r}: " if label else ""
    arr = np.array(values, dtype=str)
    if arr.dtype.kind != "U" or arr.dtype == object:
        raise ConfigError(f"{where}{what} must be all texts or all numbers", key=label)
    for t in arr.ravel().tolist():
        if "\n" in t or "\r" in t:
            raise ConfigError(f"{where}{what}: a text value must be one line ({t!r})", key=label)
    return arr


def _float_array(values: Any, what: str, label: str | None, *, texts: bool = False) -> np.ndarray:
    where = f"label {label!r}: " if label else ""
    if texts and _is_text_array(values):
        return _text_array(values, what, label)
    if isinstance(values, str | bytes):
        raise ConfigError(f"{where}{what} must be numbers, got a string", key=label)
    try:
        arr = np.array(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}{what} must be numbers ({exc})", key=label) from None
    if arr.size and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise ConfigError(f"{where}{what} has a non-finite value at index {bad}", key=label)
    return arr


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr = np.ascontiguousarray(arr, dtype=None if arr.dtype.kind == "U" else float)
    if arr.flags.writeable:
        arr = arr.copy()
        arr.flags.writeable = False
    return arr


def monotony(arr: np.ndarray) -> str:
    """``"increasing"``, ``"decreasing"`` (strictly), ``"text"`` or ``"none"`` for a 1-D axis."""
    if arr.dtype.kind == "U":
        return "text"
    d = np.diff(arr)
    if np.all(d > 0):
        return "increasing"
    if arr.size > 1 and np.all(d < 0):
        return "decreasing"
    return "none"


def _check_increasing(
    arr: np.ndarray, what: str, label: str | None, *, monotonic: bool = False
) -> None:
    where = f"label {label!r}: " if label else ""
    if arr.ndim != 1:
        raise ConfigError(f"{where}{what} must be 1-D, got shape {arr.shape}", key=label)
    if arr.size == 0:
        raise ConfigError(f"{where}{what} is empty", key=label)
    if arr.dtype.kind == "U":
        if len(set(arr.tolist())) != arr.size:
            raise ConfigError(f"{where}{what}: text breakpoints must be distinct", key=label)
        return
    if monotonic and monotony(arr) == "decreasing":
        return
    d = np.diff(arr)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0))
        raise ConfigError(
            f"{where}{what} is not strictly increasing: {float(arr[i])!r} then "
            f"{float(arr[i + 1])!r} at "
            f"index {i + 1}" + (" (nor strictly decreasing)" if monotonic else ""),
            key=label,
        )


@dataclass(frozen=True, eq=False)
class Axis:
    """Breakpoints of a curve or map axis.

    Parameters
    ----------
    values : array_like
        1-D, finite, strictly increasing or strictly decreasing breakpoints (stored as a
        read-only float array); or distinct one-line strings (a text axis, read-only str
        array).
    unit : str
        Unit of the breakpoints.
    name : str or None
        Name of the shared axis this axis is (``COM_AXIS`` / ``STUETZSTELLENVERTEILUNG``), or
        None for an axis private to its label.

    Raises
    ------
    ConfigError
        Empty, non-finite, not 1-D or not strictly monotonic breakpoints, or a bad name.
    """

    values: np.ndarray
    unit: str = ""
    name: str | None = None

    def __post_init__(self) -> None:
        label = self.name
        arr = _float_array(self.values, "axis breakpoints", label, texts=True)
        _check_increasing(arr, "axis breakpoints", label, monotonic=True)
        object.__setattr__(self, "values", _readonly(arr))
        _check_text(self.unit, "axis unit", label or "?", single_line=True)
        if self.name is not None:
            check_name(self.name, "axis name")

    def __len__(self) -> int:
        return int(self.values.size)

    @property
    def monotony(self) -> str:
        """``"increasing"``, ``"decreasing"`` (ASAP2 ``STRICT_DECREASE``) or ``"text"``."""
        return monotony(self.values)

    @property
    def is_text(self) -> bool:
        """True for a text axis (``ST_TX``)."""
        return self.values.dtype.kind == "U"

    def equals(self, other: object) -> bool:
        """Exact comparison: breakpoints (bit for bit), unit and name."""
        return (
            isinstance(other, Axis)
            and self.unit == other.unit
            and self.name == other.name
            and self.values.shape == other.values.shape
            and self.values.dtype.kind == other.values.dtype.kind
            and bool(np.array_equal(self.values, other.values))
        )

    def __eq__(self, other: object) -> bool:
        return self.equals(other)

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        name = f", name={self.name!r}" if self.name else ""
        return f"Axis({self.values.tolist()!r}, unit={self.unit!r}{name})"


@dataclass(eq=False)
class Label:
    """One calibration label (an A2L characteristic).

    Parameters
    ----------
    name : str
        The A2L characteristic name.
    kind : {"value", "text", "boolean", "value_block", "curve", "map", "axis"}
        What the label is.
    value : float, str, bool or ndarray
        ``float`` for a value, ``str`` for a text, ``bool`` for a boolean, an array of any
        dimension for a value block (2-D: shape ``(ny, nx)``; DCM and CSV carry 1-D and 2-D),
        1-D array of ``len(x)`` for a curve, 2-D array of shape ``(len(y), len(x))`` for a
        map, 1-D strictly monotonic array for an axis.
    x, y : Axis or None
        Axes of a curve (x) or a map (x and y); None for other kinds.
    unit : str
        Unit of the values.
    long_name, function, display_name : str
        Description, owning function (an identifier) and display name.
    fixed : bool
        Fixed-axis curve or map (``FESTKENNLINIE`` / ``FESTKENNFELD``).
    variant : str
        Variant-coding criteria, ``"Crit=Value Crit2=Value2"`` (DCM ``VAR``, CDFX
        ``SW-VCD-CRITERION-VALUES``): single-blank separated pairs of an identifier and a value
        of printable ASCII without blanks or quotes; or empty.

    Raises
    ------
    ConfigError
        When the value does not fit the kind and axes (shape, type, non-finite numbers).
    """

    name: str
    kind: Kind
    value: float | str | bool | np.ndarray
    x: Axis | None = None
    y: Axis | None = None
    unit: str = ""
    long_name: str = ""
    function: str = ""
    display_name: str = ""
    fixed: bool = False
    variant: str = ""

    def __post_init__(self) -> None:
        n = check_name(self.name)
        if self.kind not in KINDS:
            raise ConfigError(
                f"label {n!r}: unknown kind {self.kind!r}; valid: {', '.join(KINDS)}", key=n
            )
        for attr in ("unit", "long_name", "display_name"):
            _check_text(getattr(self, attr), attr, n, single_line=attr == "unit")
        _check_text(self.variant, "variant", n, single_line=True)
        if self.variant and not _VARIANT_RE.match(self.variant):
            raise ConfigError(
                f"label {n!r}: variant {self.variant!r} must be 'Crit=Value' "
                "pairs separated by single blanks (a value that ends in a comma or holds a "
                'blank is quoted, Crit="a b,"; a quoted value holds no quote or backslash)',
                key=n,
            )
        if self.variant:
            self.variant = variant_text(variant_pairs(self.variant))  # one spelling
        if self.function:
            _check_text(self.function, "function", n, single_line=True)
            for f in self.function.split(" "):
                check_name(f, f"function name of label {n!r}")
            if len(set(self.functions)) != len(self.functions):
                raise ConfigError(f"label {n!r}: function {self.function!r} repeats a name", key=n)
        if not isinstance(self.fixed, bool | np.bool_):
            raise ConfigError(f"label {n!r}: fixed must be a bool", key=n)
        self.fixed = bool(self.fixed)
        for ax in ("x", "y"):
            a = getattr(self, ax)
            if a is not None and not isinstance(a, Axis):
                raise ConfigError(
                    f"label {n!r}: {ax} must be an Axis, got {type(a).__name__}", key=n
                )
        needs_x = self.kind in ("curve", "map")
        needs_y = self.kind == "map"
        if needs_x and self.x is None:
            raise ConfigError(f"label {n!r}: a {self.kind} needs an x axis", key=n)
        if needs_y and self.y is None:
            raise ConfigError(f"label {n!r}: a map needs a y axis", key=n)
        if not needs_x and self.x is not None:
            raise ConfigError(f"label {n!r}: a {self.kind} has no x axis", key=n)
        if not needs_y and self.y is not None:
            raise ConfigError(f"label {n!r}: a {self.kind} has no y axis", key=n)
        if self.fixed and self.kind not in ("curve", "map"):
            raise ConfigError(
                f"label {n!r}: only a curve or a map can have fixed axes (kind {self.kind!r})",
                key=n,
            )
        if self.fixed and any(a is not None and a.name for a in (self.x, self.y)):
            raise ConfigError(f"label {n!r}: axes are either fixed or shared, not both", key=n)
        self.value = self._checked_value()

    @property
    def functions(self) -> tuple[str, ...]:
        """The functions this label belongs to (``function`` split at blanks)."""
        return tuple(self.function.split(" ")) if self.function else ()

    @property
    def is_text(self) -> bool:
        """True if the value is text: a ``text`` label, a verbal ``value``, text rows."""
        v = self.value
        return isinstance(v, str) or (isinstance(v, np.ndarray) and v.dtype.kind == "U")

    def _checked_value(self) -> float | str | bool | np.ndarray:
        n, k, v = self.name, self.kind, self.value
        if k == "value" and isinstance(v, str):
            return _check_text(v, "verbal value", n, single_line=True)
        if k == "value":
            if isinstance(v, bool | np.bool_) or not isinstance(v, int | float | np.number):
                raise ConfigError(
                    f"label {n!r}: a value must be a number, got {type(v).__name__}", key=n
                )
            f = float(v)
            if not math.isfinite(f):
                raise ConfigError(f"label {n!r}: value is not finite ({f!r})", key=n)
            return f
        if k == "text":
            return _check_text(v, "text value", n)
        if k == "boolean":
            if not isinstance(v, bool | np.bool_):
                raise ConfigError(f"label {n!r}: a boolean must be True or False, got {v!r}", key=n)
            return bool(v)
        arr = _float_array(v, "values", n, texts=k != "axis")
        if k == "value_block":
            if arr.ndim < 1 or arr.size == 0:
                raise ConfigError(
                    f"label {n!r}: a value block must be a non-empty array of 1 or more "
                    f"dimensions, got shape {arr.shape}",
                    key=n,
                )
        elif k == "axis":
            _check_increasing(arr, "axis breakpoints", n, monotonic=True)
        elif k == "curve":
            nx = len(self.x) if self.x is not None else 0
            if arr.shape != (nx,):
                raise ConfigError(
                    f"label {n!r}: a curve with {len(self.x)} x breakpoints "
                    f"needs {len(self.x)} values, got shape {arr.shape}",
                    key=n,
                )
        else:  # map
            nx = len(self.x) if self.x is not None else 0
            ny = len(self.y) if self.y is not None else 0
            want = (ny, nx)
            if arr.shape != want:
                raise ConfigError(
                    f"label {n!r}: a map with {nx} x and {ny} y breakpoints "
                    f"needs values of shape {want} (rows per y), got {arr.shape}",
                    key=n,
                )
        return _readonly(arr)

    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of the value (``()`` for scalars and texts)."""
        return np.shape(self.value) if isinstance(self.value, np.ndarray) else ()

    def equals(self, other: object) -> bool:
        """Exact comparison of every field (values bit for bit, axes, units, texts)."""
        if not isinstance(other, Label):
            return False
        for f in (
            "name",
            "kind",
            "unit",
            "long_name",
            "function",
            "display_name",
            "fixed",
            "variant",
        ):
            if getattr(self, f) != getattr(other, f):
                return False
        for ax in ("x", "y"):
            a, b = getattr(self, ax), getattr(other, ax)
            if (a is None) != (b is None) or (a is not None and not a.equals(b)):
                return False
        if isinstance(self.value, np.ndarray):
            return (
                isinstance(other.value, np.ndarray)
                and self.value.shape == other.value.shape
                and bool(np.array_equal(self.value, other.value))
            )
        return type(self.value) is type(other.value) and self.value == other.value

    def __eq__(self, other: object) -> bool:
        return self.equals(other)

    __hash__ = None  # type: ignore[assignment]

    def differences(self, other: Label) -> list[str]:
        """Describe every field in which ``other`` differs from this label."""
        return _label_diff(self, other)


def _value_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.shape == b.shape
            and bool(np.array_equal(a, b))
        )
    return type(a) is type(b) and a == b


def variant_pairs(variant: str) -> list[tuple[str, str]]:
    """Split a label's variant ``'A=x B="y z"'`` into ``[("A", "x"), ("B", "y z")]``."""
    return [
        (m.group(1), m.group(3) if m.group(3) is not None else m.group(2))
        for m in _PAIR_RE.finditer(variant)
    ]


def variant_text(pairs: Iterable[tuple[str, str]]) -> str:
    """Join criteria pairs into a label's variant string (quoting a value that needs it)."""
    out = []
    for crit, val in pairs:
        bare = val and not val.endswith(",") and all("!" <= c <= "~" and c != '"' for c in val)
        out.append(f"{crit}={val}" if bare else f'{crit}="{val}"')
    return " ".join(out)


class LabelNotFoundError(UnknownNameError):
    """A label name that is not in the calibration data; names the close matches."""

    def __init__(self, name: str, close: Sequence[str]) -> None:
        super().__init__("label", name, close)
        hint = f"; close matches: {', '.join(close)}" if close else ""
        self.args = (f"no label {name!r} in the calibration data{hint}",)


class CalibrationData:
    """An ordered set of calibration labels with functions and provenance.

    Parameters
    ----------
    labels : iterable of Label, optional
        Labels, added in order (see :meth:`add`).
    functions : mapping, optional
        Function name -> ``(version, description)``.
    provenance : mapping, optional
        Free key -> value strings (``tool``, ``campaign``, ``campaign_hash``, ``model_hash``...).

    Examples
    --------
    >>> cal = CalibrationData(provenance={"campaign": "demo"})
    >>> cal.add(CalibrationData.map_label("SOI_Main_KF", [1000, 2000], [50, 150],
    ...                                   [[2.0, 3.5], [1.0, 2.5]], unit="degCA",
    ...                                   x_unit="rpm", y_unit="Nm"))
    >>> cal["SOI_Main_KF"].value.shape
    (2, 2)
    """

    def __init__(
        self,
        labels: Iterable[Label] = (),
        *,
        functions: Mapping[str, tuple[str, str]] | None = None,
        provenance: Mapping[str, str] | None = None,
    ) -> None:
        self._labels: dict[str, Label] = {}
        self._axis_users: dict[str, list[str]] = {}
        self.functions: dict[str, tuple[str, str]] = {}
        self.provenance: dict[str, str] = {}
        #: DCM ``MODULKOPF`` lines, in order: ``(key, text)`` (the key may be empty).
        self.module_header: list[tuple[str, str]] = []
        #: DCM ``VARIANTENKODIERUNG``: criterion name -> the values it can take.
        self.variant_criteria: dict[str, tuple[str, ...]] = {}
        #: Labels a reader skipped on request (``skip_unsupported``): name, line, reason.
        #: Not part of the data (not compared, not written).
        self.skipped: list[Any] = []
        for name, spec in (functions or {}).items():
            self.add_function(name, *spec)
        for key, val in (provenance or {}).items():
            self.set_provenance(key, val)
        for label in labels:
            self.add(label)

    # -- building ---------------------------------------------------------------------------
    def add(self, label: Label) -> None:
        """Append a label.

        Raises
        ------
        ConfigError
            A label of that name exists already, or a shared axis disagrees with the ``axis``
            label of the same name or with another label's use of it (breakpoints or unit).
        """
        if not isinstance(label, Label):
            raise ConfigError(f"not a Label: {type(label).__name__}")
        if label.name in self._labels:
            raise ConfigError(f"duplicate label {label.name!r}", key=label.name)
        if label.kind == "axis":
            for user in self._axis_users.get(label.name, ()):
                other = self._labels[user]
                for ax in (other.x, other.y):
                    if ax is not None and ax.name == label.name:
                        self._check_shared(other.name, ax, label)
        else:
            if label.name in self._axis_users:
                raise ConfigError(
                    f"label {label.name!r} is a {label.kind}, but label "
                    f"{self._axis_users[label.name][0]!r} uses it as its shared axis",
                    key=label.name,
                )
            for ax in (label.x, label.y):
                if ax is None or not ax.name:
                    continue
                if ax.name in self._labels:
                    self._check_shared(label.name, ax, self._labels[ax.name])
                users = self._axis_users.get(ax.name)
                if users:
                    first = self._labels[users[0]]
                    other = first.x if first.x is not None and first.x.name == ax.name else first.y
                    if other is not None and not other.equals(ax):
                        raise ConfigError(
                            f"label {label.name!r}: shared axis {ax.name!r} differs from the "
                            f"one label {first.name!r} uses (breakpoints or unit)",
                            key=label.name,
                        )
        self._labels[label.name] = label
        for ax in (label.x, label.y):
            if ax is not None and ax.name:
                self._axis_users.setdefault(ax.name, []).append(label.name)

    @staticmethod
    def _check_shared(user: str, ax: Axis, axis_label: Label) -> None:
        if axis_label.kind != "axis":
            raise ConfigError(
                f"label {user!r} uses shared axis {ax.name!r}, but that label is "
                f"a {axis_label.kind}, not an axis",
                key=user,
            )
        vals = np.asarray(axis_label.value)
        if not (ax.values.shape == vals.shape and np.array_equal(ax.values, vals)):
            raise ConfigError(
                f"label {user!r}: breakpoints of shared axis {ax.name!r} differ "
                "from the axis label of that name",
                key=user,
            )
        if ax.unit != axis_label.unit:
            raise ConfigError(
                f"label {user!r}: unit {ax.unit!r} of shared axis {ax.name!r} "
                f"differs from the axis label's {axis_label.unit!r}",
                key=user,
            )

    def add_function(self, name: str, version: str = "", description: str = "") -> None:
        """Declare a function (DCM ``FKT``): name, version string and description."""
        check_name(name, "function name")
        for what, text in (("version", version), ("description", description)):
            if not isinstance(text, str) or "\n" in text or "\r" in text:
                raise ConfigError(f"function {name!r}: {what} must be a one-line string", key=name)
        self.functions[name] = (version, description)

    def add_module_header(self, key: str, text: str) -> None:
        """Append a module header line (DCM ``MODULKOPF key "text"``); ``key`` may be empty."""
        if key:
            check_name(key, "module header key")
        if not isinstance(text, str) or "\n" in text or "\r" in text:
            raise ConfigError(f"module header {key!r}: text must be a one-line string", key=key)
        self.module_header.append((key, text))

    def add_variant_criterion(self, name: str, values: Sequence[str]) -> None:
        """Declare a variant-coding criterion and its values (DCM ``KRITERIUM``)."""
        check_name(name, "variant criterion name")
        vals = tuple(values)
        for v in vals:
            if not isinstance(v, str) or not v or any(c.isspace() or c == '"' for c in v):
                raise ConfigError(
                    f"variant criterion {name!r}: value {v!r} must be text without blanks "
                    "or quotes",
                    key=name,
                )
        if name in self.variant_criteria:
            raise ConfigError(f"variant criterion {name!r} declared twice", key=name)
        self.variant_criteria[name] = vals

    def set_provenance(self, key: str, value: str) -> None:
        """Record one provenance entry (both strings; the key an identifier)."""
        check_name(key, "provenance key")
        if not isinstance(value, str):
            raise ConfigError(
                f"provenance {key!r}: value must be a string, got {type(value).__name__}", key=key
            )
        self.provenance[key] = value

    # -- access -----------------------------------------------------------------------------
    def __getitem__(self, name: str) -> Label:
        try:
            return self._labels[name]
        except KeyError:
            close = difflib.get_close_matches(str(name), list(self._labels), n=3)
            raise LabelNotFoundError(str(name), close) from None

    def get(self, name: str, default: Label | None = None) -> Label | None:
        """The label ``name``, or ``default``."""
        return self._labels.get(name, default)

    def __contains__(self, name: object) -> bool:
        return name in self._labels

    def __iter__(self) -> Iterator[Label]:
        return iter(list(self._labels.values()))

    def __len__(self) -> int:
        return len(self._labels)

    def names(self) -> list[str]:
        """Label names in order."""
        return list(self._labels)

    def _kind(self, name: str, kind: str) -> Label:
        label = self[name]
        if label.kind != kind:
            raise ConfigError(f"label {name!r} is a {label.kind}, not a {kind}", key=name)
        return label

    def map(self, name: str) -> Label:
        """The map label ``name`` (ConfigError if it is another kind)."""
        return self._kind(name, "map")

    def curve(self, name: str) -> Label:
        """The curve label ``name`` (ConfigError if it is another kind)."""
        return self._kind(name, "curve")

    def value(self, name: str) -> float:
        """The scalar value of label ``name`` (ConfigError if it is another kind)."""
        return float(self._kind(name, "value").value)

    def kinds(self) -> dict[str, int]:
        """Number of labels of each kind present."""
        out: dict[str, int] = {}
        for label in self._labels.values():
            out[label.kind] = out.get(label.kind, 0) + 1
        return out

    # -- comparison -------------------------------------------------------------------------
    def equals(self, other: object) -> bool:
        """Exact comparison: label order and every field, functions and provenance."""
        if not isinstance(other, CalibrationData):
            return False
        if (
            self.functions != other.functions
            or self.provenance != other.provenance
            or self.module_header != other.module_header
            or self.variant_criteria != other.variant_criteria
            or list(self._labels) != list(other._labels)
        ):
            return False
        return all(a.equals(other._labels[n]) for n, a in self._labels.items())

    def __eq__(self, other: object) -> bool:
        return self.equals(other)

    __hash__ = None  # type: ignore[assignment]

    def differences(self, other: CalibrationData) -> list[str]:
        """Every difference from ``other`` (for messages and tests)."""
        out: list[str] = []
        if self.functions != other.functions:
            out.append(f"functions: {self.functions!r} != {other.functions!r}")
        if self.provenance != other.provenance:
            out.append(f"provenance: {self.provenance!r} != {other.provenance!r}")
        if self.module_header != other.module_header:
            out.append(f"module header: {self.module_header!r} != {other.module_header!r}")
        if self.variant_criteria != other.variant_criteria:
            out.append(f"variant criteria: {self.variant_criteria!r} != {other.variant_criteria!r}")
        mine, theirs = list(self._labels), list(other._labels)
        if set(mine) != set(theirs):
            out.append(
                f"labels only here: {sorted(set(mine) - set(theirs))[:10]}; only there: "
                f"{sorted(set(theirs) - set(mine))[:10]}"
            )
        elif mine != theirs:
            out.append("label order differs")
        for n in mine:
            if n in other._labels:
                a, b = self._labels[n], other._labels[n]
                if not a.equals(b):
                    out.extend(_label_diff(a, b))
        return out

    def __repr__(self) -> str:
        kinds = ", ".join(f"{k}={v}" for k, v in self.kinds().items())
        return f"<CalibrationData {len(self)} labels ({kinds})>"

    # -- convenience constructors -----------------------------------------------------------
    @staticmethod
    def value_label(name: str, value: float, unit: str = "", **attrs: Any) -> Label:
        """A scalar value label (DCM ``FESTWERT`` ``WERT``, CDFX ``VALUE``)."""
        return Label(name, "value", value, unit=unit, **attrs)

    @staticmethod
    def text_label(name: str, text: str, **attrs: Any) -> Label:
        """A text label (DCM ``FESTWERT`` ``TEXT``, CDFX ``ASCII``)."""
        return Label(name, "text", text, **attrs)

    @staticmethod
    def boolean_label(name: str, value: bool, **attrs: Any) -> Label:
        """A boolean label (CDFX ``BOOLEAN``; DCM cannot carry it)."""
        return Label(name, "boolean", value, **attrs)

    @staticmethod
    def block_label(name: str, values: Any, unit: str = "", **attrs: Any) -> Label:
        """A value block (DCM ``FESTWERTEBLOCK``, CDFX ``VAL_BLK``), 1-D or 2-D ``(ny, nx)``."""
        return Label(name, "value_block", values, unit=unit, **attrs)

    @staticmethod
    def axis_label(name: str, values: Any, unit: str = "", **attrs: Any) -> Label:
        """A shared axis (DCM ``STUETZSTELLENVERTEILUNG``, CDFX ``COM_AXIS``)."""
        return Label(name, "axis", values, unit=unit, **attrs)

    @staticmethod
    def curve_label(
        name: str,
        x: Any,
        values: Any,
        *,
        unit: str = "",
        x_unit: str = "",
        x_name: str | None = None,
        **attrs: Any,
    ) -> Label:
        """A curve: ``values[i]`` at ``x[i]``; ``x`` may be an :class:`Axis`."""
        xa = x if isinstance(x, Axis) else Axis(x, x_unit, x_name)
        return Label(name, "curve", values, x=xa, unit=unit, **attrs)

    @staticmethod
    def map_label(
        name: str,
        x: Any,
        y: Any,
        values: Any,
        *,
        unit: str = "",
        x_unit: str = "",
        y_unit: str = "",
        x_name: str | None = None,
        y_name: str | None = None,
        **attrs: Any,
    ) -> Label:
        """A map: ``values[j, i]`` at ``(x[i], y[j])``; ``x``/``y`` may be :class:`Axis`."""
        xa = x if isinstance(x, Axis) else Axis(x, x_unit, x_name)
        ya = y if isinstance(y, Axis) else Axis(y, y_unit, y_name)
        return Label(name, "map", values, x=xa, y=ya, unit=unit, **attrs)


def _label_diff(a: Label, b: Label) -> list[str]:
    out: list[str] = []
    for f in ("kind", "unit", "long_name", "function", "display_name", "fixed", "variant"):
        if getattr(a, f) != getattr(b, f):
            out.append(f"{a.name}.{f}: {getattr(a, f)!r} != {getattr(b, f)!r}")
    for ax in ("x", "y"):
        p, q = getattr(a, ax), getattr(b, ax)
        if (p is None) != (q is None) or (p is not None and not p.equals(q)):
            out.append(f"{a.name}.{ax}: {p!r} != {q!r}")
    if not _value_equal(a.value, b.value):
        out.append(f"{a.name}.value: {_short(a.value)} != {_short(b.value)}")
    return out


def _short(v: Any) -> str:
    if isinstance(v, np.ndarray):
        return f"array{v.shape} {np.array2string(v, threshold=6, precision=17)}"
    return repr(v)
