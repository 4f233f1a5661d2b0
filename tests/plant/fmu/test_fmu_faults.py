"""A failing FMU behind the real serve + bench path: ``calibrate bench run`` on an embedded
``plant serve --fmu`` of an FMU that fails on one operating point (above 80 Nm): a C FMU
(``fault_fmu.c``, gcc) returning fmi2Error or fmi2Fatal or never returning from the step,
and the exported diesel (pythonfmu) raising (fmi2Fatal) or refusing the step (fmi2Discard)."""

from __future__ import annotations

import json
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import pytest

from bench.store import Store
from calibrate.cli import main

pytestmark = [pytest.mark.network, pytest.mark.timeout(120)]

#: The exported diesel, except that a step with a torque demand above 80 Nm fails: returns
#: fmi2Error (``error``), raises (pythonfmu answers fmi2Fatal? see the test), or hangs.
_SCRIPT = '''"""Test FMU: the pc-2.0 diesel with an injected fault above 80 Nm."""

import time

from plant.fmu.slaves import DieselSlave, hold_module_dict

hold_module_dict(globals())

MODE = "{mode}"


class {ident}(DieselSlave):
    CONFIG = {{"model": "pc-2.0", "dt_s": 0.001, "step_s": 0.01}}

    def do_step(self, current_time, step_size):
        if self.u["torque_demand_nm"] > 80.0:
            if MODE == "hang":
                time.sleep(6.0)
            elif MODE == "raise":
                raise RuntimeError("injected fault: the combustion model diverged")
            else:
                return False
        return super().do_step(current_time, step_size)
'''

CAMPAIGN = """
[campaign]
name = "fmu-fault"
seed = 3

[plant]
address = "embedded"
clock = "fast"
fmu = "{fmu}"
fmu_start = {{ {start} }}

[plant.signals]
speed_rpm = {{ input = "speed_demand_rpm", output = "speed_rpm" }}
torque_nm = {{ input = "torque_demand_nm", output = "torque_nm" }}
soi_deg = {{ input = "soi_deg_cmd", output = "soi_deg" }}
nox_g_h = "nox_g_h"
fuel_kg_h = "fuel_kg_h"

[factors.soi_deg]
low = 2.0
high = 6.0

[[operating_points]]
speed_rpm = 1500.0
torque_nm = 60.0

[[operating_points]]
speed_rpm = 1500.0
torque_nm = 100.0

[design]
type = "lhs_maximin"
points = 2
model_order = 1

[bench]
settle_s = 0.5
window_s = 1.0
measure_s = 0.5
timeout_s = 10.0
max_retries = 0
dwell_s = 0.2
steady.speed_rpm = {{ range = 20.0, slope_per_s = 5.0 }}
steady.torque_nm = {{ range = 8.0, slope_per_s = 3.0 }}

[responses]
signals = ["fuel_kg_h", "nox_g_h"]
"""


def _faulty_fmu(dest: Path, mode: str) -> Path:
    from pythonfmu.builder import FmuBuilder

    from plant.fmu.export import PLANT_DIR

    ident = dest.stem
    with tempfile.TemporaryDirectory(prefix="hilcal_faulty_") as tmp:
        script = Path(tmp) / f"{ident}.py"
        script.write_text(_SCRIPT.format(mode=mode, ident=ident), encoding="utf-8")
        try:
            built = FmuBuilder.build_FMU(script, dest=dest.parent, project_files=[PLANT_DIR])
        finally:
            sys.modules.pop(ident, None)
            if str(script.parent) in sys.path:
                sys.path.remove(str(script.parent))
    return Path(built)


def _run(tmp_path, capsys, kind, mode):
    if kind == "c":
        import fault_fmu

        fmu = fault_fmu.build(tmp_path / f"fault_{mode}.fmu", mode, hang_s=6.0)
        start = "soi_deg_cmd = 4.0"
    else:
        fmu = _faulty_fmu(tmp_path / f"faulty_{mode}.fmu", mode)
        start = "soi_deg_override = 1, soi_deg_cmd = 4.0"
    camp = tmp_path / "fault.toml"
    camp.write_text(CAMPAIGN.format(fmu=fmu.as_posix(), start=start), encoding="utf-8")
    store = tmp_path / "fault.db"
    t0 = time.monotonic()
    rc = main(["bench", "run", str(camp), "--store", str(store), "--json"])
    wall = time.monotonic() - t0
    out = json.loads(capsys.readouterr().out)
    return rc, out, store, wall


def _check_store(store: Path) -> list:
    with Store.open(store, readonly=True) as st:
        m = st.measurements()
    done, failed = m[m["status"] == "done"], m[m["status"] == "failed"]
    assert set(m["status"]) == {"done", "failed"}  # nothing left running or half-stored
    # the healthy operating point is measured, with finite values
    assert len(done) == 2 and (done["torque_nm"] == 60.0).all()
    assert done["nox_g_h"].notna().all() and (done["nox_g_h"] > 0).all()
    assert len(failed) == 2 and (failed["torque_nm"] == 100.0).all()
    assert failed["nox_g_h"].isna().all() and failed["fuel_kg_h"].isna().all()
    con = sqlite3.connect(f"file:{store}?mode=ro", uri=True)
    try:
        rows = con.execute("SELECT point_id, status, reason FROM points").fetchall()
        stored = {r[0] for r in con.execute("SELECT DISTINCT point_id FROM results")}
        traced = {r[0] for r in con.execute("SELECT DISTINCT point_id FROM traces")}
    finally:
        con.close()
    ok = {r[0] for r in rows if r[1] == "done"}
    assert stored == ok and traced == ok  # no result or trace of a failed point
    return [r for r in rows if r[1] == "failed"]


@pytest.mark.parametrize(
    ("kind", "mode"),
    [
        ("c", "error"),
        ("c", "fatal"),
        pytest.param("c", "hang", marks=pytest.mark.slow),  # the 2 s call limit, twice
        pytest.param("pythonfmu", "raise", marks=pytest.mark.slow),  # fmi2Fatal
        pytest.param("pythonfmu", "error", marks=pytest.mark.slow),  # fmi2Discard
    ],
)
def test_fmu_failing_during_a_step_fails_the_point_safely(tmp_path, capsys, kind, mode):
    """fmi2Discard/Error/Fatal or no return (the served FMU's call time limit) on the 100 Nm
    operating point: its points fail, the plant went to its safe state each time (after
    fmi2Fatal it stays there), the healthy points are measured, nothing of a failed point is
    stored."""
    rc, out, store, wall = _run(tmp_path, capsys, kind, mode)
    assert rc == 0 and out["complete"], out
    assert out["counts"]["done"] == 2 and out["counts"]["failed"] == 2, out
    failed = _check_store(store)
    for _, _, reason in failed:
        # the plant latched its safe state, or (a hung call) its stream stopped meanwhile
        assert "safe state" in reason or "no measurement from the plant" in reason, reason
    assert wall < 60.0


@pytest.mark.parametrize(("mode", "restarts"), [("error", True), ("fatal", False)])
def test_served_fmu_after_a_failed_step(tmp_path, mode, restarts):
    """fmi2Error: arming again starts a fresh instance, the served time going on; fmi2Fatal:
    the FMU is not used again (FMI 2.0 section 2.1.3), the plant stays safe with NaN."""
    import math

    import fault_fmu

    from plant.fmu.plant import FmuPlant, ServedFmu

    fmu = fault_fmu.build(tmp_path / f"f_{mode}.fmu", mode)
    sig = {"torque_nm": {"input": "torque_demand_nm", "output": "torque_nm"}}
    served = ServedFmu(FmuPlant(fmu, signals=sig, step_s=0.01))
    try:
        served.set_inputs(torque_demand_nm=50.0)
        assert served.step(10)["torque_nm"] == pytest.approx(50.0 * (1 - math.exp(-0.5)))
        served.set_inputs(torque_demand_nm=100.0)
        m = served.step(5)
        assert served.safe and math.isnan(m["torque_nm"]) and m["time_s"] == pytest.approx(0.15)
        assert f"returned {mode} at t = 0.1 s" in served.stats()["last_failure"]
        served.clear_safe_state()
        assert served.safe is not restarts
        m = served.step(3)
        assert m["time_s"] == pytest.approx(0.18)
        if restarts:  # from the FMU's initial state (no torque demand)
            assert m["torque_nm"] == pytest.approx(0.0) and served.fmu.failure is None
        else:
            assert math.isnan(m["torque_nm"])
    finally:
        served.close()
