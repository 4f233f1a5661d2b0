"""Fixtures of the FMU tests: the Modelica Association Reference FMUs (never committed here)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

REF_DIR = Path("/work/shared/data/fmus")


@pytest.fixture
def ref_fmu() -> Callable[[str], Path]:
    """``ref_fmu("VanDerPol")`` -> path of the Reference FMU (skips when not available)."""

    def get(name: str) -> Path:
        path = REF_DIR / f"{name}.fmu"
        if not path.exists():
            pytest.skip(f"Reference FMU {path} not available")
        return path

    return get


@pytest.fixture
def ref_result() -> Callable[[str], np.ndarray]:
    """The published result of a Reference FMU (structured array: time, outputs)."""

    def get(name: str) -> np.ndarray:
        return np.genfromtxt(REF_DIR / f"{name}_out.csv", delimiter=",", names=True)

    return get


@pytest.fixture(scope="session")
def pc20_fmu(tmp_path_factory) -> Path:
    """The diesel plant pc-2.0 exported with pythonfmu (built once per test session)."""
    from plant.fmu.export import export_plant

    return export_plant("pc-2.0", tmp_path_factory.mktemp("pc20") / "pc20.fmu")


#: The pc-2.0 FMU's variables behind the bench's signals.
PC20_SIGNALS = {
    "speed_rpm": {"input": "speed_demand_rpm", "output": "speed_rpm"},
    "torque_nm": {"input": "torque_demand_nm", "output": "torque_nm"},
    "soi_deg": {"input": "soi_deg_cmd", "output": "soi_deg"},
    "nox_g_h": "nox_g_h",
    "bsfc_g_kwh": "bsfc_g_kwh",
    "t_exh_c": "t_exh_c",
}


@pytest.fixture
def pc20_signals() -> dict:
    return {k: (dict(v) if isinstance(v, dict) else v) for k, v in PC20_SIGNALS.items()}
