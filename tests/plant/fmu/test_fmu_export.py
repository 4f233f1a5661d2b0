"""Export with pythonfmu: the FMU simulated by FMPy gives the native plant's trace."""

from __future__ import annotations

import numpy as np
import pytest

from plant.errors import ConfigError, UnknownNameError
from plant.executive import Plant
from plant.fmu.description import open_fmu
from plant.fmu.export import export_block, export_plant
from plant.fmu.instance import FmuInstance
from plant.fmu.master import FmuComponent
from plant.signals import FACTORS

OUTS = ["torque_nm", "nox_g_h", "t_exh_c", "soi_deg", "fuel_mg", "speed_rpm"]


def _inputs(t: float) -> dict[str, float]:
    return {
        "speed_demand_rpm": 1500.0 + 500.0 * (t >= 0.5),
        "torque_demand_nm": 50.0 + 100.0 * (t >= 1.0),
        "soi_deg_cmd": 2.0,
        "soi_deg_override": 1.0 if t >= 1.5 else 0.0,
    }


def test_exported_diesel_fmu_matches_the_native_plant(pc20_fmu):
    calls: list[str] = []
    fmu_rows, native_rows = [], []
    with (
        open_fmu(pc20_fmu) as m,
        FmuInstance(m, step_size_s=0.01, call_logger=calls.append) as inst,
    ):
        inst.start(inputs=_inputs(0.0))
        for _ in range(200):
            inst.set(_inputs(inst.time_s))
            inst.do_step()
            fmu_rows.append(inst.get(OUTS))
    plant = Plant("pc-2.0", part="engine", noise=False)
    for k in range(200):
        u = _inputs(k * 0.01)
        on = u["soi_deg_override"] > 0.5
        plant.set_inputs(
            dyno_mode="speed",
            dyno_value=u["speed_demand_rpm"],
            torque_demand_nm=u["torque_demand_nm"],
            clear_overrides=[f for f in FACTORS if not (on and f == "soi_deg")],
            overrides={"soi_deg": 2.0} if on else None,
        )
        meas = plant.step(10)
        native_rows.append([meas[o] for o in OUTS])
    a, b = np.array(fmu_rows), np.array(native_rows)
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
    # the trace really moves: speed step, torque step, the SOI override
    assert a[40, 5] == pytest.approx(1500.0, abs=5) and a[-1, 5] == pytest.approx(2000.0, abs=5)
    assert a[-1, 0] > a[90, 0] + 50.0
    assert a[-1, 3] == 2.0 and a[140, 3] != 2.0
    names = [c.split("(")[0] for c in calls]
    assert names[0] == "fmi2Instantiate" and names[-2:] == ["fmi2Terminate", "fmi2FreeInstance"]


def test_exported_model_description_has_units_and_dependencies(pc20_fmu, tmp_path):
    with open_fmu(pc20_fmu) as m:
        assert m.kinds == ("cs",)
        assert m.variable("torque_nm").unit == "Nm"
        assert m.variable("speed_demand_rpm").unit == "rpm"
        assert m.variable("soi_deg_override").type == "Boolean"
        assert m.variable("seed").causality == "parameter"
        assert FmuComponent(m, "d").feedthrough["torque_nm"] == ()
    path = export_block("lvdt-loop", tmp_path / "lvdt.fmu")
    with open_fmu(path) as m:
        ft = FmuComponent(m, "l").feedthrough
        assert ft == {"i_cmd_ma": ("x_dmd_mm", "x_meas_mm")}
        assert m.variable("i_cmd_ma").unit == "mA"


def test_export_refuses_bad_arguments(tmp_path):
    with pytest.raises(UnknownNameError, match="unknown engine model preset 'pc-9'"):
        export_plant("pc-9", tmp_path / "x.fmu")
    with pytest.raises(ConfigError, match=r"must end in \.fmu"):
        export_block("jt9d-engine", tmp_path / "x.zip")
    with pytest.raises(ConfigError, match="does not exist"):
        export_block("jt9d-engine", tmp_path / "nodir" / "x.fmu")
    with pytest.raises(ConfigError, match="multiple of the plant step"):
        export_plant("pc-2.0", tmp_path / "x.fmu", step_s=0.0015)
    with pytest.raises(UnknownNameError, match="unknown block 'nope'"):
        export_block("nope", tmp_path / "x.fmu")
    assert not list(tmp_path.iterdir())  # nothing half written
