"""The seed loop's HIL run over the plant link: the plant side served, the EEC a client.

The plant side of the speed loop (LVDT loop, fuel actuator, engine, speed-sensor chain and
the two DAQ sample-and-holds, :func:`plant.fmu.speedloop.build` with ``plant_side``) is
wrapped by :class:`ServedLoop` in the face :class:`plant.link.server.PlantServer` serves a
plant with: its own stream layout (:attr:`ServedLoop.STREAM`) and set-points by name
(:attr:`ServedLoop.SETPOINTS`), the watchdog's safe state, reset. :func:`simulate_link`
serves it on a loopback UDP port in the ``lockstep`` clock and starts the EEC as a separate
process, ``python -m plant.fmu.hil udp://127.0.0.1:PORT --stop-s S`` (:func:`main`): a
:class:`plant.link.client.PlantClient` that runs the test profile (the lever input of the
EEC) and the PI speed law, and per 5 ms frame sends one STEP of five 1 ms base steps
carrying its LVDT demand, and reads the DAQ speed from the STEP reply.

The exchange keeps the in-process HIL loop's timing exactly: the EEC samples at the start of
a frame with the speed the DAQ held at the end of the previous one, its demand is applied
before the frame's first base step (the DAQ samples it there), and the EEC's reference and
the profile ride along as set-points so the plant side records the whole trace. Before the
first reply the EEC has no reading (0 rpm, as the in-process loop at its start: the engine
is at rest). The watchdog works on simulation time: a controller that stops stepping stops
the plant; one that stops feeding it between steps trips it and the plant goes to its safe
state (the LVDT demand held at the EEC's minimum fuel position).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from plant.errors import ConfigError, PlantError
from plant.fmu import speedloop

log = logging.getLogger(__name__)

#: The EEC's minimum fuel position (speed-controller ``x_min_mm``): the safe LVDT demand.
SAFE_DEMAND_MM = 0.5
_PACKAGE_ROOT = Path(__file__).resolve().parents[2]


class ServedLoop:
    """The plant side of the HIL speed loop with the API the plant server steps.

    Parameters
    ----------
    fmus : bool
        Engine, actuator and sensor chain as FMUs (else native blocks).
    record : sequence of str
        Outputs of the loop to record every base step (``controller.*`` and ``profile.*``:
        the values the EEC sent).
    """

    #: Stream layout: the DAQ speed the EEC reads, and monitoring channels.
    STREAM = ("daq_n.y", "engine.n1_rpm", "actuator.lvdt_pos_mm", "actuator.wf_kg_s")
    #: Set-points: the LVDT demand (drives the DAQ's ``daq_x.u``), then values recorded only.
    SETPOINTS = (
        "controller.lvdt_dmd_mm",
        "controller.n1_ref_rpm",
        "profile.pla_deg",
        "profile.closed_loop",
    )

    def __init__(self, *, fmus: bool = True, record: Sequence[str] = speedloop.RECORD) -> None:
        self.dt_s = speedloop.STEP_S
        self.model = "fmi-speed-loop"
        self.stream_signals: tuple[str, ...] = self.STREAM
        self.setpoint_names: tuple[str, ...] = self.SETPOINTS
        self.signal_ranges: dict[str, tuple[float, float]] = {
            "engine.n1_rpm": (0.0, 4000.0),
            "actuator.lvdt_pos_mm": (0.0, 20.0),
        }
        self.fmus = fmus
        self.record = list(dict.fromkeys([*record, "daq_x.y"]))
        self.master = None
        self._open()

    def _open(self) -> None:
        from plant.fmu.catalog import make_block

        master = speedloop.build(hil=True, fmus=self.fmus, plant_side=True)
        starts = {
            f"{b.name}.{p.name}": p.start
            for b in (
                make_block("speed-controller", "controller"),
                make_block("speed-profile", "profile"),
            )
            for p in b.outputs
        }
        self.sent = {n: float(starts[n]) for n in self.SETPOINTS}
        master.set("daq_x.u", self.sent["controller.lvdt_dmd_mm"])
        master.start()
        self.master = master
        self._safe = False
        self._cols: list[tuple[bool, Any]] = []
        for n in self.record:
            if n in self.sent:
                self._cols.append((True, n))
            else:
                self._cols.append((False, master.index[n] if n in master.index else master._bad(n)))
        self._rows: list[list[float]] = []
        self._row()

    def _row(self) -> None:
        vals, sent = self.master.values, self.sent
        self._rows.append(
            [self.master.time_s, *(sent[i] if echo else vals[i] for echo, i in self._cols)]
        )

    # -- what the server calls -----------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self.master.time_s

    @property
    def safe(self) -> bool:
        return self._safe

    def measured(self) -> dict[str, float]:
        out = {n: self.master.get(n) for n in self.STREAM}
        out["time_s"] = self.master.time_s
        return out

    def step(self, n: int = 1) -> dict[str, float]:
        for _ in range(int(n)):
            self.master.step()
            self._row()
        return self.measured()

    def set_inputs(
        self, *, overrides: Mapping[str, float] | None = None, **others: Any
    ) -> dict[str, list[str]]:
        """Apply the EEC's set-points (by name); in the safe state the demand is held."""
        ignored = sorted(k for k, v in others.items() if v not in (None, False))
        vals = dict(overrides or {})
        self.sent.update({k: float(v) for k, v in vals.items()})
        if "controller.lvdt_dmd_mm" in vals:
            if self._safe:
                ignored.append("controller.lvdt_dmd_mm")
            else:
                self.master.set("daq_x.u", float(vals["controller.lvdt_dmd_mm"]))
        return {"clamped": [], "ignored": ignored}

    def enter_safe_state(self, fuel_ramp_s: float = 0.5) -> None:
        """LVDT demand to the minimum fuel position, held until armed again."""
        self._safe = True
        self.master.set("daq_x.u", SAFE_DEMAND_MM)

    def clear_safe_state(self) -> None:
        self._safe = False

    def reset(self, state: object = None) -> None:
        """Start the loop again from rest (``state`` snapshots are not supported)."""
        if state is not None:
            raise ConfigError("the speed loop cannot restore snapshots", key="state")
        self.close()
        self._open()

    def close(self) -> None:
        if self.master is not None:
            self.master.close()
            self.master = None

    # -- results -------------------------------------------------------------------------
    def trace(self) -> dict[str, np.ndarray]:
        """The recorded trace (``time_s`` and the ``record`` names, ``lvdt.x_dmd_mm``)."""
        arr = np.array(self._rows)
        out = {"time_s": arr[:, 0], **{n: arr[:, 1 + j] for j, n in enumerate(self.record)}}
        out["lvdt.x_dmd_mm"] = out["daq_x.y"]
        return out


def simulate_link(
    stop_s: float = speedloop.STOP_S,
    record: Sequence[str] = speedloop.RECORD,
    *,
    fmus: bool = True,
    profile: Mapping[str, float] | None = None,
    time_limit_s: float | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The HIL run: the plant side served over UDP (loopback, lockstep), the EEC a separate
    process. Returns the trace and the link figures (frames, round trip, server counters).

    Raises
    ------
    PlantError
        The controller process failed or did not finish within ``time_limit_s`` (default
        60 s plus 4 ms of wall time per frame); it is then killed.
    """
    from plant.link.server import PlantServer, ServerConfig
    from plant.link.transport_udp import UdpServerTransport

    frames = round(stop_s / speedloop.FRAME_S)
    limit = 60.0 + 4e-3 * frames if time_limit_s is None else float(time_limit_s)
    served = ServedLoop(fmus=fmus, record=record)
    transport = UdpServerTransport("127.0.0.1", 0)
    server = PlantServer(
        served, [transport], ServerConfig(clock="lockstep", model="fmi-speed-loop", part="engine")
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(_PACKAGE_ROOT), env.get("PYTHONPATH", "")) if p
    )
    try:
        server.start()
        cmd = [sys.executable, "-m", "plant.fmu.hil", transport.address, "--stop-s", repr(stop_s)]
        if profile:
            cmd += ["--profile", json.dumps(dict(profile))]
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=limit, env=env)
        except subprocess.TimeoutExpired:
            raise PlantError(
                f"HIL controller process did not finish within {limit:g} s (killed)"
            ) from None
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            tail = (proc.stderr or "").strip().splitlines()[-3:]
            raise PlantError(
                f"HIL controller process failed (exit {proc.returncode}): " + " | ".join(tail)
            )
        link = json.loads(proc.stdout.strip().splitlines()[-1])
        status = server.status()
        link.update(
            {
                "address": transport.address,
                "wall_s": wall,
                "server_steps": status["stats"]["steps"],
                "watchdog_trips": status["watchdog"]["trips"],
            }
        )
        return served.trace(), link
    finally:
        try:
            server.stop()
        finally:
            served.close()


# ------------------------------------------------------------------------------ both runs
def run(
    *,
    hil: bool = False,
    fmus: bool = True,
    faithful: bool = False,
    stop_s: float = speedloop.STOP_S,
) -> dict[str, Any]:
    """The all-digital run (and with ``hil`` the HIL run and their difference)."""
    import time

    t0 = time.perf_counter()
    digital = speedloop.simulate(stop_s, fmus=fmus, faithful=faithful)
    wall = {"all_digital_s": time.perf_counter() - t0}
    result: dict[str, Any] = {
        "all_digital": speedloop.figures(digital),
        "traces": {"all_digital": digital},
    }
    if hil:
        t0 = time.perf_counter()
        h, link = simulate_link(stop_s, fmus=fmus)
        wall["hil_s"] = time.perf_counter() - t0
        result["hil"] = speedloop.figures(h, digital)
        result["traces"]["hil"] = h
        result["link"] = link
    result["wall_s"] = wall
    return result


# ------------------------------------------------------------------------------ EEC process
def _percentiles(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1e6
    if not a.size:
        nan = float("nan")
        return {"mean_us": nan, "p50_us": nan, "p99_us": nan, "max_us": nan}
    return {
        "mean_us": float(a.mean()),
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
    }


def run_eec(address: str, stop_s: float, profile: Mapping[str, float] | None = None) -> dict:
    """The EEC as a client of the plant at ``address``: profile + PI speed law, one STEP per
    frame until ``stop_s``; returns the link figures."""
    from plant.fmu.catalog import make_block
    from plant.link.client import PlantClient

    h, frame = speedloop.STEP_S, speedloop.FRAME_S
    every = round(frame / h)
    frames = round(stop_s / frame)
    if frames < 1 or abs(frames * frame - stop_s) > 1e-9:
        raise ConfigError(f"--stop-s {stop_s:g}: must be a whole number of 5 ms frames")
    prof = make_block("speed-profile", "profile", **dict(profile or {}))
    ctrl = make_block("speed-controller", "controller")
    prof.start(0.0, h)
    n1_meas = 0.0  # no DAQ reading before the first frame
    ctrl.start(0.0, h, {**prof.y, "n1_meas_rpm": n1_meas})
    rtt: list[float] = []
    client = PlantClient.connect(address, timeout_s=5.0, auto_heartbeat=False)
    try:
        client.arm()
        t_loop = time.perf_counter()
        for _ in range(frames):
            for i in range(every):  # the EEC's own 1 ms ticks; it samples on the first
                prof.do_step()
                ctrl.set({**prof.y, "n1_meas_rpm": n1_meas})
                ctrl.do_step()
                if i == 0:
                    sent = {
                        "controller.lvdt_dmd_mm": ctrl.y["lvdt_dmd_mm"],
                        "controller.n1_ref_rpm": ctrl.y["n1_ref_rpm"],
                        "profile.pla_deg": prof.y["pla_deg"],
                        "profile.closed_loop": prof.y["closed_loop"],
                    }
            t0 = time.perf_counter()
            m = client.step(every, values=sent)
            rtt.append(time.perf_counter() - t0)
            n1_meas = m.values["daq_n.y"]
        loop_s = time.perf_counter() - t_loop
        client.disarm()
    finally:
        client.close()
    return {"frames": frames, "loop_s": loop_s, "round_trip": _percentiles(rtt)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m plant.fmu.hil", description="the seed loop's EEC as a plant-link client"
    )
    ap.add_argument("address", help="udp://HOST:PORT of the served plant side")
    ap.add_argument("--stop-s", type=float, default=speedloop.STOP_S)
    ap.add_argument("--profile", default="{}", help="speed-profile parameters (JSON object)")
    args = ap.parse_args(argv)
    try:
        profile = json.loads(args.profile)
        if not isinstance(profile, dict):
            raise ConfigError("--profile must be a JSON object", key="--profile")
        out = run_eec(args.address, args.stop_s, profile)
    except (ConfigError, json.JSONDecodeError) as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    sys.stdout.write(json.dumps(out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
