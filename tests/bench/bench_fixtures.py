"""Shared helpers of the bench tests: a small campaign and plan."""

from __future__ import annotations

import pandas as pd

SMALL_TOML = """
[campaign]
name = "bench-small"
seed = 3

[plant]
address = "inproc"

[factors.soi_deg]
low = -2.0
high = 10.0

[factors.egr_pct]
low = 0.0
high = 40.0

[[operating_points]]
speed_rpm = 1500.0
torque_nm = 80.0

[[operating_points]]
speed_rpm = 2000.0
torque_nm = 120.0

[bench]
settle_s = 0.5
window_s = 0.6
measure_s = 0.4
timeout_s = 8.0
"""


def small_plan(n_per_op: int = 3) -> pd.DataFrame:
    """A hand-made plan over the small campaign (two operating points)."""
    rows = []
    pid = 0
    for op, (n, tq) in enumerate([(1500.0, 80.0), (2000.0, 120.0)]):
        for k in range(n_per_op):
            rows.append(
                {
                    "point_id": pid,
                    "op_id": op,
                    "speed_rpm": n,
                    "torque_nm": tq,
                    "soi_deg": -2.0 + 4.0 * k,
                    "egr_pct": 10.0 * k,
                    "stage": 0,
                    "order": pid,
                }
            )
            pid += 1
    return pd.DataFrame(rows)


class FakeLinkDown(OSError):
    """Raised by the synthetic plant to emulate a lost link."""


class SyntheticPlant:
    """A small first-order engine stand-in with known steady responses (lockstep client).

    Steady responses (what the limit tests rely on)::

        torque = demand * (1 - 0.004 * (soi - 4)^2)        (fuel_mg = 0.25 * demand)
        t_exh  = 250 + 1.5 * torque + 4 * egr - 6 * soi    (sensor lag tau 0.8 s)
        pcp    = 60 + 0.4 * torque + 6 * soi               (tau 0.02 s)

    Implements the PlantClient methods the bench uses; ``fail_at`` lists sim times at which
    ``step`` raises a TransportError once (a lost link).
    """

    dt = 0.01

    def __init__(self, *, seed: int = 0, noise: float = 0.2, fail_at=(), oscillate=False):
        import numpy as np

        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.t = 0.0
        self.speed = 800.0
        self.torque = 0.0
        self.texh = 250.0
        self.pcp = 60.0
        self.demand = 0.0
        self.speed_set = 800.0
        self.overrides: dict[str, float] = {}
        self.armed = False
        self.fail_at = sorted(fail_at)
        self.oscillate = oscillate
        self.connects = 0
        self.calls: list[str] = []
        self.history: list[tuple[float, float, float]] = []  # t, true pcp, true t_exh

    # client API -----------------------------------------------------------------
    def connect(self):
        self.connects += 1
        return self

    def arm(self):
        self.armed = True
        self.calls.append("arm")

    def disarm(self):
        self.armed = False
        self.calls.append("disarm")

    def reset(self):
        self.calls.append("reset")

    def heartbeat(self):
        pass

    def status(self):
        return {"state": "armed" if self.armed else "disarmed", "safe": False}

    def close(self):
        self.calls.append("close")

    def set(
        self,
        *,
        dyno_mode=None,
        dyno_value=None,
        torque_demand_nm=None,
        overrides=None,
        clear_overrides=False,
        **_,
    ):
        from plant.errors import BenchError

        if not self.armed:
            raise BenchError("set-point before arm")
        if dyno_value is not None:
            self.speed_set = float(dyno_value)
        if torque_demand_nm is not None:
            self.demand = float(torque_demand_nm)
        if clear_overrides:
            self.overrides = {}
        if overrides:
            self.overrides.update({k: float(v) for k, v in overrides.items()})

    def step(self, n=10):
        from plant.errors import TransportError

        if self.fail_at and self.t >= self.fail_at[0]:
            self.fail_at.pop(0)
            raise TransportError("synthetic link down")
        for _ in range(max(1, n // 10)):
            self._advance()
        return self.measured()

    def _advance(self):
        import math

        self.t += self.dt
        soi = self.overrides.get("soi_deg", 4.0)
        egr = self.overrides.get("egr_pct", 10.0)
        eff = 1.0 - 0.004 * (soi - 4.0) ** 2
        a = self.dt
        demand = 0.0 if getattr(self, "_safe", False) else self.demand
        if "fuel_mg" in self.overrides:  # a fuel override replaces the torque-to-fuel map
            demand = self.overrides["fuel_mg"] / 0.25
        self.speed += (self.speed_set - self.speed) * min(1.0, a / 0.1)
        self.torque += (demand * eff - self.torque) * min(1.0, a / 0.05)
        texh_ss = 250 + 1.5 * self.torque + 4 * egr - 6 * soi
        if self.oscillate:
            texh_ss += 30 * math.sin(2 * math.pi * 0.2 * self.t)
        self.texh += (texh_ss - self.texh) * min(1.0, a / 0.8)
        pcp_ss = 60 + 0.4 * self.torque + 6 * soi
        self.pcp += (pcp_ss - self.pcp) * min(1.0, a / 0.02)
        self.history.append((self.t, self.pcp, self.texh))

    def measured(self):
        r = self.rng.normal(0.0, self.noise, 4)
        return {
            "time_s": self.t,
            "speed_rpm": self.speed + 2 * r[0],
            "torque_nm": self.torque + r[1],
            "t_exh_c": self.texh + r[2],
            "pcp_bar": self.pcp + r[3],
            "fuel_mg": self.overrides.get("fuel_mg", 0.25 * self.demand),
            "nox_g_h": 5 + 0.1 * self.torque + 2 * self.overrides.get("soi_deg", 4.0),
            "soi_deg": self.overrides.get("soi_deg", 4.0),
            "egr_pct": self.overrides.get("egr_pct", 10.0),
        }


class SyntheticPlantModel(SyntheticPlant):
    """The same synthetic engine behind the ``plant.executive.Plant`` API, so that a real
    :class:`plant.link.server.PlantServer` (in-process, UDP) can serve it."""

    dt_s = 0.01

    def __init__(self, **kw):
        super().__init__(**kw)
        self._safe = False

    @property
    def time_s(self):
        return self.t

    @property
    def safe(self):
        return self._safe

    def enter_safe_state(self, fuel_ramp_s=0.5):
        self._safe = True

    def clear_safe_state(self):
        self._safe = False

    def reset(self, state=None):
        self.__init__(seed=0, noise=self.noise)

    def snapshot(self):
        return None

    def truth(self):
        return self.measured()

    def set_inputs(
        self,
        *,
        dyno_mode=None,
        dyno_value=None,
        torque_demand_nm=None,
        pedal_pct=None,
        overrides=None,
        clear_overrides=False,
        **_,
    ):
        if dyno_value is not None:
            self.speed_set = float(dyno_value)
        if torque_demand_nm is not None:
            self.demand = float(torque_demand_nm)
        if clear_overrides is True:
            self.overrides = {}
        elif clear_overrides:
            for k in clear_overrides:
                self.overrides.pop(k, None)
        if overrides:
            self.overrides.update({k: float(v) for k, v in overrides.items()})
        return {"clamped": []}

    def step(self, n=1):
        for _ in range(n):
            self._advance()
        return self.measured()


class UdpProxy:
    """A loopback UDP forwarder between one client and a server that can cut the link.

    ``blocked = True`` drops every datagram in both directions (a lost link) until it is set
    back to False. Thread started in :meth:`start`, stopped and joined in :meth:`stop`.
    """

    def __init__(self, server_port: int) -> None:
        import socket
        import threading

        self.server = ("127.0.0.1", server_port)
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.port = self.front.getsockname()[1]
        self.blocked = False
        self.dropped = 0
        self._client = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="udp-proxy", daemon=True)

    @property
    def address(self) -> str:
        return f"udp://127.0.0.1:{self.port}"

    def start(self) -> UdpProxy:
        self._thread.start()
        return self

    def _loop(self) -> None:
        import select

        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for sock in ready:
                data, addr = sock.recvfrom(65536)
                if self.blocked:
                    self.dropped += 1
                    continue
                if sock is self.front:
                    self._client = addr
                    self.back.sendto(data, self.server)
                elif self._client is not None:
                    self.front.sendto(data, self._client)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.front.close()
        self.back.close()
