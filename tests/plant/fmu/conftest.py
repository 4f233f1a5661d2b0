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
