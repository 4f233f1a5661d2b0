"""Shipped drive cycles: loading, checksums, tolerance band."""

from __future__ import annotations

import numpy as np
import pytest

from plant.cycles import cycle_names, cycle_speed, load_cycle, tolerance_band, tracking_share
from plant.errors import UnknownNameError


@pytest.mark.parametrize(
    ("name", "rows", "vmax", "km"),
    [
        ("wltc3b", 1801, 131.3, 23.27),
        ("nedc", 1180, 120.0, 11.01),
    ],
)
def test_cycle_shape_and_checksum_distance(name, rows, vmax, km):
    df = load_cycle(name)
    assert list(df.columns) == ["time_s", "speed_kmh"]
    assert len(df) == rows
    assert np.all(np.diff(df["time_s"]) == 1.0)
    assert df["speed_kmh"].max() == pytest.approx(vmax)
    assert df["speed_kmh"].sum() / 3600 == pytest.approx(km, abs=0.005)
    assert df["speed_kmh"].iloc[0] == 0.0 and df["speed_kmh"].iloc[-1] == 0.0


def test_unknown_cycle_lists_valid_names():
    with pytest.raises(UnknownNameError) as exc:
        load_cycle("ftp75")
    assert "nedc" in str(exc.value) and "wltc3b" in str(exc.value)
    # a user's CSV file is valid too
    assert set(exc.value.valid) == set(cycle_names()) | {"<file>.csv"}


def test_tolerance_band_and_tracking():
    c = load_cycle("wltc3b")
    t = np.arange(0, 1800, 0.1)
    v = cycle_speed(c, t)
    lo, hi = tolerance_band(c, t)
    assert np.all(lo <= v - 2.0 + 1e-9) and np.all(hi >= v + 2.0 - 1e-9)
    assert tracking_share(c, t, v) == 1.0
    # a 0.9 s lag stays in the band; a 3 km/h offset does not where the car moves
    assert tracking_share(c, t, cycle_speed(c, t - 0.9)) == 1.0
    assert tracking_share(c, t, v + 3.0) < 0.5
