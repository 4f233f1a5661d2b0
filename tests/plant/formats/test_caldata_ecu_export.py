"""The ECU driven by an exported map reproduces the optimiser's settings at the operating points.

Optimum settings per operating point -> filled maps (calibrate.maps) -> CalibrationData ->
every file format -> read back -> the plant ECU's calibration (plant.ecu.labels.from_caldata,
what ``--cal FILE`` does) -> map lookups at the operating points.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from calibrate.maps import fill_maps, to_calibration
from plant.ecu.ecu import baseline_calibration
from plant.ecu.formats import dump_file, load_file
from plant.ecu.labels import from_caldata

OPS = [
    (1250, 30),
    (1250, 110),
    (1750, 60),
    (1750, 180),
    (2250, 100),
    (2250, 250),
    (3000, 90),
    (3000, 200),
]
FACTORS = {
    "soi_deg": (-2.0, 10.0),
    "rail_bar": (500.0, 1900.0),
    "egr_pct": (0.0, 60.0),
    "vgt_pct": (25.0, 90.0),
}
ATTR = {
    "soi_deg": "SOI_Main_KF",
    "rail_bar": "RailP_Set_KF",
    "egr_pct": "EGR_Pos_KF",
    "vgt_pct": "VGT_Pos_KF",
}


@pytest.fixture(scope="module")
def optimum() -> pd.DataFrame:
    s = np.array([p[0] for p in OPS], dtype=float)
    t = np.array([p[1] for p in OPS], dtype=float)
    return pd.DataFrame(
        {
            "speed_rpm": s,
            "torque_nm": t,
            "soi_deg": 1.0 + 0.002 * (s - 1000) - 0.01 * t,
            "rail_bar": 600 + 0.3 * (s - 1000) + 2.0 * t,
            "egr_pct": np.clip(45 - 0.15 * t - 0.005 * (s - 1000), 0, 60),
            "vgt_pct": 70 - 0.1 * t,
        }
    )


@pytest.mark.parametrize("suffix", [".dcm", ".cdfx", ".csv", ".json"])
def test_exported_maps_reproduce_settings(
    tmp_path: Path, optimum: pd.DataFrame, suffix: str
) -> None:
    fills = fill_maps(
        optimum,
        FACTORS,
        speed_bp=[1000, 1500, 2000, 2500, 3000, 3500],
        torque_bp=[0, 50, 100, 150, 200, 250, 300],
        smoothing=1e-6,
    )
    cal = to_calibration(fills, provenance={"campaign": "ecu-test"})
    path = tmp_path / f"opt{suffix}"
    dump_file(cal, path)
    ecu = from_caldata(load_file(path), base=baseline_calibration("pc-2.0"))
    for fm in fills:
        table = getattr(ecu, ATTR[fm.factor])
        assert table.z.tobytes() == np.asarray(fm.values, dtype=float).tobytes()
        for (speed, torque), want in zip(OPS, optimum[fm.factor], strict=True):
            got = table(speed, torque)
            span = FACTORS[fm.factor][1] - FACTORS[fm.factor][0]
            assert got == pytest.approx(want, abs=1e-3 * span), (fm.factor, speed, torque)
    # the labels not in the file come from the baseline
    assert ecu.TrqToFuel_KF.z.tobytes() == baseline_calibration("pc-2.0").TrqToFuel_KF.z.tobytes()
