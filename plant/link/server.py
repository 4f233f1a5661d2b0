"""The plant server: executive runner, state machine, watchdog, pacing and publishing.

One runner thread owns the plant. Per base step (realtime) or per chunk of steps (fast) it
waits for the clock while receiving commands from every transport, advances the plant,
checks the watchdog, publishes the stream at ``stream_hz`` (in simulation time) and, for the
vehicle part, exchanges speed and torque with the engine (:mod:`plant.link.coupling`). In the
lockstep clock the plant advances only on step commands.

State machine (see ``plant/link/PROTOCOL.md``)::

    DISARMED --arm--> ARMED --disarm--> DISARMED        (disarm: safe state, not latched)
                      ARMED --watchdog--> TRIPPED        (safe state, latched)
    TRIPPED --reset--> DISARMED --arm--> ARMED          (arm clears the safe state)

Set-points are refused unless ARMED. The watchdog is fed by every valid heartbeat,
set-point or step command; without one for ``watchdog_s`` (wall time in the realtime clock,
simulation time in fast and lockstep) the plant enters its safe state and the trip is latched.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from plant.errors import ConfigError, PlantError, SignalError, ToolkitError, TransportError
from plant.link import protocol as P
from plant.link.pacing import FastClock, LatencyStats, LockstepClock, RealtimeClock, make_clock
from plant.link.transport import Inbound, ServerTransport
from plant.signals import BY_NAME, FACTORS, check_values

log = logging.getLogger(__name__)

WATCHDOG_MIN_S = 0.1
WATCHDOG_MAX_S = 5.0


class PlantLike(Protocol):
    """What the server needs from :class:`plant.executive.Plant`."""

    time_s: float
    safe: bool

    def reset(self, state: object = None) -> None: ...
    def set_inputs(self, **kw: Any) -> dict[str, list[str]]: ...
    def step(self, n: int = 1) -> dict[str, float]: ...
    def measured(self) -> dict[str, float]: ...
    def enter_safe_state(self, fuel_ramp_s: float = 0.5) -> None: ...
    def clear_safe_state(self) -> None: ...


@dataclass(frozen=True)
class ServerConfig:
    """Settings of a :class:`PlantServer`.

    Parameters
    ----------
    clock : {"realtime", "fast", "lockstep"}
        Clock mode.
    stream_hz : float
        Stream rate in simulation time (at most the step rate).
    watchdog_s : float
        Watchdog timeout, 0.1 .. 5 s.
    max_speedup : float
        Fast clock: at most this many times real time (0 = uncapped).
    spin_s : float
        Realtime clock: busy-wait this long before each deadline.
    fuel_ramp_s : float
        Safe state: fuel ramp-down time.
    part, model : str
        Reported in HELLO and status.
    """

    clock: str = "realtime"
    stream_hz: float = 100.0
    watchdog_s: float = 0.3
    max_speedup: float = 10.0
    spin_s: float = 2e-4
    fuel_ramp_s: float = 0.5
    part: str = "both"
    model: str = "pc-2.0"

    def __post_init__(self) -> None:
        if self.clock not in ("realtime", "fast", "lockstep"):
            raise ConfigError(
                f"clock {self.clock!r} is not one of realtime, fast, lockstep", key="clock"
            )
        if not (WATCHDOG_MIN_S <= self.watchdog_s <= WATCHDOG_MAX_S):
            raise ConfigError(
                f"watchdog timeout {self.watchdog_s * 1e3:g} ms is outside "
                f"{WATCHDOG_MIN_S * 1e3:g}..{WATCHDOG_MAX_S * 1e3:g} ms",
                key="watchdog",
            )
        if not (math.isfinite(self.stream_hz) and self.stream_hz > 0):
            raise ConfigError(f"stream rate {self.stream_hz} Hz must be positive", key="stream_hz")
        if not (math.isfinite(self.max_speedup) and self.max_speedup >= 0):
            raise ConfigError(
                f"max speed-up {self.max_speedup} must be >= 0 (0 = uncapped)", key="max_speedup"
            )


class Watchdog:
    """Heartbeat watchdog: armed, fed, expires, latches.

    Times are in whatever basis the caller uses (wall seconds or simulation seconds).

    Parameters
    ----------
    timeout_s : float
        Time without a feed after which :meth:`expired` is true.
    """

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = float(timeout_s)
        self.armed = False
        self.tripped = False
        self.last_feed: float | None = None
        self.trips = 0
        self.tripped_at: float | None = None
        self.latency = LatencyStats()  # detection time beyond the timeout

    def arm(self, now: float) -> None:
        """Start watching from ``now``."""
        self.armed = True
        self.tripped = False
        self.last_feed = now

    def disarm(self) -> None:
        """Stop watching (not a trip)."""
        self.armed = False

    def feed(self, now: float) -> None:
        """A valid heartbeat or set-point arrived."""
        self.last_feed = now

    @property
    def deadline(self) -> float | None:
        """Time at which it expires (None when not armed)."""
        if not self.armed or self.last_feed is None:
            return None
        return self.last_feed + self.timeout_s

    def expired(self, now: float) -> bool:
        """Armed and not fed for more than the timeout."""
        d = self.deadline
        return d is not None and now > d

    def trip(self, now: float) -> None:
        """Latch a trip at ``now``."""
        d = self.deadline
        if d is not None:
            self.latency.add(now - d)
        self.armed = False
        self.tripped = True
        self.trips += 1
        self.tripped_at = now

    def reset(self) -> None:
        """Clear the latch."""
        self.tripped = False

    def age(self, now: float) -> float | None:
        """Time since the last feed."""
        return None if self.last_feed is None else now - self.last_feed

    def stats(self, now: float) -> dict[str, Any]:
        """State for the status message."""
        age = self.age(now)
        return {
            "timeout_s": self.timeout_s,
            "armed": self.armed,
            "tripped": self.tripped,
            "age_s": None if age is None else round(age, 6),
            "trips": self.trips,
            "tripped_at": self.tripped_at,
            "late_us": self.latency.summary(),
        }


class Coupling(Protocol):
    """Exchange with another process every ``period_steps`` base steps (see plant.link.coupling)."""

    period_steps: int

    def exchange(self, plant: PlantLike, measured: dict[str, float]) -> None: ...
    def stats(self) -> dict[str, Any]: ...
    def close(self) -> None: ...


class PlantServer:
    """Serve a plant over one or more transports.

    Parameters
    ----------
    plant : Plant
        The executive (``plant.executive.Plant`` or anything with that API); owned by the
        runner thread while the server runs.
    transports : sequence of ServerTransport
        Started by :meth:`start` and closed by :meth:`stop`.
    config : ServerConfig, optional
        Clock, rates, watchdog.
    coupling : Coupling, optional
        Split operation: called every ``coupling.period_steps`` steps.
    """

    def __init__(
        self,
        plant: PlantLike,
        transports: Sequence[ServerTransport],
        config: ServerConfig | None = None,
        *,
        coupling: Coupling | None = None,
    ) -> None:
        self.plant = plant
        self.transports = list(transports)
        self.config = config or ServerConfig()
        self.coupling = coupling
        self.dt_s = float(getattr(plant, "dt_s", 1e-3))
        self.rate_hz = 1.0 / self.dt_s
        # a plant of the family streams its own signals and takes set-points by input name
        # (plant.link.served.ServedPlant); the car diesel's Plant has neither attribute
        own = getattr(plant, "stream_signals", None)
        self.layout = P.register_layout(own) if own else P.DEFAULT_LAYOUT
        self.setpoint_names: tuple[str, ...] = tuple(getattr(plant, "setpoint_names", FACTORS))
        self._ranges: dict[str, tuple[float, float]] = dict(
            getattr(plant, "signal_ranges", None)
            or {n: (s.low, s.high) for n, s in BY_NAME.items()}
        )
        self.clock = make_clock(
            self.config.clock,
            self.dt_s,
            max_speedup=self.config.max_speedup,
            spin_s=self.config.spin_s,
        )
        self.stream_every = max(1, round(self.rate_hz / self.config.stream_hz))
        self.state = P.State.DISARMED
        self.watchdog = Watchdog(self.config.watchdog_s)
        #: Wall time per base step of ``plant.step`` (amortised over each call).
        self.step_cost = LatencyStats()
        self.revision = 0
        self.steps = 0
        self.counters: Counter[str] = Counter()
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started = False
        self._last: dict[str, float] = {}
        self._t_start_wall = 0.0
        self._sim_basis = self.config.clock != "realtime"
        self._status_lock = threading.Lock()
        self.on_trip: Callable[[float], None] | None = None

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> PlantServer:
        """Start the transports and the runner thread."""
        self._open()
        self._thread = threading.Thread(target=self._run_guarded, name="plant-server", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self, stop: threading.Event | None = None) -> None:
        """Run in the calling thread until ``stop`` (or :meth:`stop`) is set."""
        if stop is not None:
            self._stop = stop
        self._open()
        try:
            self._run()
        finally:
            self._close_transports()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the runner, join it and close the transports; re-raises a runner failure."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():  # pragma: no cover - a hung plant step
                raise PlantError("plant server thread did not stop")
            self._thread = None
        self._close_transports()
        if self.error is not None:
            err, self.error = self.error, None
            raise PlantError(f"plant server failed: {err}") from err

    @property
    def running(self) -> bool:
        """The runner thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> PlantServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _open(self) -> None:
        if self._started:
            raise PlantError("plant server already started")
        self._started = True
        opened = []
        try:
            for t in self.transports:
                t.start()
                opened.append(t)
        except BaseException:
            for t in opened:
                t.close()
            raise
        if not self._last:
            self._last = dict(self.plant.measured())

    def _close_transports(self) -> None:
        for t in self.transports:
            try:
                t.close()
            except (OSError, ToolkitError) as exc:  # pragma: no cover
                log.warning("closing %s failed: %s", type(t).__name__, exc)
        if self.coupling is not None:
            self.coupling.close()

    # -- runner -------------------------------------------------------------------------------
    def _run_guarded(self) -> None:
        try:
            self._run()
        except BaseException as exc:
            log.error("plant server failed: %s", exc)
            self.error = exc

    def _run(self) -> None:
        self._t_start_wall = time.monotonic()
        clock = self.clock
        clock.start()
        if isinstance(clock, LockstepClock):
            while not self._stop.is_set():
                self._idle(0.05)
        elif isinstance(clock, FastClock):
            chunk = max(1, min(self.stream_every, round(0.01 / self.dt_s)))
            while not self._stop.is_set():
                clock.wait(chunk, idle=self._idle)
                self._advance(chunk)
        elif isinstance(clock, RealtimeClock):
            self._warm_up()
            clock.start()
            while not self._stop.is_set():
                clock.wait(1, idle=self._idle)
                self._advance(1)

    def _warm_up(self, steps: int = 300) -> None:
        """Run the plant's code paths once and restore its state (first calls are slow)."""
        snap = getattr(self.plant, "snapshot", None)
        if snap is None:
            return
        state = snap()
        for _ in range(steps):
            self.plant.step(1)
        self._measurement(self.plant.measured())
        self.plant.reset(state)
        self._last = dict(self.plant.measured())

    def _idle(self, timeout: float) -> None:
        if self._stop.is_set():
            if timeout > 0:
                time.sleep(min(timeout, 1e-3))
            return
        ts = self.transports
        if len(ts) == 1:
            for inbound in ts[0].poll(timeout):
                self._handle(inbound)
            return
        got = False
        for t in ts:
            for inbound in t.poll(0.0):
                got = True
                self._handle(inbound)
        if not got and timeout > 0:
            time.sleep(min(timeout, 5e-4))

    def _now(self) -> float:
        """Watchdog time basis: simulation time (fast, lockstep) or wall time (realtime)."""
        return float(self.plant.time_s) if self._sim_basis else time.monotonic()

    def _advance(self, n: int) -> dict[str, float]:
        """Advance ``n`` base steps, watchdog, publishing and coupling on exact steps."""
        plant = self.plant
        remaining = int(n)
        meas = self._last
        while remaining > 0:
            k = remaining
            to_pub = self.stream_every - (self.steps % self.stream_every)
            k = min(k, to_pub)
            if self.coupling is not None:
                per = self.coupling.period_steps
                k = min(k, per - (self.steps % per))
            if self._sim_basis and self.watchdog.armed:
                d = self.watchdog.deadline or float(plant.time_s)
                left = math.floor((d - float(plant.time_s)) / self.dt_s + 1e-9) + 1
                k = max(1, min(k, left))
            t0 = time.perf_counter()
            meas = plant.step(k)
            self.step_cost.add((time.perf_counter() - t0) / k)
            self.steps += k
            remaining -= k
            if self.watchdog.armed and self.watchdog.expired(self._now()):
                if self.config.clock != "lockstep":  # (lockstep: called from a command)
                    self._idle(0.0)  # a heartbeat may be waiting in the inbox after a stall
                if self.watchdog.armed and self.watchdog.expired(self._now()):
                    self._trip()
            if self.coupling is not None and self.steps % self.coupling.period_steps == 0:
                self.coupling.exchange(plant, meas)
            if self.steps % self.stream_every == 0:
                self._last = meas
                self._publish(meas)
        self._last = meas
        return meas

    def _measurement(self, meas: dict[str, float]) -> P.Measurement:
        return P.Measurement(
            float(meas.get("time_s", self.plant.time_s)),
            self.steps,
            self.revision,
            self.state,
            bool(self.plant.safe),
            P.values_from(meas, self.layout.signals),
            layout=self.layout.layout_id,
        )

    def _publish(self, meas: dict[str, float]) -> None:
        m = self._measurement(meas)
        for t in self.transports:
            t.publish(m)
        self.counters["published"] += 1

    def _trip(self) -> None:
        now = self._now()
        self.watchdog.trip(now)
        self.state = P.State.TRIPPED
        self.plant.enter_safe_state(fuel_ramp_s=self.config.fuel_ramp_s)
        self._coupling_hook("safe")
        log.warning(
            "watchdog tripped at %.3f s (%s time): no heartbeat for %.0f ms; plant in "
            "safe state (latched until reset and arm)",
            now,
            "sim" if self._sim_basis else "wall",
            self.watchdog.timeout_s * 1e3,
        )
        if self.on_trip is not None:
            self.on_trip(now)

    # -- commands -----------------------------------------------------------------------------
    def _handle(self, inbound: Inbound) -> None:
        msg = inbound.message
        name = type(msg).__name__
        self.counters[f"cmd.{name}"] += 1
        try:
            reply = self._dispatch(inbound, msg)
        except SignalError as exc:
            code = P.Code.UNKNOWN_SIGNAL if "unknown" in str(exc) else P.Code.BAD_VALUE
            reply = P.Reply(inbound.counter, code, str(exc))
        except (ConfigError, ValueError) as exc:
            reply = P.Reply(inbound.counter, P.Code.BAD_VALUE, str(exc))
        except PlantError as exc:
            reply = P.Reply(inbound.counter, P.Code.PLANT_ERROR, str(exc))
        except TransportError as exc:  # the coupling's engine link (split operation)
            reply = P.Reply(inbound.counter, P.Code.PLANT_ERROR, f"engine link: {exc}")
        if reply is not None:
            if not reply.ok:
                self.counters[f"refused.{P.Code(reply.code).name.lower()}"] += 1
            inbound.transport.reply(inbound, reply)

    def _dispatch(self, inbound: Inbound, msg: Any) -> P.Reply | None:
        c = inbound.counter
        if isinstance(msg, P.Heartbeat):
            self.watchdog.feed(self._now())
            return None if msg.no_reply else P.Reply(c, body={"state": self.state.name.lower()})
        if isinstance(msg, P.SetPoint):
            return self._setpoint(c, msg)
        if isinstance(msg, P.Step):
            if self.config.clock == "lockstep" and msg.setpoint is not None:
                r = self._setpoint(c, msg.setpoint)
                if not r.ok:
                    return r
            return self._step(c, msg.n)
        if isinstance(msg, P.StatusRequest):
            return P.Reply(c, body=self.status())
        if isinstance(msg, P.Arm):
            return self._arm(c)
        if isinstance(msg, P.Disarm):
            if self.state == P.State.ARMED:
                self.watchdog.disarm()
                self.state = P.State.DISARMED
                self.plant.enter_safe_state(fuel_ramp_s=self.config.fuel_ramp_s)
                self._coupling_hook("safe")
            return P.Reply(c, body={"state": self.state.name.lower()})
        if isinstance(msg, P.Reset):
            if self.state == P.State.ARMED:
                return P.Reply(c, P.Code.BAD_REQUEST, "reset refused while armed: disarm first")
            self.watchdog.reset()
            self.state = P.State.DISARMED
            if msg.simulation:
                self.plant.reset()
                self.steps = 0
                self._last = dict(self.plant.measured())
                if not self.plant.safe:
                    self.plant.enter_safe_state(fuel_ramp_s=self.config.fuel_ramp_s)
            return P.Reply(c, body={"state": self.state.name.lower()})
        if isinstance(msg, P.Subscribe):
            inbound.transport.subscribe(inbound.peer, msg.on)
            return P.Reply(c, body={"subscribed": msg.on, "stream_hz": self.config.stream_hz})
        if isinstance(msg, P.Hello):
            body = self.info()
            body.update(inbound.transport.new_session(inbound.peer))
            return P.Reply(c, body=body)
        return P.Reply(c, P.Code.UNSUPPORTED, f"{type(msg).__name__} is not a command")

    def _arm(self, c: int) -> P.Reply:
        if self.state == P.State.TRIPPED:
            return P.Reply(c, P.Code.TRIPPED, "watchdog tripped: send reset, then arm")
        if self.state == P.State.DISARMED:
            if self.plant.safe:
                self.plant.clear_safe_state()
            self.watchdog.arm(self._now())
            self.state = P.State.ARMED
            self._coupling_hook("arm")
        return P.Reply(c, body={"state": self.state.name.lower()})

    def _coupling_hook(self, name: str) -> None:
        hook = getattr(self.coupling, name, None) if self.coupling is not None else None
        if hook is not None:
            hook()

    def _refuse_unless_armed(self, c: int) -> P.Reply | None:
        if self.state == P.State.TRIPPED:
            return P.Reply(c, P.Code.TRIPPED, "watchdog tripped: send reset, then arm")
        if self.state != P.State.ARMED:
            return P.Reply(c, P.Code.NOT_ARMED, "set-points are refused until the plant is armed")
        return None

    def _setpoint(self, c: int, sp: P.SetPoint) -> P.Reply:
        refused = self._refuse_unless_armed(c)
        if refused is not None:
            return refused
        names = [n for n, _ in sp.overrides]
        if isinstance(sp.clear_overrides, tuple):
            names += list(sp.clear_overrides)
        allowed = self.setpoint_names
        for n in names:
            if n not in allowed:
                valid = ", ".join(allowed)
                what = "unknown signal" if n not in BY_NAME else "signal"
                return P.Reply(
                    c, P.Code.UNKNOWN_SIGNAL, f"{what} {n!r} cannot be overridden; valid: {valid}"
                )
        check_values(dict(sp.overrides), allowed)
        for f in P._SP_FIELDS:
            v = getattr(sp, f)
            if v is not None and not math.isfinite(v):
                return P.Reply(c, P.Code.BAD_VALUE, f"{f}: value {v} is not finite")
        kw = sp.to_inputs()
        result = self.plant.set_inputs(**kw) or {}
        self.watchdog.feed(self._now())
        self.revision += 1
        body = {k: list(v) for k, v in result.items()}
        body["revision"] = self.revision
        body.setdefault("clamped", [])
        return P.Reply(c, body=body)

    def _step(self, c: int, n: int) -> P.Reply:
        if self.config.clock != "lockstep":
            return P.Reply(
                c,
                P.Code.WRONG_CLOCK,
                f"step is a lockstep command; this plant runs the {self.config.clock} clock",
            )
        if self.state == P.State.ARMED:
            self.watchdog.feed(self._now())
        self.clock.ticks += 1
        meas = self._advance(n)
        return P.Reply(c, measurement=self._measurement(meas))

    # -- reporting ----------------------------------------------------------------------------
    def info(self) -> dict[str, Any]:
        """Static description (HELLO reply body)."""
        body: dict[str, Any] = {
            "server": "hil-calibrate plant",
            "protocol": P.VERSION,
            "clock": self.config.clock,
            "rate_hz": self.rate_hz,
            "dt_s": self.dt_s,
            "stream_hz": self.rate_hz / self.stream_every,
            "watchdog_s": self.config.watchdog_s,
            "max_speedup": self.config.max_speedup,
            "part": self.config.part,
            "model": self.config.model,
            "layout": self.layout.layout_id,
            "state": self.state.name.lower(),
        }
        if self.layout is not P.DEFAULT_LAYOUT:
            body["signals"] = list(self.layout.signals)
            body["setpoints"] = list(self.setpoint_names)
        return body

    def limit_flags(self) -> list[str]:
        """Signals of the last sample outside their range (the dictionary's, or the plant's own)."""
        out = []
        for name, v in self._last.items():
            rng = self._ranges.get(name)
            if (
                rng is not None
                and isinstance(v, float)
                and math.isfinite(v)
                and not (rng[0] <= v <= rng[1])
            ):
                out.append(name)
        return sorted(out)

    def statistics(self) -> dict[str, Any]:
        """Executive and link statistics (also printed at shutdown)."""
        wall = time.monotonic() - self._t_start_wall if self._t_start_wall else 0.0
        sim = float(self.plant.time_s)
        out: dict[str, Any] = {
            "steps": self.steps,
            "time_s": round(sim, 6),
            "wall_s": round(wall, 3),
            "speedup": round(self.steps * self.dt_s / wall, 3) if wall > 0 else None,
            "pacing": self.clock.stats(),
            "step_cost_us": self.step_cost.summary(),
            "commands": {k: v for k, v in self.counters.items()},
            "transports": {t.address: t.stats() for t in self.transports},
            "watchdog_trips": self.watchdog.trips,
        }
        exe = getattr(self.plant, "stats", None)
        if callable(exe):
            with contextlib.suppress(TypeError, ToolkitError):
                out["executive"] = exe()
        if self.coupling is not None:
            out["coupling"] = self.coupling.stats()
        return out

    def status(self) -> dict[str, Any]:
        """State machine, watchdog, limit flags and statistics (STATUS reply body)."""
        return {
            "state": self.state.name.lower(),
            "safe": bool(self.plant.safe),
            "clock": self.config.clock,
            "part": self.config.part,
            "revision": self.revision,
            "watchdog": dict(
                self.watchdog.stats(self._now()), basis="sim" if self._sim_basis else "wall"
            ),
            "limits": self.limit_flags(),
            "stats": self.statistics(),
        }
