"""Fixtures of the calibration-format tests: a calibration with every label kind."""

from __future__ import annotations

import numpy as np
import pytest

from plant.ecu.caldata import Axis, CalibrationData


def make_every_kind() -> CalibrationData:
    """One label of every kind, with every attribute set."""
    cal = CalibrationData(
        functions={"AirPath": ("1.0", "Air path set-points"), "InjTiming": ("2.0", "")},
        provenance={
            "tool": "hil-calibrate 0.1.0",
            "campaign": "golden",
            "campaign_hash": "0123456789abcdef" * 4,
            "model_hash": "fedcba9876543210" * 4,
            "date": "2026-01-02T03:04:05Z",
        },
    )
    common = {
        "function": "AirPath",
        "long_name": 'long name with "quotes" & <xml>',
        "display_name": "Disp.Name",
    }
    cal.add(CalibrationData.value_label("EGR_Enable", 1.0, "-", variant="Eng=D20", **common))
    cal.add(CalibrationData.text_label("SW_Version", 'V1.2 "beta"\nline 2', **common))
    cal.add(CalibrationData.boolean_label("DPF_Active", True, **common))
    cal.add(CalibrationData.block_label("Cyl_Trim", [0.1, -0.2, 0.05, 1 / 3], "mg"))
    cal.add(CalibrationData.block_label("Trim_Matrix", [[1, 2, 3], [4, 5, 6]], "%"))
    speeds = np.arange(800.0, 4401.0, 400.0)
    cal.add(CalibrationData.axis_label("Speed_Axis", speeds, "rpm", long_name="shared speed axis"))
    cal.add(
        CalibrationData.curve_label(
            "Boost_CL", [1000, 2000, 3000], [1.1, 1.6, 2.2], unit="bar", x_unit="rpm"
        )
    )
    cal.add(
        CalibrationData.curve_label(
            "Coolant_Corr", [-20, 0, 40, 90], [1.3, 1.15, 1.02, 1], x_unit="degC", fixed=True
        )
    )
    cal.add(
        CalibrationData.curve_label(
            "Rail_CL",
            Axis(speeds, "rpm", "Speed_Axis"),
            np.linspace(400, 1800, len(speeds)),
            unit="bar",
        )
    )
    cal.add(
        CalibrationData.map_label(
            "SOI_Main_KF",
            [1000, 2000, 3000, 4000],
            [50, 150, 250],
            [[2.0, 3.5, 5.0, 6.0], [1.0, 2.5, 4.0, 5.5], [0.0, 1.5, 3.0, 4.5]],
            unit="degCA",
            x_unit="rpm",
            y_unit="Nm",
            long_name="Main injection timing",
            function="InjTiming",
        )
    )
    cal.add(
        CalibrationData.map_label(
            "Smoke_Limit",
            [1000, 3000],
            [1.1, 1.4],
            [[20, 40], [30, 60]],
            unit="mg",
            x_unit="rpm",
            y_unit="-",
            fixed=True,
        )
    )
    cal.add(
        CalibrationData.map_label(
            "EGR_KF",
            Axis(speeds, "rpm", "Speed_Axis"),
            [0, 300],
            np.arange(2 * len(speeds), dtype=float).reshape(2, -1) * 0.7,
            unit="%",
            y_unit="Nm",
            **common,
        )
    )
    return cal


@pytest.fixture
def every_kind() -> CalibrationData:
    """A fresh calibration with one label of every kind and every attribute set."""
    return make_every_kind()


@pytest.fixture
def every_kind_dcm() -> CalibrationData:
    """:func:`make_every_kind` without the boolean (DCM cannot carry one)."""
    cal = make_every_kind()
    return CalibrationData(
        [lab for lab in cal if lab.kind != "boolean"],
        functions=cal.functions,
        provenance=cal.provenance,
    )
