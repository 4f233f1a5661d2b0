"""Golden files: each writer's output for the every-kind calibration, byte for byte.

Regenerate after a deliberate format change with ``CALDATA_UPDATE_GOLDEN=1 python -m pytest
tests/plant/formats/test_caldata_golden.py`` and review the diff.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from plant.ecu.caldata import CalibrationData
from plant.ecu.formats import FORMATS, codec, dumps, load_file

GOLDEN = Path(__file__).parent / "golden"


def _golden_path(fmt: str) -> Path:
    return GOLDEN / f"every_kind{codec(fmt).SUFFIXES[0]}"


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_writer_matches_golden_file(
    fmt: str, every_kind: CalibrationData, every_kind_dcm: CalibrationData
) -> None:
    cal = every_kind_dcm if fmt == "dcm" else every_kind
    text = dumps(cal, fmt).encode("utf-8")
    path = _golden_path(fmt)
    if os.environ.get("CALDATA_UPDATE_GOLDEN"):
        path.write_bytes(text)
    assert path.read_bytes() == text


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_golden_file_reads_back_exactly(
    fmt: str, every_kind: CalibrationData, every_kind_dcm: CalibrationData
) -> None:
    cal = every_kind_dcm if fmt == "dcm" else every_kind
    back = load_file(_golden_path(fmt))
    assert back.equals(cal), back.differences(cal)
