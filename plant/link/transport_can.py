"""CAN transports for the plant server and :class:`plant.link.client.PlantClient`.

Both sides sit on a python-can bus made from an ``(interface, channel)`` pair through
python-can's configuration (:func:`make_bus`: further bus parameters come from the address's
query string or python-can's config file / environment), and speak the DBC messages of
:mod:`plant.link.can` with E2E protection (CRC-8 + alive counter, checked before any field is read).

Addresses: ``can://INTERFACE/CHANNEL[?key=value&...]``, e.g.
``can://udp_multicast/ff11::1:2`` (the default cross-process channel: an interface-local IPv6
group, sent with hop limit 0, so frames never leave the host) or ``can://virtual/bench1``
(python-can's in-process bus, for tests). Query parameters go to ``can.Bus`` (``port=43114``,
``bitrate=500000``); numbers and ``true``/``false`` are converted.

Mapping onto :mod:`plant.link.protocol` messages
-------------------------------------------
* ``Heartbeat`` -> ``BENCH_HEARTBEAT`` (``request`` 0 = no reply).
* ``Hello``, ``Arm``, ``Disarm``, ``Reset``, ``StatusRequest``, ``Subscribe``, ``Step`` ->
  ``BENCH_COMMAND`` with a request number 1..255 that ``PLANT_REPLY`` echoes. ``Hello``
  resynchronises the plant's counter checks (a new bench starts its counters at 0).
* ``Step(n, setpoint)`` -> ``BENCH_COMMAND step`` with ``arg`` = n (bits 0..23) and, when a
  set-point rides along, its staging frames before it and their mask in bits 24..28.
* ``SetPoint`` -> the staging frames of :func:`plant.link.can.setpoint_frames` (transaction number
  = request number mod 16), then ``BENCH_COMMAND set`` with the mask of staged frames; the
  plant applies the set-point only when every frame of the mask arrived with that transaction
  number (else it answers ``bad_request`` with the missing mask in ``detail`` and changes
  nothing).
* ``Measurement`` -> the measurement messages (slow ones every 100 ms of sim time; all of them
  in a lockstep ``step`` reply), the periodic ``PLANT_STATUS_1/_2``, ``PLANT_CYCLE`` and
  finally ``PLANT_TIME``, which closes the cycle. The client assembles one
  :class:`plant.link.protocol.Measurement` per ``PLANT_TIME``; a message that did not arrive in that
  cycle (slow messages: within :attr:`CanClientTransport.slow_age_s` of sim time) gives NaN,
  never its last value. The stream is broadcast on the bus (``Subscribe`` is acknowledged but
  changes nothing).
* ``Reply`` -> ``PLANT_REPLY`` (preceded by the status frames for a status request and by the
  measurement frames for a step). Status replies carry the subset of the status that fits the
  frames (state, safe, revision, watchdog, limit flags, overruns, lateness p99).

Link faults: ``can.CanOperationError`` (send or receive) and a bus in ``BusState.ERROR``
(bus-off) raise :class:`plant.errors.TransportError`; on the client the receiver thread stores
it and the next call raises it. python-can's ``Notifier`` is not used: the base class owns the
receiver thread, and stream age is watched through ``Measurement.received_monotonic``.
One bench per bus channel: counters are per message id, so two benches on one channel would
see each other's frames as wrong sequences.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import socket
import threading
import time
import urllib.parse
from collections.abc import Iterable, Mapping
from typing import Any

import can as pycan

from plant import signals as sigdict
from plant.errors import ConfigError, FrameError, TransportError
from plant.link import can as codec
from plant.link import protocol as P
from plant.link.transport import ClientTransport, Inbound, ServerTransport

log = logging.getLogger(__name__)

#: Default udp_multicast group: interface-local scope (ff11::), never routed off the host.
DEFAULT_GROUP = "ff11:7079:7468:6f6e:6465:6d6f:6d63:6173"
DEFAULT_INTERFACE = "udp_multicast"
#: Idle time after which a receiver forgets a message's counter history (a restarted peer).
IDLE_RESET_S = 2.0
#: ``BENCH_COMMAND step``: ``arg`` bits 0..23 are the steps, bits 24.. the mask of staged
#: set-point frames applied before them (``Step.setpoint``).
STEP_BITS = 24
STEP_MASK = (1 << STEP_BITS) - 1
#: Stream cycles a server may send back to back (after a stall) above its rate cap.
STREAM_BURST = 4
#: Staged set-point frames older than this (wall time) are not applied.
STAGE_TIMEOUT_S = 1.0

_CMD_OF: dict[type, str] = {
    P.Hello: "hello",
    P.Arm: "arm",
    P.Disarm: "disarm",
    P.Reset: "reset",
    P.StatusRequest: "status",
    P.Step: "step",
    P.SetPoint: "set",
    P.Subscribe: "subscribe",
}
_STATE_NOT_GIVEN = 3


# ---------------------------------------------------------------------------------------
# addresses and buses
# ---------------------------------------------------------------------------------------


def _convert(text: str) -> Any:
    low = text.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_address(address: str) -> tuple[str, str | None, dict[str, Any]]:
    """Split ``[can://]INTERFACE[/CHANNEL][?key=value&...]``.

    Returns
    -------
    interface : str
    channel : str or None
        ``None`` when not given (the interface's default; :data:`DEFAULT_GROUP` for
        ``udp_multicast``).
    kwargs : dict
        Further ``can.Bus`` parameters from the query string.

    Raises
    ------
    ConfigError
        When the interface is missing or a query item is malformed.
    """
    text = address.strip()
    if text.startswith("can://"):
        text = text[len("can://") :]
    elif "://" in text:
        raise ConfigError(f"CAN address {address!r} must start with can://", key="can")
    text, _, query = text.partition("?")
    interface, _, channel = text.partition("/")
    if not interface:
        raise ConfigError(
            f"CAN address {address!r}: the interface is missing "
            "(e.g. can://udp_multicast/ff11::1 or can://virtual/name)",
            key="can",
        )
    kwargs: dict[str, Any] = {}
    if query:
        for item in query.split("&"):
            key, sep, value = item.partition("=")
            if not sep or not key:
                raise ConfigError(
                    f"CAN address {address!r}: query item {item!r} is not key=value", key="can"
                )
            kwargs[key] = _convert(urllib.parse.unquote(value))
    return interface, (urllib.parse.unquote(channel) or None), kwargs


def check_local_group(channel: str, *, allow_remote: bool = False) -> None:
    """Refuse a udp_multicast group that could leave the host.

    Interface-local IPv6 groups (``ff?1::``) are always fine; anything else needs
    ``allow_remote``.

    Raises
    ------
    ConfigError
        Naming the group and why.
    """
    try:
        addr = ipaddress.ip_address(channel)
    except ValueError:
        raise ConfigError(
            f"udp_multicast channel {channel!r} is not an IP multicast group", key="can"
        ) from None
    if not addr.is_multicast:
        raise ConfigError(f"udp_multicast channel {channel!r} is not a multicast group", key="can")
    local = addr.version == 6 and (addr.packed[1] & 0x0F) == 1
    if not local and not allow_remote:
        raise ConfigError(
            f"udp_multicast group {channel} is not interface-local (scope 1, e.g. ff11::): "
            "frames could leave the host; use an ff11:: group (other groups need "
            "allow_remote=True)",
            key="can",
        )


def make_bus(
    interface: str, channel: str | None = None, *, allow_remote: bool = False, **kwargs: Any
) -> pycan.BusABC:
    """Open a python-can bus for ``(interface, channel)``.

    Other parameters come from ``kwargs`` and, for what is not given, from python-can's
    configuration (config file, ``CAN_*`` environment variables). For ``udp_multicast`` the
    group defaults to :data:`DEFAULT_GROUP`, must be interface-local unless ``allow_remote``,
    and is sent with hop limit 0 unless ``hop_limit`` is given.

    Raises
    ------
    ConfigError
        Unknown interface, bad group or bad parameters.
    TransportError
        The bus cannot be opened.
    """
    if interface == "udp_multicast":
        channel = channel or DEFAULT_GROUP
        check_local_group(channel, allow_remote=allow_remote)
        kwargs.setdefault("hop_limit", 0)
    if interface not in pycan.VALID_INTERFACES:
        raise ConfigError(
            f"unknown CAN interface {interface!r}; valid: "
            f"{', '.join(sorted(pycan.VALID_INTERFACES))}",
            key="can",
        )
    try:
        if channel is None:
            return pycan.Bus(interface=interface, **kwargs)
        return pycan.Bus(interface=interface, channel=channel, **kwargs)
    except (pycan.CanInterfaceNotImplementedError, ImportError) as exc:
        raise TransportError(f"CAN interface {interface!r} is not available here: {exc}") from exc
    except (pycan.CanError, OSError) as exc:
        raise TransportError(f"cannot open CAN bus {interface}/{channel}: {exc}") from exc
    except TypeError as exc:
        raise ConfigError(
            f"CAN bus {interface}/{channel}: bad parameter: {exc}", key="can"
        ) from exc


#: Receive buffer asked for on socket-based buses: udp_multicast delivers every frame to
#: every member, one's own included, so a small buffer overflows and drops the peer's frames.
RECEIVE_BUFFER = 4 << 20


def _enlarge_receive_buffer(bus: pycan.BusABC) -> None:
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if isinstance(sock, socket.socket):
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
        except OSError as exc:  # pragma: no cover - kernel limits
            log.debug("cannot enlarge the CAN socket buffer: %s", exc)


class _BusMixin:
    """Shared bus handling: open, receive with own-frame filtering, send, close."""

    _bus: pycan.BusABC | None
    counters: Any
    _own: str
    #: The database codec: the car diesel's (:mod:`plant.link.can`) or a family plant's
    #: (:class:`plant.link.can.family.FamilyCodec`).
    _codec: Any = codec

    def _status_frames(self, body: Mapping[str, Any]) -> list[tuple[str, dict[str, float]]]:
        """:func:`status_frames` that this database has (a family plant: no limit flags)."""
        return [
            (n, f)
            for n, f in status_frames(body)
            if self._codec.message_by_id(codec.message(n).frame_id) is not None
        ]

    def _frame(self, name: str, data: bytes) -> pycan.Message:
        return pycan.Message(
            arbitration_id=self._codec.message(name).frame_id,
            data=data,
            is_extended_id=False,
            is_fd=False,
        )

    @classmethod
    def from_address(cls, address: str, **kw: Any) -> Any:
        """Build from ``[can://]INTERFACE/CHANNEL[?params]`` (the server's ``--can`` or a
        client address)."""
        interface, channel, params = parse_address(address)
        params.update(kw.pop("bus_kwargs", None) or {})
        return cls(interface, channel, bus_kwargs=params, **kw)

    @property
    def address(self) -> str:
        """``can://interface/channel``."""
        return _describe(self.interface, self.channel, self.bus_kwargs)

    def _open_bus(self) -> None:
        self._bus = make_bus(
            self.interface, self.channel, allow_remote=self.allow_remote, **self.bus_kwargs
        )
        _enlarge_receive_buffer(self._bus)

    def _shutdown_bus(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except (pycan.CanError, OSError) as exc:  # pragma: no cover - best effort
                log.warning("CAN bus shutdown failed: %s", exc)

    def _bus_or_raise(self) -> pycan.BusABC:
        if self._bus is None:
            raise TransportError("CAN bus is not open")
        return self._bus

    def _recv_frame(self, timeout: float) -> pycan.Message | None:
        """Next frame of the other direction; own frames (echoed by the medium), error and
        remote frames are counted and skipped without waiting (the buffer is drained)."""
        bus = self._bus_or_raise()
        deadline = time.monotonic() + max(0.0, timeout)
        while True:
            state = bus.state
            if state == pycan.BusState.ERROR:
                raise TransportError("CAN bus is in the error (bus-off) state")
            if state == pycan.BusState.PASSIVE:  # still working, but a link fault to report
                if not self.counters["error_passive"]:
                    log.warning("CAN bus %s is error-passive", self.interface)
                self.counters["error_passive"] += 1
            try:
                msg = bus.recv(max(0.0, deadline - time.monotonic()))
            except pycan.CanOperationError as exc:
                raise TransportError(f"CAN receive failed: {exc}") from exc
            if msg is None:
                return None
            if msg.is_error_frame:
                self.counters["error_frames"] += 1
            elif msg.is_remote_frame:
                self.counters["remote_frames"] += 1
            else:
                m = None if msg.is_extended_id else self._codec.message_by_id(msg.arbitration_id)
                if m is None or m.sender != self._own:
                    return msg
                self.counters["own_echo"] += 1  # our own frame looped back by the medium

    def _send_frames(self, frames: Iterable[pycan.Message]) -> None:
        bus = self._bus_or_raise()
        for msg in frames:
            try:
                bus.send(msg, timeout=0.1)
            except pycan.CanOperationError as exc:
                raise TransportError(f"CAN send failed: {exc}") from exc
            self.counters["tx_frames"] += 1


def _split_channel(
    interface: str, channel: str | None, bus_kwargs: Mapping[str, Any] | None
) -> tuple[str | None, dict[str, Any]]:
    """Channel without a ``?query`` (parsed into bus parameters), defaulted per interface."""
    params: dict[str, Any] = {}
    if channel and "?" in channel:
        _, channel, params = parse_address(f"{interface}/{channel}")
    params.update(bus_kwargs or {})
    if not channel and interface == DEFAULT_INTERFACE:
        channel = DEFAULT_GROUP
    return channel or None, params


def _check_early(interface: str, channel: str | None, allow_remote: bool) -> None:
    """Refuse a bad interface or group at construction (before any plant is built)."""
    if interface not in pycan.VALID_INTERFACES:
        raise ConfigError(
            f"unknown CAN interface {interface!r}; valid: "
            f"{', '.join(sorted(pycan.VALID_INTERFACES))}",
            key="can",
        )
    if interface == "udp_multicast" and channel:
        check_local_group(channel, allow_remote=allow_remote)


def info_frame(body: Mapping[str, Any]) -> dict[str, float]:
    """``PLANT_INFO`` field values from the server's HELLO body."""

    def num(key: str, default: float) -> float:
        try:
            v = float(body.get(key, default))
        except (TypeError, ValueError):
            return default
        return v if math.isfinite(v) else default

    clock = str(body.get("clock", "realtime"))
    part = str(body.get("part", "both"))
    return {
        "clock": codec.CLOCKS.index(clock) if clock in codec.CLOCKS else 0,
        "part": codec.PARTS.index(part) if part in codec.PARTS else 0,
        "dt_us": num("dt_s", 1e-3) * 1e6,
        "stream_hz": num("stream_hz", 100.0),
        "watchdog_ms": num("watchdog_s", 0.3) * 1e3,
        "max_speedup": num("max_speedup", 0.0),
    }


def info_body(values: Mapping[str, float]) -> dict[str, Any]:
    """The HELLO body a CAN client can reconstruct from ``PLANT_INFO``."""
    return {
        "server": "hil-calibrate plant (CAN)",
        "transport": "can",
        "auth": False,
        "clock": codec.CLOCKS[int(values.get("clock", 0)) % len(codec.CLOCKS)],
        "part": codec.PARTS[int(values.get("part", 0)) % len(codec.PARTS)],
        "dt_s": values.get("dt_us", 1000.0) / 1e6,
        "stream_hz": values.get("stream_hz", 100.0),
        "watchdog_s": values.get("watchdog_ms", 300.0) / 1e3,
        "max_speedup": values.get("max_speedup", 0.0),
    }


def _describe(interface: str, channel: str | None, params: Mapping[str, Any]) -> str:
    """The address a client uses: ``can://interface/channel[?bus parameters]``."""
    text = f"can://{interface}/{channel or ''}"
    simple = {
        k: (str(v).lower() if isinstance(v, bool) else v)
        for k, v in params.items()
        if isinstance(v, str | int | float | bool)
    }
    if simple:
        text += "?" + urllib.parse.urlencode(simple, safe=":")
    return text


# ---------------------------------------------------------------------------------------
# server
# ---------------------------------------------------------------------------------------


def _sat(value: Any, bits: int, *, nullable: bool = True) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return math.nan
    if not math.isfinite(v):
        return math.nan
    top = (1 << bits) - (2 if nullable else 1)
    return float(min(max(round(v), 0), top))


def status_frames(body: Mapping[str, Any]) -> list[tuple[str, dict[str, float]]]:
    """``PLANT_STATUS_1/_2`` field values from a server status body (what fits)."""
    state = str(body.get("state", "")).upper()
    wd = body.get("watchdog") or {}
    stats = body.get("stats") or {}
    pacing = stats.get("pacing") or {}
    lateness = pacing.get("lateness") or {}
    s1 = {
        "state": float(P.State[state]) if state in P.State.__members__ else 0.0,
        "safe": float(bool(body.get("safe"))),
        "watchdog_armed": float(bool(wd.get("armed"))),
        "watchdog_tripped": float(bool(wd.get("tripped"))),
        "watchdog_trips": _sat(wd.get("trips", stats.get("watchdog_trips")), 8),
        "revision": float(int(body.get("revision", 0) or 0) & 0xFFFF),
        "overruns": _sat(pacing.get("overruns"), 16),
    }
    limits = set(body.get("limits") or ())
    s2 = {f"limit_{s.name}": float(s.name in limits) for s in sigdict.SIGNALS}
    s2["lateness_p99_us"] = _sat(lateness.get("p99_us"), 16)
    return [("PLANT_STATUS_1", s1), ("PLANT_STATUS_2", s2)]


class CanServerTransport(_BusMixin, ServerTransport):
    """Server-side CAN transport (see the module docstring).

    Parameters
    ----------
    interface : str
        python-can interface (``udp_multicast``, ``virtual``, ``socketcan`` ...).
    channel : str, optional
        Channel; for ``udp_multicast`` the group (default :data:`DEFAULT_GROUP`).
    bus_kwargs : mapping, optional
        Further ``can.Bus`` parameters.
    allow_remote : bool
        Allow a udp_multicast group that is not interface-local.
    max_delta : int
        Counter tolerance of the command receiver (:class:`plant.link.can.E2EReceiver`).
    max_stream_hz : float
        Largest stream rate on the bus in wall time (default: the 10 ms cycle time). CAN cycle
        times are real time: in the fast clock the plant publishes more often than this and
        the surplus samples are skipped (counted as ``stream_skipped``); step replies are
        always sent.
    """

    scheme = "can"

    def __init__(
        self,
        interface: str = DEFAULT_INTERFACE,
        channel: str | None = None,
        *,
        bus_kwargs: Mapping[str, Any] | None = None,
        allow_remote: bool = False,
        max_delta: int = 2,
        max_stream_hz: float = 1000.0 / codec.FAST_MS,
        can_codec: Any = None,
    ) -> None:
        if not (math.isfinite(max_stream_hz) and max_stream_hz > 0):
            raise ConfigError(
                f"max_stream_hz must be positive, got {max_stream_hz}", key="max_stream_hz"
            )
        super().__init__()
        self.max_stream_hz = float(max_stream_hz)
        self._last_stream = time.monotonic()
        self._tokens = float(STREAM_BURST)
        self.interface = interface
        self.channel, self.bus_kwargs = _split_channel(interface, channel, bus_kwargs)
        self.allow_remote = allow_remote
        _check_early(interface, self.channel, allow_remote)
        self._own = "PLANT"
        self._bus = None
        self._codec = can_codec or codec
        self._rx = self._codec.E2EReceiver("BENCH", max_delta=max_delta)
        self._tx = self._codec.AliveCounters()
        self._staged: dict[str, tuple[codec.Frame, float]] = {}
        self._last_rx: dict[int, float] = {}
        self._slow_time: float | None = None
        self._missing = 0

    def _start_internal(self) -> None:
        self._open_bus()
        log.info("CAN server transport on %s", self.address)

    def _close_internal(self) -> None:
        self._shutdown_bus()

    def _recv_internal(self, timeout: float) -> tuple[pycan.Message, None] | None:
        msg = self._recv_frame(timeout)
        return None if msg is None else (msg, None)

    def _send_internal(self, payload: list[pycan.Message], peer: Any) -> None:
        self._send_frames(payload)

    # -- decoding ------------------------------------------------------------------------
    def _checked(self, msg: pycan.Message) -> codec.Frame | None:
        if msg.is_extended_id:
            self._rx.counts["unknown_id"] += 1
            raise FrameError("unknown_id", f"extended CAN id 0x{msg.arbitration_id:X}")
        fid, data = msg.arbitration_id, bytes(msg.data)
        now = time.monotonic()
        last = self._last_rx.get(fid)
        if last is not None and now - last > IDLE_RESET_S:
            self._rx.forget(fid)
        hello = False
        if fid == self._codec.message("BENCH_COMMAND").frame_id:
            try:
                self._codec.check_frame(fid, data)  # DLC and CRC before reading the command byte
                hello = data[2] == self._codec.COMMANDS["hello"]
            except FrameError:
                hello = False  # counted by the receiver below
        if hello:
            self._rx.reset()  # a (new) bench opens a session: its counters start afresh
            self._staged.clear()
        frame = self._rx.check(fid, data)
        self._last_rx[fid] = now
        return frame

    def _decode_internal(self, payload: pycan.Message, peer: Any) -> Inbound | None:
        frame = self._checked(payload)
        if frame is None:
            return None
        now = time.monotonic()
        kind = self._codec.message(frame.name).kind
        if kind == "heartbeat":
            req = int(frame.values.get("request", 0))
            return Inbound(P.Heartbeat(no_reply=req == 0), None, req, self, now)
        if kind == "setpoint":
            self._staged[frame.name] = (frame, now)
            self.counters["staged"] += 1
            return None
        if kind != "command":  # pragma: no cover - only BENCH kinds reach here
            return None
        code = int(frame.values["command"])
        req = int(frame.values["request"])
        arg = int(frame.values["arg"])
        name = self._codec.COMMAND_NAMES.get(code)
        try:
            message = self._command(name, req, arg)
        except FrameError as exc:
            self._error_reply(req, code, exc)
            raise
        return Inbound(message, None, req, self, now)

    def _command(self, name: str | None, req: int, arg: int) -> Any:
        if name == "hello":
            return P.Hello()
        if name == "arm":
            return P.Arm()
        if name == "disarm":
            return P.Disarm()
        if name == "reset":
            return P.Reset(simulation=bool(arg & 1))
        if name == "status":
            return P.StatusRequest()
        if name == "subscribe":
            return P.Subscribe(on=bool(arg & 1))
        if name == "step":
            n, mask = arg & STEP_MASK, arg >> STEP_BITS
            sp = self._setpoint(req, mask) if mask else None
            return P.Step(n=n, setpoint=sp)  # FrameError("payload") for 0 steps
        if name == "set":
            return self._setpoint(req, arg)
        raise FrameError("command", f"unknown CAN command code (request {req})")

    def _setpoint(self, req: int, mask: int) -> P.SetPoint:
        txn = req & 0xF
        now = time.monotonic()
        frames: list[codec.Frame] = []
        missing = 0
        for i, name in enumerate(self._codec.SETPOINT_MESSAGES):
            if not mask >> i & 1:
                continue
            got = self._staged.get(name)
            if got is None or got[0].txn != txn or now - got[1] > STAGE_TIMEOUT_S:
                missing |= 1 << i
            else:
                frames.append(got[0])
        if mask >> len(self._codec.SETPOINT_MESSAGES):
            raise FrameError("payload", f"set-point mask 0x{mask:X} names unknown frames")
        if missing:
            # the frames of a failed transaction are dropped: never applied later
            for name in [n for n, (fr, _) in self._staged.items() if fr.txn == txn]:
                del self._staged[name]
            self._missing = missing
            raise FrameError(
                "incomplete",
                f"set-point transaction {txn}: staged frames missing (mask 0x{missing:X})",
            )
        for fr in frames:
            self._staged.pop(fr.name, None)
        kw = self._codec.setpoint_from_frames(frames)
        clear = kw.get("clear_overrides", False)
        return P.SetPoint(
            dyno_mode=kw.get("dyno_mode"),
            dyno_value=kw.get("dyno_value"),
            torque_demand_nm=kw.get("torque_demand_nm"),
            pedal_pct=kw.get("pedal_pct"),
            vehicle_speed_demand_kmh=kw.get("vehicle_speed_demand_kmh"),
            engine_speed_rpm=kw.get("engine_speed_rpm"),
            engine_torque_nm=kw.get("engine_torque_nm"),
            overrides=tuple(sorted(kw.get("overrides", {}).items())),
            clear_overrides=clear if clear is True else tuple(clear or ()),
        )

    def _error_reply(self, req: int, command: int, exc: FrameError) -> None:
        detail = getattr(self, "_missing", 0) if exc.reason == "incomplete" else 0
        self._missing = 0
        code = P.Code.UNSUPPORTED if exc.reason == "command" else P.Code.BAD_REQUEST
        values = {
            "request": req,
            "command": command,
            "code": int(code),
            "state": _STATE_NOT_GIVEN,
            "detail": detail,
        }
        self._send([self._frame("PLANT_REPLY", self._encode("PLANT_REPLY", values))], None)

    # -- encoding ------------------------------------------------------------------------
    def _encode(self, name: str, values: Mapping[str, float]) -> bytes:
        return self._codec.encode(name, values, counter=self._tx.next(name))

    def _measurement_frames(self, m: P.Measurement, *, everything: bool) -> list[pycan.Message]:
        slow_due = (
            everything
            or self._slow_time is None
            or not (0.0 <= m.time_s - self._slow_time < self._codec.SLOW_MS / 1000.0 - 1e-9)
        )
        if slow_due:
            self._slow_time = m.time_s
        out = [
            self._frame(name, self._encode(name, fields))
            for name, fields in self._codec.measurement_frames(m.values, include_slow=slow_due)
        ]
        if slow_due and not everything:
            body = {
                "state": P.State(m.state).name,
                "safe": m.safe,
                "revision": m.revision,
                "watchdog": {
                    "armed": m.state == P.State.ARMED,
                    "tripped": m.state == P.State.TRIPPED,
                },
            }
            for name, fields in self._status_frames(body):
                out.append(self._frame(name, self._encode(name, fields)))
        out.append(
            self._frame(
                "PLANT_CYCLE",
                self._encode(
                    "PLANT_CYCLE", {"step": m.step & 0xFFFFFFFF, "revision": m.revision & 0xFFFF}
                ),
            )
        )
        out.append(
            self._frame(
                "PLANT_TIME",
                self._encode(
                    "PLANT_TIME", {"time_s": m.time_s, "state": int(m.state), "safe": float(m.safe)}
                ),
            )
        )
        return out

    def publish_all(self, measurement: P.Measurement) -> None:
        """Send every measurement message of one sample now, closed by ``PLANT_TIME``.

        Not rate-limited and without the periodic status frames (what a step reply sends).
        """
        self._check_open()
        self._send(self._measurement_frames(measurement, everything=True), None)
        self.counters["stream_tx"] += 1

    def _encode_measurement(
        self, measurement: P.Measurement
    ) -> Iterable[tuple[list[pycan.Message], None]]:
        # token bucket: on average at most max_stream_hz cycles per wall second, with a
        # burst of STREAM_BURST (a realtime server catching up after a stall keeps its samples)
        now = time.monotonic()
        self._tokens = min(
            float(STREAM_BURST), self._tokens + (now - self._last_stream) * self.max_stream_hz
        )
        self._last_stream = now
        if self._tokens < 1.0:
            self.counters["stream_skipped"] += 1
            return []
        self._tokens -= 1.0
        return [(self._measurement_frames(measurement, everything=False), None)]

    def _encode_reply(
        self, inbound: Inbound, reply: P.Reply
    ) -> Iterable[tuple[list[pycan.Message], None]]:
        out: list[pycan.Message] = []
        msg = inbound.message
        if reply.measurement is not None:
            out += self._measurement_frames(reply.measurement, everything=True)
        body = reply.body or {}
        if isinstance(msg, P.StatusRequest) and reply.body:
            out += [self._frame(n, self._encode(n, f)) for n, f in self._status_frames(body)]
        if isinstance(msg, P.Hello) and reply.ok:
            out.append(self._frame("PLANT_INFO", self._encode("PLANT_INFO", info_frame(body))))
        if isinstance(msg, P.Heartbeat):
            command = 0
        else:
            command = self._codec.COMMANDS[_CMD_OF.get(type(msg), "status")]
        state = str(body.get("state", "")).upper()
        detail = 0
        if isinstance(msg, P.SetPoint):
            detail = int(body.get("revision", 0) or 0)
        elif reply.measurement is not None:
            detail = int(reply.measurement.step)  # lets the client match the sample
        values = {
            "request": inbound.counter & 0xFF,
            "command": command,
            "code": int(reply.code),
            "state": int(P.State[state]) if state in P.State.__members__ else _STATE_NOT_GIVEN,
            "detail": detail & ((1 << 26) - 1),
        }
        out.append(self._frame("PLANT_REPLY", self._encode("PLANT_REPLY", values)))
        return [(out, None)]

    def stats(self) -> dict[str, Any]:
        """Base counters plus the E2E classification of received frames."""
        out = super().stats()
        out["e2e"] = dict(self._rx.counts)
        out["staged_pending"] = len(self._staged)
        return out


# ---------------------------------------------------------------------------------------
# client
# ---------------------------------------------------------------------------------------


class CanClientTransport(_BusMixin, ClientTransport):
    """Client-side CAN transport for :class:`plant.link.client.PlantClient`.

    Parameters
    ----------
    interface, channel, bus_kwargs, allow_remote, max_delta
        As for :class:`CanServerTransport`.
    slow_age_s : float
        Largest sim-time age of a slow message's values in an assembled measurement.
    key : None
        Accepted for the :class:`plant.link.client.PlantClient` signature; CAN has no
        authentication, so a key is refused.
    """

    scheme = "can"

    def __init__(
        self,
        interface: str = DEFAULT_INTERFACE,
        channel: str | None = None,
        *,
        bus_kwargs: Mapping[str, Any] | None = None,
        allow_remote: bool = False,
        max_delta: int = 2,
        slow_age_s: float = 0.25,
        key: bytes | None = None,
        can_codec: Any = None,
    ) -> None:
        if key is not None:
            raise ConfigError(
                "the CAN link has no authentication: a key cannot be used with "
                "a can:// address (use udp:// with --key)",
                key="key",
            )
        super().__init__()
        self.interface = interface
        self.channel, self.bus_kwargs = _split_channel(interface, channel, bus_kwargs)
        self.allow_remote = allow_remote
        _check_early(interface, self.channel, allow_remote)
        self.slow_age_s = float(slow_age_s)
        self._own = "BENCH"
        self._bus = None
        self._codec = can_codec or codec
        own = getattr(self._codec, "stream_signals", None)
        self._layout_id = P.register_layout(own).layout_id if own else P.LAYOUT_ID
        self._rx = self._codec.E2EReceiver("PLANT", max_delta=max_delta)
        self._tx = self._codec.AliveCounters()
        self._req = 0
        self._req_lock = threading.Lock()
        # receiver-thread state (only touched by _decode_internal)
        self._open: dict[str, dict[str, float]] = {}
        self._latest: dict[str, tuple[dict[str, float], int, float]] = {}
        self._cycle_info: dict[str, float] | None = None
        self._status: dict[str, dict[str, float]] = {}
        self._cycles = 0
        self._last_meas: P.Measurement | None = None
        self._last_rx: dict[int, float] = {}

    def _start_internal(self) -> None:
        self._open_bus()

    def _close_internal(self) -> None:
        self._shutdown_bus()

    def _recv_internal(self, timeout: float) -> pycan.Message | None:
        return self._recv_frame(timeout)

    def _send_internal(self, payload: list[pycan.Message]) -> None:
        self._send_frames(payload)

    # -- requests ------------------------------------------------------------------------
    def _next_request(self) -> int:
        with self._req_lock:
            self._req = self._req % 255 + 1
            return self._req

    def _encode(self, name: str, values: Mapping[str, float], txn: int = 0) -> pycan.Message:
        return self._frame(
            name, self._codec.encode(name, values, counter=self._tx.next(name), txn=txn)
        )

    def _encode_request(self, message: Any) -> tuple[list[pycan.Message], int | None]:
        if isinstance(message, P.Heartbeat):
            req = 0 if message.no_reply else self._next_request()
            return [self._encode("BENCH_HEARTBEAT", {"request": req})], (req or None)
        name = _CMD_OF.get(type(message))
        if name is None:
            raise TransportError(f"CAN: {type(message).__name__} is not a command")
        req = self._next_request()
        frames: list[pycan.Message] = []
        arg = 0
        if isinstance(message, P.SetPoint):
            pairs, arg = self._codec.setpoint_frames(message.to_inputs())
            frames = [self._encode(n, f, txn=req & 0xF) for n, f in pairs]
        elif isinstance(message, P.Step):
            arg = int(message.n)
            if not 1 <= arg <= STEP_MASK:
                raise ConfigError(f"CAN step: n must be 1..{STEP_MASK}, got {arg}", key="n")
            if message.setpoint is not None:  # staged frames applied before the steps
                pairs, mask = self._codec.setpoint_frames(message.setpoint.to_inputs())
                frames = [self._encode(n, f, txn=req & 0xF) for n, f in pairs]
                arg |= mask << STEP_BITS
        elif isinstance(message, P.Reset):
            arg = int(message.simulation)
        elif isinstance(message, P.Subscribe):
            arg = int(message.on)
        frames.append(
            self._encode(
                "BENCH_COMMAND", {"command": self._codec.COMMANDS[name], "request": req, "arg": arg}
            )
        )
        return frames, req

    # -- receiving -----------------------------------------------------------------------
    def _decode_internal(self, payload: pycan.Message) -> P.Reply | P.Measurement | None:
        if payload.is_extended_id:
            self._rx.counts["unknown_id"] += 1
            raise FrameError("unknown_id", f"extended CAN id 0x{payload.arbitration_id:X}")
        fid = payload.arbitration_id
        now = time.monotonic()
        last = self._last_rx.get(fid)
        if last is not None and now - last > IDLE_RESET_S:
            self._rx.forget(fid)
        frame = self._rx.check(fid, bytes(payload.data))
        self._last_rx[fid] = now
        if frame is None:
            return None
        kind = self._codec.message(frame.name).kind
        if kind == "measurement":
            if frame.name in self._open:
                # a new cycle began without the last one being closed (its PLANT_TIME was
                # lost): its frames belong to no known time and are dropped, not carried on
                self.counters["unclosed_cycles"] += 1
                self._open = {}
                self._cycle_info = None
            self._open[frame.name] = frame.values
            return None
        if kind == "cycle":
            self._cycle_info = frame.values
            return None
        if kind in ("status", "info"):
            self._status[frame.name] = frame.values
            return None
        if kind == "time":
            return self._close_cycle(frame.values, now)
        if kind == "reply":
            return self._reply(frame.values)
        return None  # pragma: no cover

    def _close_cycle(self, tv: dict[str, float], now: float) -> P.Measurement:
        self._cycles += 1
        t = float(tv.get("time_s", math.nan))
        for name, values in self._open.items():
            self._latest[name] = (values, self._cycles, t)
        self._open = {}
        names = getattr(self._codec, "stream_signals", P.STREAM_SIGNALS)
        values = dict.fromkeys(names, math.nan)
        for m in self._codec.measurement_messages():
            got = self._latest.get(m.name)
            if got is None:
                continue
            vals, cycle, t_rx = got
            fresh = cycle == self._cycles or (
                (m.cycle_ms or 0) > self._codec.FAST_MS and 0.0 <= t - t_rx <= self.slow_age_s
            )
            if fresh:
                values.update(vals)
            else:
                self.counters["stale_messages"] += 1
        info, self._cycle_info = self._cycle_info, None
        step = int(info["step"]) if info else -1
        revision = int(info["revision"]) if info else -1
        try:
            state = P.State(int(tv.get("state", 0)))
        except ValueError:
            state = P.State.DISARMED
        meas = P.Measurement(
            t,
            step,
            revision,
            state,
            bool(tv.get("safe", 0)),
            values,
            self._cycles,
            now,
            self._layout_id,
        )
        self._last_meas = meas
        return meas

    def _status_body(self) -> dict[str, Any]:
        s1 = self._status.get("PLANT_STATUS_1", {})
        s2 = self._status.get("PLANT_STATUS_2", {})
        state = self._codec.STATE_NAMES.get(int(s1.get("state", 0)), "disarmed")
        body: dict[str, Any] = {
            "state": state,
            "safe": bool(s1.get("safe", 0)),
            "revision": int(s1.get("revision", 0)),
            "watchdog": {
                "armed": bool(s1.get("watchdog_armed", 0)),
                "tripped": bool(s1.get("watchdog_tripped", 0)),
            },
            "limits": sorted(s.name for s in sigdict.SIGNALS if s2.get(f"limit_{s.name}")),
            "stats": {"pacing": {}},
            "transport": "can",
        }
        if "watchdog_trips" in s1:
            body["watchdog"]["trips"] = int(s1["watchdog_trips"])
        if "overruns" in s1:
            body["stats"]["pacing"]["overruns"] = int(s1["overruns"])
        if "lateness_p99_us" in s2:
            body["stats"]["pacing"]["lateness"] = {"p99_us": float(s2["lateness_p99_us"])}
        return body

    def _reply(self, v: dict[str, float]) -> P.Reply:
        code = int(v.get("code", 0))
        command = self._codec.COMMAND_NAMES.get(int(v.get("command", 0)), "heartbeat")
        state = int(v.get("state", _STATE_NOT_GIVEN))
        detail = int(v.get("detail", 0))
        text = self._codec.REPLY_NAMES.get(code, f"code {code}")
        body: dict[str, Any] = {}
        if state != _STATE_NOT_GIVEN:
            body["state"] = self._codec.STATE_NAMES.get(state, "disarmed")
        measurement = None
        if code == P.Code.OK:
            if command == "status":
                body = self._status_body()
            elif command == "set":
                body["revision"] = detail
                body["clamped"] = []
            elif command == "hello":
                info = self._status.pop("PLANT_INFO", None)
                if info is None:  # lost: report what is known rather than invent a clock
                    self.counters["info_missing"] += 1
                    body.update(auth=False, transport="can")
                else:
                    body.update(info_body(info))
            elif command == "step":
                measurement = self._last_meas
                mask = (1 << 26) - 1
                if measurement is None or (measurement.step & mask) != detail:
                    # the sample sent with the reply was lost: never hand out an older one
                    self.counters["step_sample_lost"] += 1
                    return P.Reply(
                        int(v.get("request", 0)),
                        P.Code.PLANT_ERROR,
                        "the measurement of the step reply was lost on the bus",
                    )
        elif command == "set" and detail:
            missing = [n for i, n in enumerate(self._codec.SETPOINT_MESSAGES) if detail >> i & 1]
            text = f"{text}: set-point frames lost ({', '.join(missing)})"
        return P.Reply(
            int(v.get("request", 0)),
            code,
            text,
            None if measurement is not None else body,
            measurement,
        )

    def stats(self) -> dict[str, Any]:
        """Base counters plus the E2E classification of received frames."""
        out = super().stats()
        out["e2e"] = dict(self._rx.counts)
        out["stream_lost"] = self._rx.counts["lost"]
        return out


def server_transport(spec: str, **kw: Any) -> CanServerTransport:
    """Server transport for ``--can INTERFACE/CHANNEL`` (``can://`` prefix optional)."""
    return CanServerTransport.from_address(spec, **kw)


def client_transport(address: str, **kw: Any) -> CanClientTransport:
    """Client transport for a ``can://INTERFACE/CHANNEL`` address."""
    return CanClientTransport.from_address(address, **kw)
