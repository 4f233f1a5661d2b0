"""The bench calibrating through XCP (``[plant] calibration = "xcp"``): factors written into
the ECU's override labels by DOWNLOAD, measurement by DAQ; the same points through the
override commands give the same results, and the ECU's memory image is restored."""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import pandas as pd
import pytest

import plant.executive
from bench.runner import run_campaign
from bench.store import Store
from calibrate.benchspec import bench_spec
from calibrate.campaign import loads
from plant.ecu.ecu import baseline_calibration
from plant.ecu.memory import OVERRIDE_ENABLE, EcuMemory

pytestmark = pytest.mark.network

TOML = """
[campaign]
name = "xcp-bench"
seed = 5

[plant]
address = "inproc://lockstep"
{plant}

[factors.soi_deg]
low = -2.0
high = 10.0

[factors.vgt_pct]
low = 25.0
high = 50.0

[[operating_points]]
speed_rpm = 2000.0
torque_nm = 180.0

[[limits]]
signal = "t_exh_c"
warn_high = 680.0
soft_high = 700.0
hard_high = 800.0
persistence_s = 0.3
hysteresis = 10.0

[[limits]]
signal = "pcp_bar"
hard_high = 122.0
persistence_s = 0.1
hysteresis = 3.0

[responses]
signals = ["fuel_kg_h", "nox_g_h", "soot_g_h", "t_exh_c", "pcp_bar"]

[bench]
settle_s = 0.8
window_s = 1.0
measure_s = 0.6
timeout_s = 20.0
dwell_s = 0.6
recover_s = 5.0
max_attempts = 2
steady.speed_rpm = { range = 20.0, slope_per_s = 5.0 }
steady.torque_nm = { range = 8.0, slope_per_s = 3.0 }
steady.t_exh_c = { range = 8.0, slope_per_s = 3.0 }
"""

# at 2000 rpm / 180 Nm: (4, 30) is measured; (-2, 45) trips the soft exhaust temperature
# limit (steps back, infeasible with its boundary); (10, 25) trips the hard rail pressure
# limit (overrides dropped at once, safe operating point)
POINTS = [(4.0, 30.0), (-2.0, 45.0), (10.0, 25.0)]
RESPONSES = ["fuel_kg_h", "nox_g_h", "soot_g_h", "t_exh_c", "pcp_bar"]


def _plan() -> pd.DataFrame:
    return pd.DataFrame(
        [
            {
                "point_id": i,
                "op_id": 0,
                "speed_rpm": 2000.0,
                "torque_nm": 180.0,
                "soi_deg": soi,
                "vgt_pct": vgt,
                "stage": 0,
                "order": i,
            }
            for i, (soi, vgt) in enumerate(POINTS)
        ]
    )


class _Recorded(plant.executive.Plant):
    """The in-process plant, kept so the test can look at its ECU memory."""

    made: ClassVar[list[plant.executive.Plant]] = []

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        #: at every publish the ECU applied: (an override label enabled, SOI map)
        self.applied: list[tuple[bool, np.ndarray]] = []
        _Recorded.made.append(self)

    def _apply_memory(self) -> None:
        super()._apply_memory()
        ena, _val = self.ecu_memory.overrides()
        self.applied.append((bool(ena.any()), np.array(self.calibration.SOI_Main_KF.z)))


def _run(tmp, calibration: str) -> tuple[dict, Store, plant.executive.Plant]:
    extra = {"map": 'calibration = "xcp"\nxcp_factors = "map"'}
    text = TOML.replace("{plant}", extra.get(calibration, f'calibration = "{calibration}"'))
    camp = loads(text, source=f"{calibration}.toml")
    _Recorded.made = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plant.executive, "Plant", _Recorded)
        summary = run_campaign(
            bench_spec(camp, text), _plan(), tmp / f"{calibration}.db", progress=False
        )
    return summary, Store.open(tmp / f"{calibration}.db", readonly=True), _Recorded.made[-1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("xcp")
    out = {c: _run(tmp, c) for c in ("overrides", "xcp", "map")}
    yield out
    for _summary, store, _plant in out.values():
        store.close()


def test_xcp_run_gives_the_override_run_results(runs):
    """Lockstep and counter-based noise: the plant runs the same trajectory; DAQ carries
    float32, so the means agree to float32 precision."""
    (_, a, _), (sx, b, _) = runs["overrides"], runs["xcp"]
    ma, mb = a.measurements().set_index("point_id"), b.measurements().set_index("point_id")
    assert list(ma["status"]) == ["done", "infeasible", "infeasible"]
    assert list(mb["status"]) == list(ma["status"])
    assert list(mb["reason"]) == list(ma["reason"])
    for col in [*RESPONSES, "speed_rpm_meas", "torque_nm_meas", "soi_deg_meas", "vgt_pct_meas"]:
        np.testing.assert_allclose(mb[col], ma[col], rtol=2e-6, atol=1e-6, err_msg=col)
    for f in ("soi_deg", "vgt_pct"):
        np.testing.assert_allclose(mb[f"boundary_{f}"], ma[f"boundary_{f}"], rtol=1e-6)
    # the ECU ran the factor values the bench wrote into its labels
    assert mb.loc[0, "soi_deg_meas"] == pytest.approx(4.0, abs=1e-5)
    assert mb.loc[0, "vgt_pct_meas"] == pytest.approx(30.0, abs=1e-5)
    x = sx["xcp"]
    assert x["label_writes"] > 20 and x["daq_samples"] > 1000 and x["dto_dropped"] == 0
    assert set(RESPONSES) <= set(x["signals"])


def test_map_cells_of_the_operating_point_give_the_same_results(runs):
    """xcp_factors = "map": the SOI and VGT values go into the set-point map cells around the
    operating point, never into an override label; the ECU runs the same values."""
    (_, a, _), (sm, b, p) = runs["overrides"], runs["map"]
    ma, mb = a.measurements().set_index("point_id"), b.measurements().set_index("point_id")
    assert list(mb["status"]) == list(ma["status"]) and list(mb["reason"]) == list(ma["reason"])
    for col in [*RESPONSES, "soi_deg_meas", "vgt_pct_meas", "boundary_soi_deg"]:
        np.testing.assert_allclose(mb[col], ma[col], rtol=2e-6, atol=1e-6, err_msg=col)
    assert p.applied and not any(on for on, _z in p.applied)  # no override label used
    base = baseline_calibration("pc-2.0").SOI_Main_KF
    written = [z for _on, z in p.applied if not np.array_equal(z, base.z)]
    assert written, "the SOI map was never written"
    # at the measured point (4 deg) the cells around 2000 rpm / 180 Nm held 4.0 and only those
    at4 = [z for z in written if np.isclose(z, 4.0).any()]
    diff = np.argwhere(at4[-1] != base.z)
    ix, iy = np.unique(diff[:, 1]), np.unique(diff[:, 0])
    assert base.x[ix.min()] <= 2000.0 <= base.x[ix.max()] and len(ix) <= 3
    assert base.y[iy.min()] <= 180.0 <= base.y[iy.max()] and len(iy) <= 3
    np.testing.assert_array_equal(at4[-1][diff[:, 0], diff[:, 1]], 4.0)
    assert sm["xcp"]["restored"] is True
    np.testing.assert_array_equal(p.calibration.SOI_Main_KF.z, base.z)  # maps as found


def test_limits_behave_as_with_the_override_commands(runs):
    (_, a, _), (_, b, _) = runs["overrides"], runs["xcp"]
    for pid in (1, 2):
        ea = a.limit_events(pid)[["signal", "level", "side", "kind"]]
        eb = b.limit_events(pid)[["signal", "level", "side", "kind"]]
        pd.testing.assert_frame_equal(eb.reset_index(drop=True), ea.reset_index(drop=True))
    trips = b.limit_events(1)
    assert ((trips["level"] == "soft") & (trips["kind"] == "trip")).sum() >= 1
    assert "pcp_bar:hard_high" in b.measurements().set_index("point_id").loc[2, "reason"]
    # after the hard trip the rail pressure came back below the level (labels written back)
    assert b.trace(2)["pcp_bar"].iloc[-5:].max() < 122.0


def test_the_ecu_memory_image_is_restored_after_the_run(runs):
    summary, _store, p = runs["xcp"]
    mem = p.ecu_memory
    assert mem.version > 20  # the labels were written (and published) during the run
    fresh = EcuMemory(p.calibration)
    assert mem.pages[0] == fresh.pages[0] and mem.pages[1] == fresh.pages[1]
    assert mem.image_checksum() == fresh.image_checksum()
    ena, _val = mem.overrides()
    assert not ena.any(), OVERRIDE_ENABLE
    x = summary["xcp"]
    assert x["restored"] is True and x["checksum_before"] == x["checksum_after"]
    # the override run never touched the labels
    assert runs["overrides"][2].ecu_memory.version == 0 and not runs["overrides"][2].applied


def test_daq_signals_cover_the_bench_and_the_responses():
    from bench.xcpsession import daq_signals

    camp = loads(TOML.replace("{plant}", 'calibration = "xcp"'))
    spec = bench_spec(camp)
    names = daq_signals(spec.settings, spec.plant.measure)
    assert names[:5] == ["speed_rpm", "torque_nm", "fuel_mg", "soi_deg", "vgt_pct"]
    assert {"t_exh_c", "pcp_bar", "nox_g_h"} <= set(names)
    assert len(names) == len(set(names)) and "time_s" not in names
    assert spec.plant.calibration == "xcp" and spec.plant.xcp is None
    assert math.isfinite(spec.plant.stream_hz)


# --------------------------------------------------------------------------- embedded, CLI
def test_embedded_plant_is_served_with_xcp_and_calibrated_through_it(tmp_path, capsys):
    """``calibrate bench run`` on calibrate/examples/small.toml with calibration = "xcp":
    the embedded plant server gets --xcp on a free loopback port, the fast clock runs."""
    import json
    from importlib import resources

    from calibrate.cli import main

    text = resources.files("calibrate").joinpath("examples/small.toml").read_text("utf-8")
    camp = tmp_path / "small_xcp.toml"
    camp.write_text(text.replace('clock = "fast"', 'clock = "fast"\ncalibration = "xcp"'))
    store = tmp_path / "s.db"
    args = ["bench", "run", str(camp), "--store", str(store), "--limit-points", "2", "--json"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ran_by_status"] == {"done": 2}
    x = out["xcp"]
    assert x["restored"] is True and x["dto_dropped"] == 0 and x["label_writes"] >= 2
    assert x["address"].startswith("127.0.0.1:") and out["plant"].startswith("udp://127.0.0.1:")
    with Store.open(store, readonly=True) as st:
        m = st.measurements().set_index("point_id").iloc[:2]
    for f in ("soi_deg", "egr_pct"):  # the ECU ran the values written into its labels
        np.testing.assert_allclose(m[f"{f}_meas"], m[f], atol=1e-4)
    assert (m["fuel_kg_h_sd"] > 0).all()  # measured (by DAQ) with the plant's noise


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_plant_without_xcp_is_a_clear_error_exit_2(tmp_path, capsys):
    from calibrate.cli import main
    from tests.plant.serve.conftest import served

    port = _free_udp_port()
    with served("lockstep") as (_srv, _plant, address):
        camp = tmp_path / "c.toml"
        camp.write_text(
            TOML.replace('address = "inproc://lockstep"', f'address = "{address}"').replace(
                "{plant}", f'clock = "lockstep"\ncalibration = "xcp"\nxcp = "127.0.0.1:{port}"'
            )
        )
        rc = main(["bench", "run", str(camp), "--store", str(tmp_path / "s.db")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"no XCP slave answers at 127.0.0.1:{port}" in err and "--xcp" in err


@pytest.mark.parametrize(
    ("plant", "message"),
    [
        ('calibration = "xcp"\naddress = "udp://127.0.0.1:9"', "needs xcp = 'HOST:PORT'"),
        ('xcp = "127.0.0.1:5555"', "only used with calibration = 'xcp'"),
        ('calibration = "xcp"\nxcp = "nonsense"', "must be HOST:PORT"),
        ('calibration = "telepathy"', "calibration"),
    ],
)
def test_bad_xcp_settings_are_refused_when_loading(plant, message, tmp_path, capsys):
    from calibrate.cli import main

    text = TOML.replace("{plant}", plant)
    if "udp://" in plant:
        text = text.replace('address = "inproc://lockstep"\n', "")
    camp = tmp_path / "c.toml"
    camp.write_text(text)
    assert main(["bench", "run", str(camp), "--store", str(tmp_path / "s.db")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "s.db").exists()


def test_calibration_xcp_refuses_workers(tmp_path):
    from plant.errors import ConfigError

    text = TOML.replace("{plant}", 'calibration = "xcp"')
    with pytest.raises(ConfigError, match="one plant"):
        run_campaign(bench_spec(loads(text), text), _plan(), tmp_path / "w.db", workers=2)
    assert not (tmp_path / "w.db").exists()  # refused before the store was made


def test_a_trip_during_a_point_recovers_and_restores_the_labels(tmp_path):
    """The plant goes to its safe state in the middle of a point (as on a watchdog trip):
    the point is retried after the bench reconnected both links, and the ECU's labels end
    as they were."""
    from bench.runner import CampaignRunner
    from bench.xcpsession import open_xcp_session
    from calibrate.benchspec import campaign_record

    text = TOML.replace("{plant}", 'calibration = "xcp"')
    camp = loads(text)
    spec = bench_spec(camp, text)
    plan = _plan().iloc[[0, 0]].assign(point_id=[0, 1], order=[0, 1], soi_deg=[4.0, 6.0])
    store = Store.create(tmp_path / "trip.db", campaign_record(camp, text), plan)
    _Recorded.made = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plant.executive, "Plant", _Recorded)
        with (
            store,
            open_xcp_session(spec.plant.address, spec.plant, spec.settings) as (session, _),
        ):
            p = _Recorded.made[-1]
            orig = store.mark_running
            tripped = []

            def mark(pid, sim=None):
                n = orig(pid, sim)
                if pid == 1 and not tripped:  # the bench has measured the plant by then
                    tripped.append(n)
                    session.client.step(200)  # into the point's approach ...
                    p.enter_safe_state()  # ... where the plant goes safe
                return n

            store.mark_running = mark
            CampaignRunner(spec.settings, store, session, progress=False).run()
            m = store.measurements().set_index("point_id")
            assert list(m["status"]) == ["done", "done"] and list(m["attempts"]) == [1, 2]
            assert session.reconnects >= 1
    assert session.restored is True
    assert p.ecu_memory.pages[0] == EcuMemory(p.calibration).pages[0]


def test_map_cells_refuse_the_fuel_hold():
    from plant.errors import ConfigError

    text = TOML.replace("{plant}", 'calibration = "xcp"\nxcp_factors = "map"')
    with pytest.raises(ConfigError, match="fuel_mg has no set-point map"):
        loads(text.replace("[bench]\n", '[bench]\nhold = "fuel"\n'))
