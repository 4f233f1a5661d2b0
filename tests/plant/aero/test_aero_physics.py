"""Aviation diesel building blocks: ISA, ambient correction, packed tables, parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.errors import ConfigError
from plant.models.aero import kernel as K
from plant.models.aero import params as P
from plant.models.aero.atmosphere import isa
from plant.models.aero.tables import Table


@pytest.mark.parametrize(
    ("h", "t_k", "p_pa"),
    [(0.0, 288.15, 101325.0), (3048.0, 268.338, 69681.6), (11000.0, 216.65, 22632.0)],
)
def test_isa_matches_the_standard(h, t_k, p_pa):
    a = isa(h)
    assert a["t_k"] == pytest.approx(t_k, rel=1e-4)
    assert a["p_pa"] == pytest.approx(p_pa, rel=1e-4)
    assert a["rho_kg_m3"] == pytest.approx(a["p_pa"] / (287.053 * a["t_k"]), rel=1e-12)


def test_isa_stratosphere_and_hot_day_and_ram_air():
    assert isa(15000.0)["t_k"] == pytest.approx(216.65)
    assert isa(15000.0)["p_pa"] == pytest.approx(22632.06 * math.exp(-1.576883e-4 * 4000), rel=1e-9)
    hot, std = isa(1000.0, t_base_c=35.0), isa(1000.0)
    assert hot["p_pa"] == std["p_pa"]  # a base-temperature offset leaves the pressure
    assert hot["t_k"] == pytest.approx(std["t_k"] + 20.0)
    assert hot["rho_kg_m3"] < std["rho_kg_m3"]
    ram = isa(0.0, airspeed_mps=60.0)
    assert ram["t_total_k"] == pytest.approx(288.15 + 3600.0 / 2009.4)
    assert ram["p_total_pa"] == pytest.approx(101325.0 * (ram["t_total_k"] / 288.15) ** 3.5)


def _kamb(h: float) -> float:
    p, _, _ = P.pack(P.AeroParams())
    u = np.zeros(K.N_U)
    u[K.U_ALT] = h
    u[K.U_TBASE_C] = 15.0
    x = np.zeros(K.N_X)
    K.update_ambient(x, u, p)
    return float(x[K.X_KAMB])


def test_ambient_correction_is_flat_rated_to_10000_ft():
    assert [_kamb(h) for h in (0.0, 1500.0, 3040.0)] == [1.0, 1.0, 1.0]
    assert _kamb(5000.0) == pytest.approx(0.857, abs=0.005)
    assert _kamb(8000.0) < _kamb(5000.0) < 1.0


def test_tables_interpolate_extrapolate_and_saturate():
    t = Table("t", [0.0, 10.0], [0.0, 1.0], [[0.0, 10.0], [100.0, 110.0]], -5.0, 150.0)
    assert t(5.0, 0.5) == pytest.approx(55.0)
    assert t(20.0, 0.0) == pytest.approx(20.0)  # linear extrapolation in x
    assert t(20.0, 1.0) == pytest.approx(120.0)
    assert t(0.0, 3.0) == 150.0  # extrapolated to 300, saturated
    assert t(-10.0, 0.0) == -5.0  # extrapolated to -10, saturated
    c = Table("c", [0.0, 1.0, 2.0], None, [0.0, 1.0, 4.0])
    assert c(1.5) == pytest.approx(2.5)
    assert c(3.0) == pytest.approx(7.0)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"x": [0.0, 0.0], "y": None, "z": [1.0, 2.0]}, "strictly increasing"),
        ({"x": [0.0, 1.0], "y": None, "z": [1.0, 2.0, 3.0]}, "shape"),
        ({"x": [0.0], "y": None, "z": [1.0]}, ">= 2 points"),
        ({"x": [0.0, 1.0], "y": None, "z": [1.0, float("nan")]}, "finite"),
    ],
)
def test_bad_tables_are_refused(kw, match):
    with pytest.raises(ConfigError, match=match):
        Table("bad", **kw)(0.0)


def test_default_torque_table_gives_the_rated_figures():
    tab = P.default_tables()["cyl_torque_nm"]
    # 1.533 N m per mg per cylinder at eta = 0.45
    assert tab(2200.0, 1.0) == pytest.approx(0.45 * 1e-6 * 42.8e6 / (4 * math.pi), rel=1e-9)
    friction = 40.0 + 0.010 * 2200 + 3.5e-6 * 2200**2
    torque = 6 * tab(2200.0, 90.0) - friction
    assert torque == pytest.approx(749.0, abs=5.0)
    assert torque * 2200 * math.pi / 30 / 1000 == pytest.approx(172.5, abs=2.0)
    assert tab(50.0, 90.0) < tab(150.0, 90.0) < tab(800.0, 90.0)


def test_parameter_vector_matches_the_names():
    assert P.N_P == len(P.PARAM_NAMES) == P.P_H_U + 1
    idx = P.PARAM_INDEX
    pairs = {
        "j_e": P.P_J_E,
        "q_max_mg": P.P_Q_MAX,
        "kamb_p_ref_pa": P.P_KAMB_P,
        "starter_mode": P.P_ST_MODE,
        "beta_fine_deg": P.P_BETA_FINE,
        "gov_slew_deg_s": P.P_GOV_SLEW,
    }
    for name, k in pairs.items():
        assert idx[name] == k, name
    p, _, _ = P.pack(P.AeroParams(j_e=0.7, starter_mode="B"))
    assert p[P.P_J_E] == 0.7 and p[P.P_ST_MODE] == 1.0


def test_bad_parameters_name_every_problem():
    with pytest.raises(ConfigError) as exc:
        P.AeroParams(j_e=-1.0, starter_mode="C", beta_max_deg=10.0)
    text = str(exc.value)
    assert "j_e must be positive" in text and "starter_mode" in text and "beta_fine" in text
