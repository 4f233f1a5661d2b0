"""FmuPlant (the family interface over an FMU) and ServedFmu (behind the plant server)."""

from __future__ import annotations

import math
import time
from typing import ClassVar

import pytest

from plant.errors import ConfigError, OperatingPointError, PlantError, SignalError
from plant.fmu.blocks import BLOCKS, Block, Port, register
from plant.fmu.errors import FmuStepError, FmuTimeout
from plant.fmu.export import export_block
from plant.fmu.plant import FmuPlant, ServedFmu
from plant.link.client import PlantClient
from plant.models.steady import steady_state


class _Faulty(Block):
    """Test block: raises during the step after ``fail_s`` (or hangs for ``hang_s``)."""

    kind = "test-faulty"
    inputs = (Port("u", "-"),)
    outputs = (Port("y", "-"),)
    parameters: ClassVar[dict[str, float]] = {"fail_s": 0.05, "hang_s": 0.0}

    def step(self, t: float, h: float) -> None:
        if self.p["hang_s"] > 0 and t >= self.p["fail_s"]:
            time.sleep(self.p["hang_s"])
        if t >= self.p["fail_s"]:
            raise PlantError("the model diverged")
        self.y["y"] = self.u["u"]


if _Faulty.kind not in BLOCKS:
    register(_Faulty)


def _plant(pc20_fmu, pc20_signals, **kw):
    return FmuPlant(pc20_fmu, signals=pc20_signals, start={"soi_deg_override": 1.0}, **kw)


def test_signal_map_names_units_and_steady_state(pc20_fmu, pc20_signals):
    p = _plant(pc20_fmu, pc20_signals)
    try:
        names = {s.name: s.causality for s in p.signals()}
        assert names["dyno_speed_rpm"] == "input" and names["speed_rpm"] == "output"
        assert names["override_soi_deg"] == "input" and names["nox_g_h"] == "output"
        assert names["seed"] == "parameter"
        assert p.signal("torque_nm").unit == "Nm" and p.model_rate_hz == pytest.approx(100.0)
        p.set({"dyno_speed_rpm": 2000.0, "torque_demand_nm": 150.0, "override_soi_deg": 3.0})
        ss = p.steady_state({}, window_s=1.0, rel_tol=1e-3)
        ref = steady_state("pc-2.0", speed_rpm=2000.0, torque_nm=150.0, soi_deg=3.0)
        assert ss["speed_rpm"] == pytest.approx(2000.0, abs=1.0)
        assert ss["torque_nm"] == pytest.approx(ref["torque_nm"], rel=0.01)
        assert ss["nox_g_h"] == pytest.approx(ref["nox_g_h"], rel=0.02)
        assert ss["bsfc_g_kwh"] == pytest.approx(ref["bsfc_g_kwh"], rel=0.01)
        assert 1.0 <= ss["settle_s"] < 60.0
        with pytest.raises(OperatingPointError, match=r"not steady after 0\.5 s"):
            p.set({"torque_demand_nm": 50.0})
            p.steady_state({}, window_s=0.2, rel_tol=1e-9, max_s=0.5)
        # clamped to the signal's range, reported
        assert p.set({"torque_demand_nm": 1e6}).clamped == ["torque_demand_nm"]
        with pytest.raises(SignalError, match="'nox_g_h' is an output, not an input"):
            p.set({"nox_g_h": 1.0})
    finally:
        p.close()


def test_units_and_causality_are_checked(pc20_fmu):
    with pytest.raises(
        ConfigError, match=r"FMU variable 'speed_rpm' is in 'rpm', the signal torque_nm is in 'Nm'"
    ):
        FmuPlant(pc20_fmu, signals={"torque_nm": "speed_rpm"})
    with pytest.raises(ConfigError, match="'speed_demand_rpm' is input, not output"):
        FmuPlant(pc20_fmu, signals={"speed_rpm": {"output": "speed_demand_rpm"}})
    with pytest.raises(KeyError, match=r"unknown variable of FMU pc20\.fmu 'n_engine'"):
        FmuPlant(pc20_fmu, signals={"speed_rpm": "n_engine"})


def test_served_over_the_link_with_the_bench_api(pc20_fmu, pc20_signals, no_thread_leak):
    served = ServedFmu(_plant(pc20_fmu, pc20_signals))
    client = PlantClient.connect(
        "inproc://lockstep", plant=served, timeout_s=10.0, auto_heartbeat=False
    )
    try:
        client.arm()
        client.set(
            dyno_mode="speed", dyno_value=1800.0, torque_demand_nm=120.0, overrides={"soi_deg": 1.0}
        )
        m = client.step(300)
        assert m.values["speed_rpm"] == pytest.approx(1800.0, abs=5.0)
        assert m.values["torque_nm"] == pytest.approx(120.0, rel=0.05)
        assert m.values["soi_deg"] == pytest.approx(1.0)
        assert math.isnan(m.values["lambda"])  # not mapped: not measured
        body = client.set(pedal_pct=20.0)
        assert body["ignored"] == ["pedal_demand_pct"]
        client.disarm()
        assert served.safe
    finally:
        client.close()
        served.close()


def test_failing_fmu_latches_the_safe_state_with_nan(tmp_path):
    fmu = export_block(_Faulty.kind, tmp_path / "faulty.fmu", parameters={"fail_s": 0.05})
    plant = FmuPlant(fmu, step_s=0.01)
    with pytest.raises(FmuStepError, match=r"fmi2DoStep returned (error|fatal) at t = 0\.05 s"):
        plant.step(0.1)
    plant.reset()
    served = ServedFmu(plant)
    served.step(3)
    assert served.measured()["y"] == 0.0
    m = served.step(5)
    assert served.safe and math.isnan(m["y"]) and m["time_s"] == pytest.approx(0.08)
    assert served.set_inputs(dyno_value=1.0)["ignored"]  # nothing applied
    assert served.stats()["failures"] == 1
    # pythonfmu answers an exception with fmi2Fatal: arming again does not reuse the FMU
    served.clear_safe_state()
    assert served.safe and math.isnan(served.step(1)["y"])
    served.reset()  # the operator's RESET with the simulation flag: a fresh instance
    assert not served.safe and served.step(1)["y"] == 0.0
    served.close()


def test_fmu_that_never_returns_is_timed_out(tmp_path):
    fmu = export_block(
        _Faulty.kind, tmp_path / "hang.fmu", parameters={"fail_s": 0.02, "hang_s": 1.5}
    )
    plant = FmuPlant(fmu, step_s=0.01, time_limit_s=0.3)
    t0 = time.monotonic()
    with pytest.raises(FmuTimeout, match=r"no answer within 0\.3 s"):
        plant.step(0.05)
    assert time.monotonic() - t0 < 1.4
    with pytest.raises(FmuStepError, match="abandoned"):
        plant.step(0.01)
    time.sleep(1.6)  # let the stuck call end before the module's thread-leak checks
