"""HIL rig: the controller in this process at its own period, the engine served by
``python -m plant serve`` in another, talking over the plant link (UDP, loopback).

As on the papers' rigs (PC/104 ECU <-> engine PC), nothing synchronises the two sides but
the clock: the engine runs paced in real time (``realtime`` clock, absolute deadlines, late
steps caught up and counted), streams its outputs in its own layout and applies the
set-points it receives by input name (:meth:`plant.link.client.PlantClient.set_values`); the
controller ticks against its own deadlines, reads the newest sample and sends its commands.
The link's watchdog (fed by the client's heartbeats) puts the plant into its safe state if
the controller goes silent.
"""

from __future__ import annotations

import json
import math
import os
import select
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from plant.errors import PlantError

#: Longest the engine process may take to trim and start listening (s).
START_TIMEOUT_S = 90.0


@dataclass
class HilResult:
    """Trace of a HIL run (one row per controller tick) and both sides' statistics."""

    rows: list[dict[str, float]]
    engine: dict[str, Any]
    overrun_count: int
    wall_s: float


def start_engine(
    model: str,
    *,
    params: Mapping[str, float] | None = None,
    stream_hz: float = 500.0,
    watchdog_ms: float = 500.0,
) -> tuple[subprocess.Popen, str]:
    """Start ``python -m plant serve`` for ``model`` on a free loopback port.

    Returns
    -------
    (Popen, str)
        The process and its address ``udp://127.0.0.1:PORT``.

    Raises
    ------
    PlantError
        The engine did not start listening within :data:`START_TIMEOUT_S` (the message
        carries the end of its error output, e.g. an unknown parameter).
    """
    cmd = [sys.executable, "-m", "plant", "serve", "--model", model, "--udp", "127.0.0.1:0"]
    cmd += ["--clock", "realtime", "--stream-hz", str(stream_hz)]
    cmd += ["--watchdog-ms", str(watchdog_ms), "--json"]
    for k, v in (params or {}).items():
        cmd += ["--param", f"{k}={v}"]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (os.getcwd(), env.get("PYTHONPATH")) if p)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    end = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < end and proc.poll() is None:
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if r:
            line = proc.stdout.readline()
            if line.startswith("listening udp://"):
                return proc, line.split()[1]
    err = ""
    if proc.poll() is None:
        proc.kill()
    try:
        _, err = proc.communicate(timeout=5)
    except subprocess.TimeoutExpired:  # pragma: no cover
        proc.kill()
    last = (err or "").strip().splitlines()[-1:] or [""]
    raise PlantError(
        f"rig engine for {model!r} did not start (exit {proc.returncode}): {last[0][:300]}"
    )


def stop_engine(proc: subprocess.Popen) -> dict[str, Any]:
    """SIGTERM the engine and return its final statistics (``{}`` when it printed none)."""
    if proc.poll() is None:
        proc.terminate()
    try:
        out, _ = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate(timeout=5)
    for line in reversed((out or "").splitlines()):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                break
    return {}


def run_hil(
    model: str,
    controller: Callable[[float, dict[str, float]], dict[str, float]],
    *,
    period_s: float,
    duration_s: float,
    params: Mapping[str, float] | None = None,
) -> HilResult:
    """Tick ``controller(t, outputs) -> inputs`` every ``period_s`` (real time) against the
    engine served in its own process.

    The inputs the controller returns that the plant does not declare are kept in the trace
    only (e.g. the controller's own state for plots).
    """
    from plant.link.client import PlantClient

    proc, address = start_engine(model, params=params)
    try:
        # a loaded machine can stall the engine for a few hundred ms: allow 2 s before the
        # stream counts as lost (the sample ages are reported)
        with PlantClient.connect(address, timeout_s=2.0, stale_after_s=2.0) as client:
            inputs = set(client.info.get("setpoints") or ())
            client.arm()
            rows, overruns, wall = _tick_loop(client, controller, inputs, period_s, duration_s)
            client.disarm()
        stats = stop_engine(proc)
        return HilResult(rows, stats.get("statistics", stats), overruns, wall)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def _tick_loop(client, controller, inputs, period_s, duration_s):
    """The controller's periodic task: sample, compute, send; absolute deadlines."""
    n_ticks = math.floor(duration_s / period_s + 1e-9)
    wall_period = period_s
    first = client.latest()
    t_plant0 = first.time_s
    rows: list[dict[str, float]] = []
    overruns = 0
    t0 = time.monotonic()
    for k in range(n_ticks + 1):
        deadline = t0 + k * wall_period
        now = time.monotonic()
        if now < deadline:
            time.sleep(deadline - now)
        elif now - deadline > 0.5 * wall_period:
            overruns += 1
        m = client.latest()
        y = dict(m.values)
        cmd = controller(k * period_s, y)
        client.set_values({n: v for n, v in cmd.items() if n in inputs}, wait=False)
        row = {"time_s": k * period_s, "meas_time_s": m.time_s - t_plant0, "safe": float(m.safe)}
        row.update(y)
        row.update(cmd)
        rows.append(row)
    return rows, overruns, time.monotonic() - t0
