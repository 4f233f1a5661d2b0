"""Controller and monitor methods the executor uses instead of reaching into their fields."""

from __future__ import annotations

import math

import pytest

from bench.control import HoldSettings, OperatingPointController
from bench.limits import LimitEvent, LimitMonitor, LimitSpec


def _saturated_controller() -> OperatingPointController:
    ctrl = OperatingPointController(["soi_deg"], HoldSettings(torque_tol_nm=2.0))
    ctrl.initialise({"speed_rpm": 1500.0, "torque_nm": 0.0})
    ctrl.set_operating_point(1500.0, 80.0)
    t = 0.0
    while t < 5.0:  # the torque never comes: the trim winds up to its limit
        ctrl.update(t, {"speed_rpm": 1500.0, "torque_nm": 40.0})
        t += 0.05
    return ctrl


def test_torque_saturation_and_hold_violation():
    ctrl = _saturated_controller()
    since = ctrl.saturated_since
    assert since is not None and ctrl.saturated_for(6.0) == pytest.approx(6.0 - since)
    side, value, threshold = ctrl.hold_violation({"torque_nm": 40.0})
    assert (side, value, threshold) == ("low", 40.0, 78.0)  # below target - tolerance
    assert ctrl.hold_violation({"torque_nm": 90.0}) == ("high", 90.0, 82.0)
    ctrl.clear_saturation()
    assert ctrl.saturated_for(6.0) == 0.0


def test_quick_torque_restores_the_rate_even_on_error():
    ctrl = _saturated_controller()
    rate = ctrl.torque.rate
    with ctrl.quick_torque(4.0):
        assert ctrl.torque.rate == 4.0 * rate
    assert ctrl.torque.rate == rate
    with pytest.raises(RuntimeError), ctrl.quick_torque(4.0):
        raise RuntimeError("link lost on the way to the safe point")
    assert ctrl.torque.rate == rate


def test_monitor_note_and_max_beyond_per_period():
    mon = LimitMonitor([LimitSpec("t_exh_c", "soft", "high", 700.0, persistence_s=0.5)])
    for k in range(4):
        mon.update(0.1 * k, {"t_exh_c": 710.0})
    ev = LimitEvent(0.4, "torque_nm", "soft", "low", 40.0, 78.0)
    mon.note(ev)
    assert mon.events[-1] is ev
    first = mon.take_max_beyond()
    assert first == {"t_exh_c:soft_high": pytest.approx(0.3)}
    assert mon.take_max_beyond() == {}  # the next point starts at zero
    assert not math.isnan(mon.max_beyond_s["t_exh_c:soft_high"])
