"""Open and check an FMU: its ``modelDescription.xml``, FMI version, kind and binary.

:func:`open_fmu` is the one entry point: it refuses, with a message that names the file and
the reason, an FMU that is missing, not a zip archive, has no or a malformed model
description, is FMI 1.0 or 3.0 (only FMI 2.0 is supported), offers neither co-simulation nor
model exchange, or has no shared library for this platform. It returns an :class:`FmuModel`:
the parsed description, the unzip directory (removed by :meth:`FmuModel.close`) and the
variables by name (:class:`Variable`, with the unit of the variable or its declared type).
"""

from __future__ import annotations

import logging
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from plant.errors import UnknownNameError
from plant.fmu.errors import FmuFileError

log = logging.getLogger(__name__)

Kind = Literal["cs", "me"]
KINDS: dict[str, str] = {"cs": "co-simulation", "me": "model exchange"}


@dataclass(frozen=True)
class Variable:
    """One model variable of an FMU.

    Attributes
    ----------
    name, value_reference, type, causality, variability : as in the model description
        ``type`` is ``Real``, ``Integer``, ``Boolean``, ``String`` or ``Enumeration``.
    unit : str
        Unit of the variable (or of its declared type); ``""`` when none is given.
    start : float or None
        Start value, if the description gives one (numbers only).
    description : str
    """

    name: str
    value_reference: int
    type: str
    causality: str
    variability: str
    unit: str
    start: float | None
    description: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "value_reference": self.value_reference,
            "type": self.type,
            "causality": self.causality,
            "variability": self.variability,
            "unit": self.unit,
            "start": self.start,
            "description": self.description,
        }


def _platform() -> str:
    from fmpy import platform

    return platform


def _variable(v: Any) -> Variable:
    unit = v.unit or (v.declaredType.unit if v.declaredType is not None else None) or ""
    start: float | None = None
    if v.start is not None and v.type in ("Real", "Integer", "Enumeration", "Boolean"):
        text = str(v.start).strip().lower()
        if text in ("true", "false"):
            start = 1.0 if text == "true" else 0.0
        else:
            try:
                start = float(text)
            except ValueError:
                start = None
    return Variable(
        name=v.name,
        value_reference=int(v.valueReference),
        type=v.type,
        causality=v.causality or "local",
        variability=v.variability or "continuous",
        unit=unit,
        start=start,
        description=v.description or "",
    )


class FmuModel:
    """An opened, checked FMI 2.0 FMU (see :func:`open_fmu`).

    Attributes
    ----------
    path : Path
        The ``.fmu`` file.
    description : fmpy.model_description.ModelDescription
    kinds : tuple of str
        ``"cs"`` and/or ``"me"`` that this FMU offers *and* that have a binary here.
    unzip_dir : Path
        Extracted archive (removed by :meth:`close`).
    variables : dict of str to Variable
    """

    def __init__(self, path: Path, description: Any, unzip_dir: Path, kinds: tuple[str, ...]):
        self.path = path
        self.description = description
        self.unzip_dir = unzip_dir
        self.kinds = kinds
        self.variables: dict[str, Variable] = {
            v.name: _variable(v) for v in description.modelVariables
        }
        self._closed = False

    # -- identification ----------------------------------------------------------------------
    @property
    def name(self) -> str:
        return str(self.description.modelName)

    @property
    def guid(self) -> str:
        return str(self.description.guid)

    def model_identifier(self, kind: Kind) -> str:
        part = self.description.coSimulation if kind == "cs" else self.description.modelExchange
        return str(part.modelIdentifier)

    def default_kind(self, kind: str | None = None) -> Kind:
        """``kind`` checked against what the FMU offers; default co-simulation if offered."""
        if kind is None:
            return "cs" if "cs" in self.kinds else "me"
        if kind not in KINDS:
            raise UnknownNameError("FMU kind", kind, KINDS)
        if kind not in self.kinds:
            offered = ", ".join(KINDS[k] for k in self.kinds)
            raise FmuFileError(
                f"the FMU has no {KINDS[kind]} interface for this platform (offers: {offered})",
                path=str(self.path),
            )
        return kind  # type: ignore[return-value]

    @property
    def default_experiment(self) -> dict[str, float | None]:
        de = self.description.defaultExperiment

        def get(k: str) -> float | None:
            v = None if de is None else getattr(de, k)
            return None if v is None else float(v)

        return {
            "start_time": get("startTime"),
            "stop_time": get("stopTime"),
            "step_size": get("stepSize"),
            "tolerance": get("tolerance"),
        }

    # -- variables ---------------------------------------------------------------------------
    def variable(self, name: str) -> Variable:
        try:
            return self.variables[name]
        except KeyError:
            raise UnknownNameError(
                f"variable of FMU {self.path.name}", name, self.variables
            ) from None

    def by_causality(self, *causalities: str) -> list[Variable]:
        return [v for v in self.variables.values() if v.causality in causalities]

    def info(self) -> dict[str, Any]:
        """Everything ``calibrate plant fmu-info`` prints."""
        return {
            "path": str(self.path),
            "model_name": self.name,
            "fmi_version": str(self.description.fmiVersion),
            "guid": self.guid,
            "kinds": [KINDS[k] for k in self.kinds],
            "generation_tool": self.description.generationTool,
            "platform": _platform(),
            "continuous_states": int(self.description.numberOfContinuousStates or 0),
            "event_indicators": int(self.description.numberOfEventIndicators or 0),
            "default_experiment": self.default_experiment,
            "variables": [v.as_dict() for v in self.variables.values()],
        }

    def close(self) -> None:
        """Remove the unzip directory (idempotent)."""
        if not self._closed:
            self._closed = True
            shutil.rmtree(self.unzip_dir, ignore_errors=True)

    def __enter__(self) -> FmuModel:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _read_description(path: Path) -> tuple[Any, set[str]]:
    import xml.etree.ElementTree as ET

    from fmpy import read_model_description

    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            xml = zf.read("modelDescription.xml") if "modelDescription.xml" in names else None
    except zipfile.BadZipFile:
        raise FmuFileError("not an FMU (not a zip archive)", path=str(path)) from None
    if xml is None:
        raise FmuFileError("not an FMU: no modelDescription.xml in the archive", path=str(path))
    try:
        version = ET.fromstring(xml).get("fmiVersion", "")
    except ET.ParseError as exc:
        raise FmuFileError(f"malformed modelDescription.xml: {exc}", path=str(path)) from None
    if version != "2.0":
        what = "FMI 1.0" if version.startswith("1") else f"FMI {version or '(no fmiVersion)'}"
        raise FmuFileError(
            f"{what} FMU is not supported (this importer runs FMI 2.0 co-simulation and model "
            "exchange FMUs; re-export the model as FMI 2.0)",
            path=str(path),
        )
    try:
        # validate=False: FMPy's schema check rejects tool-specific extras many exporters write;
        # the checks that matter here are done below
        return read_model_description(str(path), validate=False), names
    except Exception as exc:  # FMPy raises plain Exception / lxml errors for bad XML
        raise FmuFileError(f"malformed modelDescription.xml: {exc}", path=str(path)) from None


def _binary_kinds(md: Any, names: set[str], path: Path) -> tuple[str, ...]:
    plat = _platform()
    ext = {"linux64": ".so", "win64": ".dll", "darwin64": ".dylib"}.get(plat, ".so")
    offered = []
    missing = []
    for kind, part in (("cs", md.coSimulation), ("me", md.modelExchange)):
        if part is None:
            continue
        lib = f"binaries/{plat}/{part.modelIdentifier}{ext}"
        if lib in names:
            offered.append(kind)
        else:
            missing.append(lib)
    if not offered:
        if md.coSimulation is None and md.modelExchange is None:
            raise FmuFileError(
                "modelDescription.xml declares neither CoSimulation nor ModelExchange",
                path=str(path),
            )
        platforms = sorted(
            {n.split("/")[1] for n in names if n.count("/") >= 2 and n.startswith("binaries/")}
        )
        raise FmuFileError(
            f"no binary for this platform ({plat}): {', '.join(missing)} is not in the archive "
            f"(binaries for: {', '.join(platforms) or 'none'}; an FMU with sources only must be "
            "compiled first)",
            path=str(path),
        )
    return tuple(offered)


def open_fmu(path: str | Path) -> FmuModel:
    """Open and check an FMU (see the module docstring for what is refused).

    Parameters
    ----------
    path : str or Path
        The ``.fmu`` file.

    Returns
    -------
    FmuModel
        Close it (or use it as a context manager) to remove the unzip directory.

    Raises
    ------
    FmuFileError
        The FMU cannot be used here; the message names the file and the reason.
    """
    from fmpy import extract

    p = Path(path)
    if not p.exists():
        raise FmuFileError("no such file", path=str(p))
    if not p.is_file():
        raise FmuFileError("not a file", path=str(p))
    md, names = _read_description(p)
    kinds = _binary_kinds(md, names, p)
    try:
        unzip = Path(extract(str(p)))
    except Exception as exc:  # zip members that cannot be extracted
        raise FmuFileError(f"cannot extract the archive: {exc}", path=str(p)) from None
    log.debug("opened %s (%s) in %s", p, "+".join(kinds), unzip)
    return FmuModel(p, md, unzip, kinds)
