"""The ECU memory image: fixed addresses, pages, consistent publishing to the running ECU."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from plant.ecu.ecu import baseline_calibration
from plant.ecu.labels import LABELS, Map
from plant.ecu.memory import (
    CAL_BASE,
    MEAS_BASE,
    REFERENCE_PAGE,
    EcuMemory,
    MemoryAccessError,
    MemoryLayout,
)
from plant.executive import Plant


@pytest.fixture(scope="module")
def cal():
    return baseline_calibration("pc-2.0")


def test_layout_places_every_label_and_shares_the_axes(cal):
    lay = MemoryLayout.for_calibration(cal)
    for spec in LABELS:
        assert spec.name in lay.by_name
    assert lay.by_name["SOI_Main_KF"].x_axis == "EngSpd_Ax"
    assert lay.by_name["SOI_Main_KF"].y_axis == "TrqDem_Ax"
    assert lay.by_name["PedalToTrq_KF"].y_axis == "AccPed_Ax"
    assert lay.by_name["FuelMax_KL"].x_axis == "EngSpd_Ax"
    assert lay.by_name["SOI_Main_KF"].shape == (14, 14)
    items = lay.cal_items
    assert items[0].address == CAL_BASE
    for a, b in itertools.pairwise(items):
        assert a.end <= b.address and b.address % 8 == 0
    assert lay.by_name["speed_rpm"].address == MEAS_BASE
    # the same structure gives the same addresses
    again = MemoryLayout.for_calibration(baseline_calibration("pc-2.0"))
    assert again.items == lay.items


def test_layout_gives_a_label_with_other_breakpoints_its_own_axis(cal):
    rail = cal.RailP_Set_KF
    other = Map(rail.x + 1.0, rail.y, rail.z, name="RailP_Set_KF")
    lay = MemoryLayout.for_calibration(cal.replace(RailP_Set_KF=other))
    assert lay.by_name["RailP_Set_KF"].x_axis == "RailP_Set_KF_X"
    assert lay.by_name["RailP_Set_KF"].y_axis == "TrqDem_Ax"
    assert lay.by_name["EGR_Pos_KF"].x_axis == "EngSpd_Ax"
    mem = EcuMemory(cal.replace(RailP_Set_KF=other))
    np.testing.assert_array_equal(mem.calibration.RailP_Set_KF.x, rail.x + 1.0)


def test_pages_round_trip_the_calibration_exactly(cal):
    mem = EcuMemory(cal)
    back = mem.layout.decode(mem.pages[0], cal.model)
    np.testing.assert_array_equal(back.SOI_Main_KF.z, cal.SOI_Main_KF.z)
    np.testing.assert_array_equal(back.TrqToFuel_KF.y, cal.TrqToFuel_KF.y)
    assert back.IdleSpd_Set == cal.IdleSpd_Set
    item = mem.layout.by_name["IdleSpd_Set"]
    assert np.frombuffer(mem.read(item.address, 8), "<f8")[0] == cal.IdleSpd_Set


def test_writes_reach_the_ecu_only_on_commit_and_bad_contents_are_restored(cal):
    mem = EcuMemory(cal)
    item = mem.layout.by_name["IdleSpd_Set"]
    mem.write(item.address, np.float64(820.0).tobytes())
    assert mem.calibration.IdleSpd_Set == cal.IdleSpd_Set and mem.version == 0
    assert mem.commit() and mem.version == 1
    assert mem.calibration.IdleSpd_Set == 820.0
    # a non-increasing axis and a NaN value are rejected, the rest of the commit applies
    ax = mem.layout.by_name["EngSpd_Ax"]
    before_ax = mem.read(ax.address, ax.size)
    mem.write(ax.address, np.zeros(2).tobytes())
    kp = mem.layout.by_name["IdleSpd_Kp"]
    mem.write(kp.address, np.float64(np.nan).tobytes())
    ki = mem.layout.by_name["IdleSpd_Ki"]
    mem.write(ki.address, np.float64(1.5).tobytes())
    mem.commit()
    assert mem.rejected == 2
    assert mem.read(ax.address, ax.size) == before_ax
    assert mem.calibration.IdleSpd_Kp == cal.IdleSpd_Kp
    assert mem.calibration.IdleSpd_Ki == 1.5


def test_reference_page_is_read_only_and_restores_by_copy(cal):
    mem = EcuMemory(cal)
    item = mem.layout.by_name["IdleSpd_Set"]
    mem.write(item.address, np.float64(900.0).tobytes())
    mem.commit()
    mem.set_pages(tool=REFERENCE_PAGE)
    assert np.frombuffer(mem.read(item.address, 8), "<f8")[0] == cal.IdleSpd_Set
    with pytest.raises(MemoryAccessError, match="write-protected"):
        mem.write(item.address, np.float64(1.0).tobytes())
    mem.set_pages(ecu=REFERENCE_PAGE)
    assert mem.calibration.IdleSpd_Set == cal.IdleSpd_Set
    mem.set_pages(ecu=0, tool=0)
    assert mem.calibration.IdleSpd_Set == 900.0
    mem.copy_page(REFERENCE_PAGE, 0)
    assert mem.calibration.IdleSpd_Set == cal.IdleSpd_Set
    with pytest.raises(MemoryAccessError, match="write-protected"):
        mem.copy_page(0, REFERENCE_PAGE)


@pytest.mark.parametrize(
    ("address", "size", "match"),
    [(0, 4, "outside"), (CAL_BASE - 1, 4, "outside"), (MEAS_BASE, 4, "read-only")],
)
def test_bad_accesses_are_refused(cal, address, size, match):
    mem = EcuMemory(cal)
    with pytest.raises(MemoryAccessError, match=match):
        mem.write(address, b"\0" * size)
    assert mem.image_checksum() == EcuMemory(cal).image_checksum()


def test_running_ecu_applies_a_map_write_at_its_next_task_like_a_cal_file(cal):
    """A map written into the image changes the plant exactly as the same map loaded at start."""
    new = Map(cal.SOI_Main_KF.x, cal.SOI_Main_KF.y, cal.SOI_Main_KF.z + 4.0, name="SOI_Main_KF")
    ref = Plant("pc-2.0", calibration=cal.replace(SOI_Main_KF=new), noise=False)
    live = Plant("pc-2.0", noise=False)
    soi0 = live.step(1)["soi_deg"]
    item = live.ecu_memory.layout.by_name["SOI_Main_KF"]
    live.ecu_memory.write(item.address, np.ascontiguousarray(new.z).tobytes())
    live.step(3)  # not committed: the ECU still runs the old map
    assert live.calibration.SOI_Main_KF is cal.SOI_Main_KF
    live.ecu_memory.commit()
    t_commit = live.time_s
    live.step(1)
    assert live.time_s == pytest.approx(t_commit + 1e-3)
    assert live.calibration.SOI_Main_KF is cal.SOI_Main_KF  # mid task period: not yet
    live.step(9)
    assert live.calibration.SOI_Main_KF is not cal.SOI_Main_KF
    assert live.step(20)["soi_deg"] == pytest.approx(soi0 + 4.0, abs=0.01)
    live.reset()
    ref.reset()
    live.set_inputs(dyno_mode="speed", dyno_value=2000.0, torque_demand_nm=150.0)
    ref.set_inputs(dyno_mode="speed", dyno_value=2000.0, torque_demand_nm=150.0)
    a, b = live.step(500), ref.step(500)
    assert a == b


def test_measurement_ram_holds_the_last_measured_values(cal):
    from plant import signals

    plant = Plant("pc-2.0", noise=False)
    meas = plant.step(5)
    mem = plant.ecu_memory
    for sig in signals.SIGNALS:
        item = mem.layout.by_name[sig.name]
        v = np.frombuffer(mem.read(item.address, 4), "<f4")[0]
        if sig.name in plant.channels:
            assert v == np.float32(meas[sig.name]), sig.name
        else:  # a signal this plant does not produce
            assert np.isnan(v), sig.name


def test_online_override_labels_set_a_factor_like_the_override_command(cal):
    plant = Plant("pc-2.0", noise=False)
    mem = plant.ecu_memory
    lay = mem.layout
    rail = lay.by_name["FacOvr_Rail"]
    ena = lay.by_name["FacOvr_Ena"]
    mem.write(rail.address, np.float64(1234.0).tobytes())
    mem.write(ena.address, np.array([0, 0, 1, 0, 0], dtype="<f8").tobytes())
    mem.commit()
    assert plant.step(20)["rail_bar"] == 1234.0
    assert plant.ecu_status["overrides"] == {"rail_bar": 1234.0}
    # an enable flag other than 0/1 is rejected and changes nothing
    mem.write(ena.address, np.array([0.5, 0, 1, 0, 0], dtype="<f8").tobytes())
    mem.commit()
    assert mem.rejected == 1
    assert plant.step(20)["rail_bar"] == 1234.0
    mem.write(ena.address, bytes(40))
    mem.commit()
    assert plant.step(20)["rail_bar"] != 1234.0
    assert plant.ecu_status["overrides"] == {}
