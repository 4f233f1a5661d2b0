"""Limit monitor (persistence, latching, hysteresis) and the approach search."""

from __future__ import annotations

import pytest

from bench.limits import ApproachSearch, LimitMonitor, LimitSpec
from calibrate.benchspec import limit_specs
from calibrate.campaign import Limit
from plant.errors import ConfigError


def _feed(mon, times, values, signal="t_exh_c"):
    out = []
    for t, v in zip(times, values, strict=True):
        out += mon.update(t, {signal: v})
    return out


def test_persistence_debounces_short_spikes():
    mon = LimitMonitor([LimitSpec("t_exh_c", "soft", "high", 700.0, persistence_s=0.2)])
    times = [i * 0.01 for i in range(100)]
    vals = [710.0 if 10 <= i < 25 else 650.0 for i in range(100)]  # 0.15 s beyond
    assert _feed(mon, times, vals) == []
    assert mon.latched() == []
    assert mon.max_beyond_s["t_exh_c:soft_high"] == pytest.approx(0.14, abs=1e-9)


def test_trip_after_persistence_is_latched_and_logged():
    mon = LimitMonitor(
        [LimitSpec("t_exh_c", "soft", "high", 700.0, persistence_s=0.2, hysteresis=10.0)]
    )
    times = [i * 0.01 for i in range(100)]
    vals = [720.0 if 10 <= i < 50 else 650.0 for i in range(100)]
    ev = _feed(mon, times, vals)
    assert len(ev) == 1
    assert ev[0].time_s == pytest.approx(0.30)
    assert ev[0].value == 720.0 and ev[0].level == "soft" and ev[0].side == "high"
    # still latched after the channel came back: latch needs an explicit reset
    assert [s.key for s in mon.latched()] == ["t_exh_c:soft_high"]
    assert mon.worst() == "soft"
    assert mon.reset(1.0)
    assert mon.latched() == []
    assert [e.kind for e in mon.events] == ["trip", "reset"]


def test_hysteresis_blocks_reset_and_keeps_persistence_running():
    mon = LimitMonitor(
        [LimitSpec("pcp_bar", "hard", "high", 180.0, persistence_s=0.1, hysteresis=5.0)]
    )
    # noisy around the level: 181, 177 alternate; 177 is not back inside by 5 bar
    times = [i * 0.01 for i in range(30)]
    vals = [181.0 if i % 2 else 177.0 for i in range(30)]
    ev = _feed(mon, times, vals, "pcp_bar")
    assert len(ev) == 1  # chatter does not reset the persistence timer
    assert not mon.reset(0.3)  # 177 > 175: not recovered
    mon.update(0.31, {"pcp_bar": 174.0})
    assert mon.reset(0.31)


def test_low_side_and_ordering_of_worst():
    mon = LimitMonitor(
        [
            LimitSpec("lambda", "warn", "low", 1.3, 0.0),
            LimitSpec("lambda", "hard", "low", 1.05, 0.0),
        ]
    )
    mon.update(0.0, {"lambda": 1.2})
    assert mon.worst() == "warn"
    mon.update(0.01, {"lambda": 1.0})
    assert mon.worst() == "hard"
    assert {s.level for s in mon.latched()} == {"warn", "hard"}


def test_limit_specs_expand_levels():
    lim = Limit(
        signal="t_exh_c",
        warn_high=650,
        soft_high=700,
        hard_high=750,
        persistence_s=0.3,
        hysteresis=5,
    )
    specs = limit_specs([lim])
    assert [(s.level, s.threshold) for s in specs] == [("warn", 650), ("soft", 700), ("hard", 750)]
    assert all(s.persistence_s == 0.3 and s.hysteresis == 5 for s in specs)


def test_monitor_refuses_bad_spec():
    with pytest.raises(ConfigError):
        LimitMonitor([LimitSpec("t_exh_c", "soft", "high", float("nan"))])


def test_approach_search_reaches_feasible_target():
    s = ApproachSearch({"a": 0.0}, {"a": 10.0}, first_step=0.5)
    assert s.next_setting() == {"a": 5.0}
    s.confirm_safe()
    assert s.next_setting() == {"a": 10.0}
    s.confirm_safe()
    assert s.at_target and s.next_setting() is None and s.boundary == {"a": 10.0}


def test_approach_search_steps_back_with_smaller_steps_and_finds_boundary():
    # true limit at a = 7.3: everything above violates
    s = ApproachSearch(
        {"a": 0.0, "b": 0.0}, {"a": 10.0, "b": -10.0}, first_step=0.5, max_attempts=4
    )
    visited = []
    while not s.exhausted and not s.at_target:
        setting = s.next_setting()
        visited.append(setting["a"])
        if setting["a"] > 7.3:
            back = s.violation()
            assert back["a"] <= 7.3
        else:
            s.confirm_safe()
    assert s.exhausted and not s.at_target
    assert 5.0 <= s.boundary["a"] <= 7.3
    assert s.boundary["b"] == -s.boundary["a"]
    # steps shrink after each violation
    assert visited[:2] == [5.0, 10.0]
    assert visited[2] == pytest.approx(7.5)
    assert s.boundary["a"] == pytest.approx(6.875)


def test_approach_search_bad_input():
    with pytest.raises(ConfigError):
        ApproachSearch({"a": 0}, {"b": 1})
    with pytest.raises(ConfigError):
        ApproachSearch({"a": 0}, {"a": 1}, first_step=0)
