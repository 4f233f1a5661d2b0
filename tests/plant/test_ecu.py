"""ECU: labels and CalibrationData conversion, map lookups, limiters, idle PID, overrides."""

from __future__ import annotations

import numpy as np
import pytest

from plant.ecu import ecu
from plant.ecu.caldata import CalibrationData
from plant.ecu.labels import LABELS, Curve, Map, from_caldata, to_caldata
from plant.errors import ConfigError, UnknownNameError
from plant.executive import Plant


@pytest.fixture(scope="module")
def base():
    return ecu.baseline_calibration("pc-2.0")


def test_baseline_has_every_label_with_sane_values(base):
    for spec in LABELS:
        assert getattr(base, spec.name) is not None
    assert 750 <= base.IdleSpd_Set <= 850
    assert base.SmokeLim_Lambda > 1.0
    # the pedal map: zero pedal cuts the fuel (drag torque), full pedal = full load
    pm = base.PedalToTrq_KF
    assert np.all(pm.z[0] < 0)
    assert np.all(np.diff(pm.z, axis=0) > 0)
    with pytest.raises(UnknownNameError, match=r"pc-2\.0"):
        ecu.baseline_calibration("v8-5.0")


def test_caldata_round_trip(base):
    cd = to_caldata(base)
    assert ecu.baseline_caldata("pc-2.0").equals(cd)
    assert set(cd.names()) == {s.name for s in LABELS}
    assert cd["SOI_Main_KF"].unit == "degCA"
    assert cd["SOI_Main_KF"].x.unit == "rpm" and cd["SOI_Main_KF"].y.unit == "Nm"
    assert cd["SOI_Main_KF"].function == "InjCtl"
    back = from_caldata(cd)
    for spec in LABELS:
        a, b = getattr(base, spec.name), getattr(back, spec.name)
        if spec.kind == "value":
            assert a == b
        else:
            np.testing.assert_array_equal(a.x, b.x)
            np.testing.assert_array_equal(a.z, b.z)


def test_from_caldata_refuses_missing_label(base):
    cd = to_caldata(base)
    partial = CalibrationData([lab for lab in cd if lab.name != "TrqToFuel_KF"])
    with pytest.raises(ConfigError) as exc:
        from_caldata(partial)
    assert exc.value.key == "TrqToFuel_KF"
    assert "TrqToFuel_KF" in str(exc.value)
    # with a base the missing label is taken from it
    merged = from_caldata(partial, base=base)
    np.testing.assert_array_equal(merged.TrqToFuel_KF.z, base.TrqToFuel_KF.z)


def test_from_caldata_refuses_non_increasing_axis(base):
    cd = to_caldata(base)
    lab = cd["EGR_Pos_KF"]
    bad = lab.x.values.copy()
    bad[3] = bad[2]
    object.__setattr__(lab.x, "values", bad)  # bypass the Axis check, as a broken codec would
    with pytest.raises(ConfigError) as exc:
        from_caldata(cd)
    assert exc.value.key == "EGR_Pos_KF"
    assert "strictly increasing" in str(exc.value)


def test_from_caldata_refuses_wrong_kind(base):
    cd = to_caldata(base)
    labels = [
        lab
        if lab.name != "IdleSpd_Set"
        else CalibrationData.curve_label("IdleSpd_Set", [0, 1], [800, 800])
        for lab in cd
    ]
    with pytest.raises(ConfigError, match="IdleSpd_Set"):
        from_caldata(CalibrationData(labels))


def test_packed_lookup_matches_python_bilinear(base):
    p = Plant(noise=False)._p
    flat, index, _ = ecu.pack(base, p)
    rng = np.random.default_rng(1)
    for k, name in enumerate(ecu.TABLE_LABELS[:6]):
        m: Map = getattr(base, name)
        for _ in range(20):
            x = rng.uniform(m.x[0] - 100, m.x[-1] + 100)
            y = rng.uniform(m.y[0] - 10, m.y[-1] + 10)
            assert ecu.lookup2(flat, index, k, x, y) == pytest.approx(m(x, y), rel=1e-12)
    c = base.FuelMax_KL
    for x in (0.0, 1333.0, 99999.0):
        assert ecu.lookup1(flat, index, ecu.L_FMAX, x) == pytest.approx(c(x))
    # the pedal inverse
    for n in (900.0, 2000.0):
        for t in (-5.0, 50.0, 200.0):
            ped = ecu.pedal_for_torque(flat, index, n, t)
            assert base.PedalToTrq_KF(n, ped) == pytest.approx(t, abs=1e-6)


def test_overrides_applied_reported_and_cleared():
    pl = Plant(noise=False)
    pl.set_inputs(dyno_mode="speed", dyno_value=2000.0, torque_demand_nm=100.0)
    pl.step(2000)
    soi_map = pl.truth()["soi_deg"]
    out = pl.set_inputs(overrides={"soi_deg": soi_map + 4.0, "egr_pct": 250.0})
    assert out["clamped"] == ["egr_pct"]
    m = pl.step(100)
    assert m["soi_deg"] == pytest.approx(soi_map + 4.0)
    assert m["egr_pct"] == 100.0
    assert pl.ecu_status["overrides"] == {"soi_deg": soi_map + 4.0, "egr_pct": 100.0}
    pl.set_inputs(clear_overrides=["soi_deg"])
    assert pl.step(10)["soi_deg"] == pytest.approx(soi_map, abs=1e-6)
    # a fuel override bypasses the torque structure
    pl.set_inputs(overrides={"fuel_mg": 12.0})
    assert pl.step(10)["fuel_mg"] == 12.0
    pl.set_inputs(clear_overrides=True)
    assert pl.ecu_status["overrides"] == {}
    assert pl.step(10)["egr_pct"] < 100.0


def test_smoke_limiter_holds_lambda_on_a_load_step():
    pl = Plant(noise=False)
    pl.set_inputs(dyno_mode="speed", dyno_value=1500.0, torque_demand_nm=10.0)
    pl.step(3000)
    pl.set_inputs(torque_demand_nm=300.0)
    lims, lams = [], []
    for _ in range(200):  # 2 s
        pl.step(10)
        lims.append(pl.ecu_status["limiter"])
        lams.append(pl.truth()["lambda"])
    assert "smoke" in lims[:50]
    assert min(lams) > 1.0  # no black smoke: lambda never collapses
    smoke_lambda = pl.calibration.SmokeLim_Lambda
    assert min(lams) > 0.85 * smoke_lambda


def test_full_load_limit_caps_fuel(base):
    pl = Plant(noise=False)
    out = pl.set_inputs(dyno_mode="speed", dyno_value=2500.0, torque_demand_nm=10_000.0)
    assert out["clamped"] == ["torque_nm"]
    pl.step(6000)
    fmax = base.FuelMax_KL(2500.0)
    assert pl.truth()["fuel_mg"] == pytest.approx(fmax, rel=0.03)
    # a calibration with a lower full-load curve: the limiter caps the fuel there
    low = base.replace(FuelMax_KL=Curve(base.FuelMax_KL.x, 0.6 * base.FuelMax_KL.z))
    pl = Plant(calibration=low, noise=False)
    pl.set_inputs(dyno_mode="speed", dyno_value=2500.0, torque_demand_nm=300.0)
    pl.step(6000)
    assert pl.ecu_status["limiter"] == "full_load"
    assert pl.truth()["fuel_mg"] == pytest.approx(0.6 * fmax, rel=1e-9)
    assert pl.truth()["torque_nm"] < 0.75 * 300.0


def test_idle_pid_anti_windup_recovers_without_overshoot():
    """A load above the idle controller's authority pulls the engine down; the clamped
    integrator does not wind up, so when the load goes the speed returns without a large
    overshoot."""
    pl = Plant(noise=False)
    tmax = pl.calibration.IdleTrq_Max
    pl.set_inputs(dyno_mode="torque", dyno_value=0.6 * tmax)
    pl.step(1500)
    st = pl.ecu_status
    assert st["idle_integrator_nm"] <= tmax + 1e-9
    assert st["idle_active"]
    pl.set_inputs(dyno_value=0.0)
    peak = 0.0
    for _ in range(300):
        pl.step(10)
        peak = max(peak, pl.speed_rpm)
    idle = pl.calibration.IdleSpd_Set
    assert peak < idle + 250.0
    assert abs(pl.speed_rpm - idle) < 10.0


def test_idle_pid_bumpless_takeover_after_overrun():
    """Coming down from 2500 rpm with the pedal released the PID takes over near idle
    without a torque step (tracking while inactive)."""
    pl = Plant(noise=False)
    pl.set_inputs(pedal_pct=30.0)
    pl.step(1500)
    assert pl.speed_rpm > 1500
    pl.set_inputs(pedal_pct=0.0)
    demand = []
    active = []
    for _ in range(600):
        pl.step(10)
        st = pl.ecu_status
        demand.append(st["torque_demand_nm"])
        active.append(st["idle_active"])
    k = active.index(True)
    assert abs(demand[k] - demand[k - 1]) < 5.0
    assert abs(pl.speed_rpm - pl.calibration.IdleSpd_Set) < 15.0
