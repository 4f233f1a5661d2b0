"""Split operation: a vehicle-only plant coupled to an engine over the plant protocol.

The seed paper's HiL set-up: the clutch / gearbox / vehicle / driver model runs in one
process (``python -m plant serve --part vehicle``), the engine (simulated by
``python -m plant serve --part engine``, or a real engine bench controller speaking
``plant/link/PROTOCOL.md``) in another, and the two exchange speed and torque every link period
(``link_hz`` in simulation time: 10, 100 or 1000 Hz).

In both modes the vehicle part integrates its own copy of the crankshaft (engine inertia)
driven by the engine's measured torque, through clutch, gearbox and vehicle (the executive's
vehicle-part n-alpha mode); the driver's pedal goes to the engine's ECU.

* **M-alpha**: the engine's dyno runs in torque mode and gets the load torque
  ``T_load = T_clutch + K (n_engine - n_vehicle)``: the clutch torque on the vehicle's
  crankshaft plus a speed synchronisation term (a virtual shaft) with
  ``K = J_e / tau``, ``tau = max(2 / link_hz, 20 ms)``, that pulls the engine's speed onto the
  vehicle model's crankshaft speed within a few link periods. Computing the load torque from
  the *measured* engine acceleration instead would be unstable with a locked clutch at any
  link delay (the reflected vehicle inertia is several times the engine's), which is why the
  vehicle side keeps the inertia and the link carries torque. The vehicle receives the
  engine's measured speed and torque.
* **n-alpha**: the engine's dyno holds the vehicle model's crankshaft speed (speed mode);
  the vehicle receives the measured torque.

:class:`EngineCoupling` is the vehicle side. It is a :class:`plant.link.client.PlantClient` of the
engine server: against a ``lockstep`` engine every exchange is SETPOINT + STEP(link period)
(deterministic co-simulation; the two plants advance in turns); against a ``realtime`` or
``fast`` engine it sends the SETPOINT (without waiting for the reply, so the vehicle's
real-time loop never blocks on the link) and uses the newest streamed sample.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

from plant.errors import ConfigError, RemoteError, TransportError
from plant.link.client import PlantClient
from plant.link.pacing import LatencyStats

log = logging.getLogger(__name__)

MODES = ("m-alpha", "n-alpha")
#: Shortest time constant of the M-alpha speed synchronisation.
SYNC_TAU_MIN_S = 0.02


def _engine_inertia(model: str) -> float:
    """Crankshaft inertia (kg m^2) of an engine preset."""
    from plant.models import engine

    return float(engine.preset(model)[engine.PARAM_INDEX["j_e"]])


class EngineCoupling:
    """Vehicle side of the split operation (plugs into :class:`plant.link.server.PlantServer`).

    Parameters
    ----------
    client : PlantClient
        Connected to the engine server (owned: closed by :meth:`close`).
    mode : {"m-alpha", "n-alpha"}
        Coupling mode.
    link_hz : float
        Exchange rate in simulation time; the vehicle's step must divide the link period.
    dt_s : float
        The vehicle plant's base step.
    engine_inertia_kgm2 : float, optional
        Crankshaft inertia for the synchronisation gain (default: from the engine's preset).
    reset_engine : bool
        A ``lockstep`` (simulated) engine is reset to its initial state when the coupling
        starts, so every co-simulation starts from the same point.
    """

    def __init__(
        self,
        client: PlantClient,
        *,
        mode: str = "m-alpha",
        link_hz: float = 100.0,
        dt_s: float = 1e-3,
        engine_inertia_kgm2: float | None = None,
        reset_engine: bool = True,
    ) -> None:
        if mode not in MODES:
            raise ConfigError(
                f"coupling mode {mode!r} is not one of {', '.join(MODES)}", key="coupling"
            )
        if not (math.isfinite(link_hz) and link_hz > 0):
            raise ConfigError(f"link rate {link_hz} Hz must be positive", key="link_hz")
        steps = round(1.0 / (link_hz * dt_s))
        if steps < 1 or abs(steps * dt_s * link_hz - 1.0) > 1e-6:
            raise ConfigError(
                f"link rate {link_hz:g} Hz is not a whole number of {dt_s * 1e3:g} ms steps",
                key="link_hz",
            )
        if engine_inertia_kgm2 is None:
            engine_inertia_kgm2 = _engine_inertia(str(client.info.get("model", "pc-2.0")))
        self.client = client
        self.reset_engine = bool(reset_engine)
        self.mode = mode
        self.link_hz = float(link_hz)
        self.period_steps = int(steps)
        self.dt_s = float(dt_s)
        self.lockstep = client.info.get("clock") == "lockstep"
        engine_dt = float(client.info.get("dt_s") or dt_s)
        self.engine_steps = max(1, round(self.period_steps * dt_s / engine_dt))
        self.exchanges = 0
        self.round_trip = LatencyStats()
        self.engine_speed_rpm = math.nan
        self.engine_torque_nm = math.nan
        self._armed = False
        self._first = True
        tau = max(2.0 / self.link_hz, SYNC_TAU_MIN_S)
        #: Speed synchronisation gain (Nm per rpm) of the M-alpha load torque.
        self.k_sync = engine_inertia_kgm2 / tau * (2.0 * math.pi / 60.0)

    @classmethod
    def connect(
        cls,
        address: str,
        *,
        mode: str = "m-alpha",
        link_hz: float = 100.0,
        dt_s: float = 1e-3,
        timeout_s: float = 2.0,
        key: bytes | None = None,
    ) -> EngineCoupling:
        """Connect to the engine server at ``address`` and arm it."""
        client = PlantClient.connect(address, timeout_s=timeout_s, key=key)
        try:
            if client.info.get("part") == "vehicle":
                raise ConfigError(f"{address} serves a vehicle part, not an engine", key="engine")
            self = cls(client, mode=mode, link_hz=link_hz, dt_s=dt_s)
            self._arm()
        except BaseException:
            client.close()
            raise
        return self

    def arm(self) -> None:
        """The vehicle side was armed: (re-)arm the engine."""
        if not self._armed:
            self._arm()

    def _arm(self) -> None:
        st = self.client.status()
        if self.lockstep and self.reset_engine:
            # co-simulation start: the engine from its initial state (idling, unloaded)
            if st.get("state") == "armed":
                self.client.disarm()
            self.client.reset(simulation=True)
        elif st.get("state") == "tripped":
            self.client.reset()
        self.client.arm()
        self._armed = True

    def exchange(self, plant: Any, measured: dict[str, float]) -> None:
        """One link exchange: vehicle outputs to the engine, engine measurements back.

        Parameters
        ----------
        plant : Plant
            The vehicle part (receives ``engine_speed_rpm`` / ``engine_torque_nm``).
        measured : dict
            Its latest ``measured()`` (``torque_nm`` = load torque in M-alpha, ``speed_rpm``
            = speed set-point in n-alpha, ``pedal_pct`` = driver's pedal).
        """
        t0 = time.perf_counter()
        if self._first:
            # the vehicle part integrates the crankshaft with the measured engine torque
            # (its n-alpha mode) in both couplings; see the module docstring
            plant.set_inputs(dyno_mode="speed")
            self._first = False
        pedal = float(measured.get("pedal_pct", 0.0))
        n_v = float(measured["speed_rpm"])
        if self.mode == "m-alpha":
            load = float(measured["torque_nm"])  # clutch torque on the vehicle's crankshaft
            if math.isfinite(self.engine_speed_rpm):
                load += self.k_sync * (self.engine_speed_rpm - n_v)
            sp = {"dyno_mode": "torque", "dyno_value": load}
        else:
            sp = {"dyno_mode": "speed", "dyno_value": n_v}
        try:
            if self.lockstep:
                extra = dict(pedal_pct=pedal, **sp) if self._armed else {}
                m = self.client.step(self.engine_steps, **extra)
            else:
                if self._armed:  # do not block the real-time loop on the reply
                    self.client.set(pedal_pct=pedal, wait=False, **sp)
                m = self.client.latest()
        except RemoteError as exc:
            raise TransportError(f"engine refused the coupling set-point: {exc}") from exc
        self.engine_speed_rpm = float(m.values["speed_rpm"])
        self.engine_torque_nm = float(m.values["torque_nm"])
        plant.set_inputs(
            engine_speed_rpm=self.engine_speed_rpm, engine_torque_nm=self.engine_torque_nm
        )
        self.exchanges += 1
        self.round_trip.add(time.perf_counter() - t0)

    def safe(self) -> None:
        """The vehicle side tripped: put the engine into its safe state too."""
        if self._armed:
            try:
                self.client.disarm()
            except (TransportError, RemoteError) as exc:
                log.warning("could not disarm the engine: %s", exc)
            self._armed = False

    def stats(self) -> dict[str, Any]:
        """Exchanges, mode, rate and exchange round-trip times."""
        return {
            "mode": self.mode,
            "link_hz": self.link_hz,
            "exchanges": self.exchanges,
            "engine_lockstep": self.lockstep,
            "round_trip": self.round_trip.summary(),
            "engine_speed_rpm": self.engine_speed_rpm,
            "engine_torque_nm": self.engine_torque_nm,
        }

    def close(self) -> None:
        """Disarm the engine (best effort) and close the link."""
        if not self.client.closed:
            self.safe()
            self.client.close()
