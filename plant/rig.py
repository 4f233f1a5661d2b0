"""HIL rig for a family plant whose controller runs in another process (the turbines).

The engine process (``python -m plant.rig --model turbojet ...``) runs a
:class:`plant.family.PlantModel` paced against the wall clock (``speedup`` x real time) at
its base step, streams its outputs and applies the inputs it receives; the controller
process (:func:`run_hil`) ticks at its own period against its own clock, reads the newest
measurement, sends its commands. Nothing synchronises the two but the start: as on the
paper's rigs (PC/104 ECU <-> engine PC), the I/O adds whatever delay the link and the
schedulers give.

Wire: every datagram is a frame of :mod:`plant.link.protocol` (data id, counter, length,
CRC-32; checked by :func:`plant.link.protocol.decode_frame`), counters classified by
:class:`plant.link.protocol.SequenceChecker`. Payloads (big endian), per plant layout::

    HELLO        (controller -> engine) layout id of the inputs (u32), of the outputs (u32)
    REPLY        (engine -> controller) 0 = layouts match | JSON {"error": ...}
    SETPOINT     layout id (u32) | n (u16) | n x f64 inputs in declared order (NaN = unchanged)
    MEASUREMENT  layout id (u32) | time_s (f64) | step (u64) | safe (u8) | n (u16) | n x f64
    DISARM       stop: the engine replies with its statistics (JSON) and exits

The layout id is the CRC-32 of the comma-joined signal names (inputs or outputs), so a
controller built for another plant is refused rather than mislabelled. The engine's
watchdog puts the plant into its safe state when no set-point arrives for ``watchdog_s``.

This is the plant link for plants outside the car diesel's fixed signal dictionary until the
generic server of the plant-interface issue serves any family plant; it reuses the frame
codec and the sequence checker of :mod:`plant.link.protocol` and adds only the per-plant payloads.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import select
import socket
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from plant.errors import ConfigError, FrameError, PlantError, TransportError, TransportTimeout
from plant.link import protocol as P

log = logging.getLogger(__name__)

_HELLO = struct.Struct("!II")
_SP_HEAD = struct.Struct("!IH")
_MEAS_HEAD = struct.Struct("!IdQBH")


def layout_id(names: Sequence[str]) -> int:
    """CRC-32 of the comma-joined names."""
    return zlib.crc32(",".join(names).encode())


# ----------------------------------------------------------------------------- pure codec
def encode_setpoint(lid: int, values: Sequence[float]) -> bytes:
    """SETPOINT payload."""
    return _SP_HEAD.pack(lid, len(values)) + struct.pack(f"!{len(values)}d", *values)


def decode_setpoint(payload: bytes, lid: int, n: int) -> tuple[float, ...]:
    """Values of a SETPOINT payload for the layout ``lid`` with ``n`` inputs."""
    if len(payload) < _SP_HEAD.size:
        raise FrameError("payload", "set-point payload shorter than its header")
    got, k = _SP_HEAD.unpack_from(payload, 0)
    if got != lid or k != n:
        raise FrameError("layout", f"set-point layout 0x{got:08x}/{k}, expected 0x{lid:08x}/{n}")
    if len(payload) != _SP_HEAD.size + 8 * n:
        raise FrameError("payload", f"set-point payload of {len(payload)} bytes for {n} values")
    return struct.unpack_from(f"!{n}d", payload, _SP_HEAD.size)


def encode_measurement(lid: int, t: float, step: int, safe: bool, values: Sequence[float]) -> bytes:
    """MEASUREMENT payload."""
    head = _MEAS_HEAD.pack(lid, t, step, 1 if safe else 0, len(values))
    return head + struct.pack(f"!{len(values)}d", *values)


def decode_measurement(payload: bytes, lid: int, n: int) -> tuple[float, int, bool, tuple]:
    """(time_s, step, safe, values) of a MEASUREMENT payload."""
    if len(payload) < _MEAS_HEAD.size:
        raise FrameError("payload", "measurement payload shorter than its header")
    got, t, step, safe, k = _MEAS_HEAD.unpack_from(payload, 0)
    if got != lid or k != n:
        raise FrameError("layout", f"measurement layout 0x{got:08x}/{k}, expected 0x{lid:08x}/{n}")
    if len(payload) != _MEAS_HEAD.size + 8 * n:
        raise FrameError("payload", f"measurement payload of {len(payload)} bytes for {n} values")
    return t, step, bool(safe), struct.unpack_from(f"!{n}d", payload, _MEAS_HEAD.size)


# ----------------------------------------------------------------------------- engine side
@dataclass
class RigStats:
    """What the engine process counted."""

    steps: int = 0
    sim_time_s: float = 0.0
    frames_rx: int = 0
    frames_tx: int = 0
    bad_frames: dict[str, int] = field(default_factory=dict)
    sequence: dict[str, int] = field(default_factory=dict)
    max_lag_ms: float = 0.0
    overruns: int = 0
    watchdog_trips: int = 0


class RigServer:
    """Serve one family plant to one controller over UDP (engine side of the rig).

    Parameters
    ----------
    plant : PlantModel
        The plant, reset and ready.
    host, port : str, int
        Loopback address to bind (port 0 = a free port).
    speedup : float
        Simulated seconds per wall second.
    stream_hz : float
        Measurement rate in simulated time.
    watchdog_s : float
        Wall time without a set-point after which the plant enters its safe state.
    """

    def __init__(
        self,
        plant: Any,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        speedup: float = 1.0,
        stream_hz: float = 500.0,
        watchdog_s: float = 0.5,
    ) -> None:
        if not 0.01 <= speedup <= 100.0:
            raise ConfigError(f"rig speedup must be 0.01 .. 100, got {speedup}", key="speedup")
        if host not in ("127.0.0.1", "::1", "localhost"):
            raise ConfigError(f"rig: loopback only, not {host!r}", key="host")
        self.plant = plant
        self.speedup = float(speedup)
        self.stream_every = max(1, round(plant.model_rate_hz / stream_hz))
        self.watchdog_s = float(watchdog_s)
        self.inputs = [s.name for s in plant.inputs()]
        self.outputs = [s.name for s in plant.outputs()]
        self.lid_in, self.lid_out = layout_id(self.inputs), layout_id(self.outputs)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.address = self.sock.getsockname()
        self.stats = RigStats()
        self._seq = P.SequenceChecker()
        self._counter = 0
        self._peer: Any = None

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()

    def _send(self, data_id: int, payload: bytes) -> None:
        self._counter += 1
        self.sock.sendto(P.encode_frame(data_id, payload, self._counter), self._peer)
        self.stats.frames_tx += 1

    def _receive(self, timeout: float) -> list[tuple[int, bytes]]:
        out = []
        r, _, _ = select.select([self.sock], [], [], max(timeout, 0.0))
        while r:
            data, peer = self.sock.recvfrom(65536)
            try:
                frame = P.decode_frame(data)
            except FrameError as exc:
                self.stats.bad_frames[exc.reason] = self.stats.bad_frames.get(exc.reason, 0) + 1
            else:
                if self._peer is None or frame.data_id == P.MsgId.HELLO:
                    self._peer = peer
                    self._seq.reset()
                if peer == self._peer and self._seq.classify(frame.counter).accepted:
                    self.stats.frames_rx += 1
                    out.append((frame.data_id, frame.payload))
            r, _, _ = select.select([self.sock], [], [], 0.0)
        return out

    def _handle(self, msgs: list[tuple[int, bytes]]) -> str | None:
        """Apply messages; returns "start", "stop" or None."""
        event = None
        for mid, payload in msgs:
            if mid == P.MsgId.HELLO:
                ok = len(payload) == _HELLO.size and _HELLO.unpack(payload) == (
                    self.lid_in,
                    self.lid_out,
                )
                body = {"model": self.plant.name, "inputs": self.inputs, "outputs": self.outputs}
                if not ok:
                    body["error"] = "layout mismatch: the controller was built for another plant"
                self._send(P.MsgId.REPLY, json.dumps(body).encode())
            elif mid == P.MsgId.SETPOINT:
                try:
                    vals = decode_setpoint(payload, self.lid_in, len(self.inputs))
                except FrameError as exc:
                    self.stats.bad_frames[exc.reason] = self.stats.bad_frames.get(exc.reason, 0) + 1
                    continue
                upd = {n: v for n, v in zip(self.inputs, vals, strict=True) if not math.isnan(v)}
                if upd:
                    self.plant.set(upd)
                self._last_sp = time.monotonic()
                event = event or "start"
            elif mid == P.MsgId.DISARM:
                return "stop"
        return event

    def _publish(self) -> None:
        y = self.plant.get()
        vals = [y[n] for n in self.outputs]
        payload = encode_measurement(
            self.lid_out, self.plant.time_s, self.stats.steps, self.plant.safe, vals
        )
        self._send(P.MsgId.MEASUREMENT, payload)

    def serve(self, max_wall_s: float = 600.0) -> RigStats:
        """Wait for the controller's first set-point, then run paced until DISARM."""
        t_give_up = time.monotonic() + max_wall_s
        rate = self.plant.model_rate_hz
        while True:  # handshake: until the first set-point
            if time.monotonic() > t_give_up:
                raise TransportTimeout("rig: no controller within the time limit")
            if self._handle(self._receive(0.05)) == "start":
                break
        t0 = time.monotonic()
        self._last_sp = t0
        tripped = False
        late = max(self.stream_every, round(0.005 * rate))
        while time.monotonic() < t_give_up:
            now = time.monotonic()
            target = int(self.speedup * (now - t0) * rate)
            lag = target - self.stats.steps
            if lag > 0:
                self.stats.max_lag_ms = max(self.stats.max_lag_ms, 1e3 * lag / rate)
                # an overrun: a stream period that starts more than 5 ms (simulated) late
                if lag > late and self.stats.steps % self.stream_every == 0:
                    self.stats.overruns += 1
                n = min(lag, self.stream_every - self.stats.steps % self.stream_every)
                self.plant.step(n / rate)
                self.stats.steps += n
                if self.stats.steps % self.stream_every == 0 and self._peer is not None:
                    self._publish()
                continue
            wait = (self.stats.steps + 1) / (rate * self.speedup) - (now - t0)
            ev = self._handle(self._receive(wait))
            if ev == "stop":
                break
            if not tripped and time.monotonic() - self._last_sp > self.watchdog_s:
                tripped = True
                self.stats.watchdog_trips += 1
                self.plant.safe_state()
                log.warning("rig watchdog: no set-point for %.0f ms", 1e3 * self.watchdog_s)
            elif tripped and time.monotonic() - self._last_sp < self.watchdog_s:
                tripped = False
        self.stats.sim_time_s = self.plant.time_s
        self.stats.sequence = dict(self._seq.counts)
        if self._peer is not None:
            self._send(P.MsgId.REPLY, json.dumps(self.stats.__dict__).encode())
        return self.stats


# ----------------------------------------------------------------------------- controller side
class RigClient:
    """The controller's end of the rig link.

    Parameters
    ----------
    host, port : str, int
        The engine's address.
    model : str
        The plant the controller is built for (refused when the engine serves another).
    inputs, outputs : sequence of str, optional
        The plant's declared inputs and outputs; by default taken from the engine's HELLO
        reply (then only the plant name is checked).
    """

    def __init__(
        self,
        host: str,
        port: int,
        model: str,
        inputs: Sequence[str] | None = None,
        outputs: Sequence[str] | None = None,
    ) -> None:
        self.model = model
        self.inputs, self.outputs = list(inputs or ()), list(outputs or ())
        self.lid_in, self.lid_out = layout_id(self.inputs), layout_id(self.outputs)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.connect((host, port))
        self._counter = 0
        self._seq = P.SequenceChecker()
        self.latest: tuple[float, int, bool, dict[str, float]] | None = None
        self.received = 0

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()

    def _send(self, data_id: int, payload: bytes) -> None:
        self._counter += 1
        self.sock.send(P.encode_frame(data_id, payload, self._counter))

    def _recv(self, timeout: float) -> tuple[int, bytes] | None:
        r, _, _ = select.select([self.sock], [], [], max(timeout, 0.0))
        if not r:
            return None
        frame = P.decode_frame(self.sock.recv(65536))
        if not self._seq.classify(frame.counter).accepted:
            return None
        return frame.data_id, frame.payload

    def _reply(self, timeout: float) -> dict[str, Any]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            got = self._recv(end - time.monotonic())
            if got is not None and got[0] == P.MsgId.REPLY:
                return json.loads(got[1])
            if got is not None and got[0] == P.MsgId.MEASUREMENT:
                self._take(got[1])
        raise TransportTimeout(f"rig: no reply within {timeout:g} s")

    def hello(self, timeout: float = 5.0) -> dict[str, Any]:
        """Open the session; raises when the engine serves another plant."""
        self._send(P.MsgId.HELLO, _HELLO.pack(self.lid_in, self.lid_out))
        body = self._reply(timeout)
        if body.get("model") != self.model:
            raise TransportError(f"rig: engine serves {body.get('model')!r}, not {self.model!r}")
        if "error" in body and self.inputs:
            raise TransportError(f"rig: {body['error']} (engine serves {body.get('model')})")
        if not self.inputs:
            self.inputs, self.outputs = list(body["inputs"]), list(body["outputs"])
            self.lid_in, self.lid_out = layout_id(self.inputs), layout_id(self.outputs)
        return body

    def send(self, values: Mapping[str, float]) -> None:
        """Send a set-point (inputs not given stay as they are)."""
        vals = [float(values.get(n, math.nan)) for n in self.inputs]
        self._send(P.MsgId.SETPOINT, encode_setpoint(self.lid_in, vals))

    def _take(self, payload: bytes) -> None:
        t, step, safe, vals = decode_measurement(payload, self.lid_out, len(self.outputs))
        self.latest = (t, step, safe, dict(zip(self.outputs, vals, strict=True)))
        self.received += 1

    def poll(self) -> None:
        """Drain the socket, keeping the newest measurement."""
        while True:
            got = self._recv(0.0)
            if got is None:
                return
            if got[0] == P.MsgId.MEASUREMENT:
                self._take(got[1])

    def wait_measurement(self, timeout: float) -> None:
        """Block until a first measurement arrived."""
        end = time.monotonic() + timeout
        while self.latest is None:
            if time.monotonic() > end:
                raise TransportTimeout(f"rig: no measurement within {timeout:g} s")
            got = self._recv(min(0.05, end - time.monotonic()))
            if got is not None and got[0] == P.MsgId.MEASUREMENT:
                self._take(got[1])

    def stop(self, timeout: float = 5.0) -> dict[str, Any]:
        """Stop the engine; returns its statistics."""
        self._send(P.MsgId.DISARM, b"")
        return self._reply(timeout)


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
    options: Mapping[str, Any] | None = None,
    speedup: float = 1.0,
    timeout_s: float = 60.0,
) -> tuple[subprocess.Popen, str, int]:
    """Start ``python -m plant.rig`` for ``model``; returns (process, host, port)."""
    cmd = [sys.executable, "-m", "plant.rig", "--model", model, "--speedup", str(speedup)]
    for k, v in (params or {}).items():
        cmd += ["--param", f"{k}={v}"]
    if options:
        cmd += ["--options", json.dumps(dict(options))]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (os.getcwd(), env.get("PYTHONPATH")) if p)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    end = time.monotonic() + timeout_s
    if proc.stdout is None:  # pragma: no cover - Popen with stdout=PIPE always has one
        raise PlantError("rig engine: no stdout pipe")
    while time.monotonic() < end:
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if r:
            line = proc.stdout.readline()
            if line.startswith("listening udp://"):
                host, port = line.strip().removeprefix("listening udp://").rsplit(":", 1)
                return proc, host, int(port)
            if not line:
                break
        if proc.poll() is not None:
            break
    proc.kill()
    proc.wait(5)
    raise PlantError(f"rig engine for {model!r} did not start (exit {proc.returncode})")


def run_hil(
    model: str,
    controller: Callable[[float, dict[str, float]], dict[str, float]],
    *,
    period_s: float,
    duration_s: float,
    params: Mapping[str, float] | None = None,
    options: Mapping[str, Any] | None = None,
    speedup: float = 1.0,
) -> HilResult:
    """Run ``controller(t, measurement) -> inputs`` every ``period_s`` (simulated; wall
    ``period_s / speedup``) against the engine served in its own process."""
    proc, host, port = start_engine(model, params=params, options=options, speedup=speedup)
    client = None
    try:
        client = RigClient(host, port, model)
        client.hello()
        n_ticks = math.floor(duration_s / period_s + 1e-9)
        rows: list[dict[str, float]] = []
        overruns = 0
        first = True
        wall_period = period_s / speedup
        t0 = time.monotonic()
        for k in range(n_ticks + 1):
            deadline = t0 + k * wall_period
            now = time.monotonic()
            if now < deadline:
                time.sleep(deadline - now)
            elif now - deadline > 0.5 * wall_period:
                overruns += 1
            client.poll()
            if first:
                client.send({})  # starts the engine's clock
                client.wait_measurement(5.0)
                t0 = time.monotonic()
                first = False
            if client.latest is None:  # pragma: no cover - wait_measurement guarantees one
                raise TransportError("rig: no measurement")
            t_meas, _, safe, y = client.latest
            cmd = controller(k * period_s, y)
            client.send(cmd)
            rows.append(
                {"time_s": k * period_s, "meas_time_s": t_meas, "safe": float(safe), **y, **cmd}
            )
        wall = time.monotonic() - t0
        stats = client.stop()
        proc.wait(10)
        return HilResult(rows, stats, overruns, wall)
    finally:
        if client is not None:
            client.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


# ----------------------------------------------------------------------------- entry point
def _parse_params(items: Sequence[str]) -> dict[str, float]:
    out = {}
    for item in items:
        k, sep, v = item.partition("=")
        try:
            out[k] = float(v)
        except ValueError:
            sep = ""
        if not sep:
            raise ConfigError(f"--param {item!r}: expected NAME=NUMBER", key="--param")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m plant.rig``: serve a family plant to one rig controller."""
    ap = argparse.ArgumentParser(prog="python -m plant.rig", description=main.__doc__)
    ap.add_argument("--model", required=True)
    ap.add_argument("--udp", default="127.0.0.1:0", metavar="HOST:PORT")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--stream-hz", type=float, default=500.0)
    ap.add_argument("--watchdog-ms", type=float, default=500.0)
    ap.add_argument("--max-wall-s", type=float, default=900.0)
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--options", default="{}", help="factory options as JSON")
    a = ap.parse_args(argv)
    from plant.errors import ToolkitError
    from plant.family import get_plant

    try:
        plant = get_plant(a.model, **json.loads(a.options))
        plant.reset(**_parse_params(a.param))
        host, _, port = a.udp.rpartition(":")
        srv = RigServer(
            plant,
            host=host,
            port=int(port),
            speedup=a.speedup,
            stream_hz=a.stream_hz,
            watchdog_s=a.watchdog_ms / 1000.0,
        )
    except (ToolkitError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        print(f"listening udp://{srv.address[0]}:{srv.address[1]}", flush=True)
        stats = srv.serve(a.max_wall_s)
        print(json.dumps(stats.__dict__), flush=True)
    except ToolkitError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        srv.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
