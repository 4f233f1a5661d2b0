"""Build the fault-injection test FMU (``fault_fmu.c``, FMI 2.0 co-simulation) with gcc.

The FMI 2.0 headers are FMPy's (``fmpy/c-code``). The model description declares the units
the bench's signals have, so a campaign maps it like any engine FMU.
"""

from __future__ import annotations

import shutil
import subprocess
import zipfile
from pathlib import Path

import fmpy

SOURCE = Path(__file__).with_name("fault_fmu.c")
IDENT = "FaultEngine"

_VARS = [
    # name, causality, unit, start (None: an output)
    ("speed_demand_rpm", "input", "rpm", 1500.0),
    ("torque_demand_nm", "input", "Nm", 0.0),
    ("soi_deg_cmd", "input", "degCA", 4.0),
    ("speed_rpm", "output", "rpm", None),
    ("torque_nm", "output", "Nm", None),
    ("soi_deg", "output", "degCA", None),
    ("nox_g_h", "output", "g/h", None),
    ("fuel_kg_h", "output", "kg/h", None),
    ("fail_torque_nm", "parameter", "Nm", 80.0),
    ("fail_mode", "parameter", "", 0.0),
    ("hang_s", "parameter", "s", 6.0),
]
#: output -> the inputs it depends on (by value reference)
_DEPS = {"speed_rpm": "", "torque_nm": "", "soi_deg": "3", "nox_g_h": "3", "fuel_kg_h": ""}


def model_description(mode: int, hang_s: float) -> str:
    starts = {"fail_mode": float(mode), "hang_s": float(hang_s)}
    units = sorted({u for _, _, u, _ in _VARS if u})
    sv = []
    for vr, (name, caus, unit, start) in enumerate(_VARS):
        start = starts.get(name, start)
        var = "fixed" if caus == "parameter" else "continuous"
        attrs = f'unit="{unit}"' if unit else ""
        if start is not None:
            attrs += f' start="{start!r}"'
        init = ' initial="exact"' if caus == "parameter" else ""
        sv.append(
            f'    <ScalarVariable name="{name}" valueReference="{vr}" causality="{caus}" '
            f'variability="{var}"{init}><Real {attrs}/></ScalarVariable>'
        )
    outs = [
        f'      <Unknown index="{i + 1}" dependencies="{_DEPS[n]}"/>'
        for i, (n, c, _, _) in enumerate(_VARS)
        if c == "output"
    ]
    return "\n".join(
        [
            '<?xml version="1.0" encoding="UTF-8"?>',
            '<fmiModelDescription fmiVersion="2.0" modelName="FaultEngine" '
            'guid="{8c4e810f-3df3-4a00-8276-176fa3c9f9e0}" '
            'description="test engine with an injected step fault" '
            'variableNamingConvention="flat" numberOfEventIndicators="0">',
            f'  <CoSimulation modelIdentifier="{IDENT}" '
            'canHandleVariableCommunicationStepSize="true"/>',
            "  <UnitDefinitions>",
            *(f'    <Unit name="{u}"/>' for u in units),
            "  </UnitDefinitions>",
            '  <DefaultExperiment startTime="0" stepSize="0.01"/>',
            "  <ModelVariables>",
            *sv,
            "  </ModelVariables>",
            "  <ModelStructure>",
            "    <Outputs>",
            *outs,
            "    </Outputs>",
            "  </ModelStructure>",
            "</fmiModelDescription>",
        ]
    )


def build(dest: Path, mode: str, hang_s: float = 6.0) -> Path:
    """``mode``: ``error`` (fmi2Error), ``fatal`` (fmi2Fatal) or ``hang`` (no return for
    ``hang_s`` whole seconds, then fmi2Error) above 80 Nm of torque demand."""
    gcc = shutil.which("gcc")
    if gcc is None:
        import pytest

        pytest.skip("gcc not available to build the fault FMU")
    code = {"error": 0, "fatal": 1, "hang": 2}[mode]
    headers = Path(fmpy.__file__).parent / "c-code"
    so = dest.with_suffix(".so")
    subprocess.run(
        [
            *(gcc, "-shared", "-fPIC", "-O1", f"-I{headers}", f"-DFAIL_MODE={code}"),
            *(f"-DHANG_S={int(hang_s)}", str(SOURCE), "-o", str(so), "-lm"),
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )
    with zipfile.ZipFile(dest, "w") as z:
        z.writestr("modelDescription.xml", model_description(code, hang_s))
        z.write(so, f"binaries/linux64/{IDENT}.so")
    so.unlink()
    return dest
