"""Clocks: lateness statistics, overrun counting, absolute deadlines, fast-clock cap."""

from __future__ import annotations

import time

import pytest

from plant.errors import UnknownNameError
from plant.link.pacing import FastClock, LatencyStats, RealtimeClock, make_clock

pytestmark = pytest.mark.timeout(120)


def test_latency_stats_percentiles():
    s = LatencyStats()
    for us in range(1, 101):
        s.add(us * 1e-6)
    out = s.summary()
    assert out["count"] == 100
    assert 49 <= out["p50_us"] <= 51
    assert 98 <= out["p99_us"] <= 100
    assert out["max_us"] == pytest.approx(100.0)
    s.add(0.5)  # beyond the histogram: max stays exact
    assert s.summary()["max_us"] == pytest.approx(5e5)


def test_realtime_absolute_deadlines_and_overruns():
    clk = RealtimeClock(2e-3, spin_s=3e-4)
    clk.start()
    t0 = time.perf_counter()
    for k in range(50):
        clk.wait()
        if k == 20:
            time.sleep(7e-3)  # one stall of 3.5 periods -> the next start is an overrun
    elapsed = time.perf_counter() - t0
    # absolute deadlines: 50 ticks end at deadline 49 (98 ms), the stall is caught up
    assert 0.095 < elapsed < 0.2
    assert clk.overruns >= 1
    assert clk.ticks == 50
    st = clk.stats()
    assert st["lateness"]["count"] == 50 and st["lateness"]["max_us"] > 2000


def test_realtime_resync_after_long_stall():
    clk = RealtimeClock(1e-3, resync_periods=5)
    clk.start()
    clk.wait()
    time.sleep(0.02)
    clk.wait()
    assert clk.resyncs == 1
    t = time.perf_counter()
    clk.wait()
    assert time.perf_counter() - t > 5e-4  # no burst through the backlog


def test_idle_callback_gets_the_waiting_time():
    seen = []
    clk = RealtimeClock(5e-3, spin_s=1e-3)
    clk.start()
    clk.wait()
    clk.wait(idle=lambda t: (seen.append(t), time.sleep(t)))
    assert seen and all(0 < t <= 5e-3 for t in seen)


def test_fast_clock_caps_speedup():
    clk = FastClock(1e-3, max_speedup=20.0)
    clk.start()
    t0 = time.perf_counter()
    for _ in range(10):
        clk.wait(10)  # chunks of 10 steps = 10 ms sim each
    wall = time.perf_counter() - t0
    sim = 0.09  # 9 full chunks have elapsed when the 10th starts
    assert wall >= sim / 20.0 * 0.95
    uncapped = FastClock(1e-3, max_speedup=0)
    t0 = time.perf_counter()
    for _ in range(1000):
        uncapped.wait(10)
    assert time.perf_counter() - t0 < 0.05


def test_make_clock_unknown():
    with pytest.raises(UnknownNameError, match="realtime"):
        make_clock("warp", 1e-3)


def test_fast_clock_does_not_catch_up_after_a_stall():
    clk = FastClock(1e-3, max_speedup=10.0)  # a 10-step chunk = 1 ms wall
    calls = []
    clk.start()
    clk.wait(10)
    time.sleep(0.05)  # 50 chunks' worth of wall time lost
    t0 = time.perf_counter()
    for _ in range(5):
        clk.wait(10, idle=lambda t: (calls.append(t), time.sleep(t)))
    # no burst: the 5 chunks after the stall still take >= 4 chunk periods of wall time
    assert time.perf_counter() - t0 >= 0.004 * 0.9
    assert calls  # commands are received between chunks
