"""The seed's aero-engine speed loop as blocks (../shared/reference/fmi_cosim_002.md).

Loop: profile (PLA, mode) -> speed controller (PI, 5 ms) -> LVDT inner loop (1 ms) -> fuel
actuator (servo valve, metering piston, LVDT) -> engine (single-spool JT9D stand-in) -> speed
sensor (60-tooth phonic wheel, conditioning circuit, rising-edge period timer) -> controller.
Every value marked ASSUMED in the reference is a parameter here with the reference's value as
its default. The engine, actuator and sensor blocks are exported as FMUs for the all-FMU run
(:mod:`plant.fmu.export`); the controller stays native as in the paper.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
from scipy.signal import lfilter

from plant.errors import ConfigError
from plant.fmu.blocks import Block, Port, register

K_N = 3650.0 / math.sqrt(2.0)  # rpm/sqrt(kg/s): 3650 rpm at 2.0 kg/s
PLA_DEG = (20.0, 45.0, 70.0, 90.0)
PLA_RPM = (1000.0, 2000.0, 3000.0, 3600.0)


def tau_engine(n: float, p: dict[str, float]) -> float:
    """Spool time constant: 2.5 s at rest, 1.0 s at full speed (reference 2.1)."""
    nf = p["n_full_rpm"]
    return p["tau_full_s"] + (p["tau_rest_s"] - p["tau_full_s"]) * (1.0 - min(max(n, 0.0), nf) / nf)


@register
class Engine(Block):
    kind = "jt9d-engine"
    description = "single-spool JT9D stand-in: dN/dt = (K_n sqrt(Wf) - N)/tau(N)"
    inputs = (Port("wf_kg_s", "kg/s", 0.0, "fuel flow"),)
    outputs = (Port("n1_rpm", "rpm", 0.0, "fan (LP) spool speed"),)
    parameters: ClassVar[dict[str, float]] = {
        "k_n": K_N,
        "n_full_rpm": 3650.0,
        "tau_rest_s": 2.5,
        "tau_full_s": 1.0,
        "n0_rpm": 0.0,
    }

    def reset(self) -> None:
        self.y["n1_rpm"] = self.p["n0_rpm"]

    def step(self, t: float, h: float) -> None:
        # exponential update with tau frozen over the step (reference 2.1)
        n = self.y["n1_rpm"]
        n_ss = self.p["k_n"] * math.sqrt(max(self.u["wf_kg_s"], 0.0))
        self.y["n1_rpm"] = n + (n_ss - n) * (1.0 - math.exp(-h / tau_engine(n, self.p)))


@register
class FuelActuator(Block):
    kind = "fuel-actuator"
    description = "servo valve lag, metering piston, constant-dP flow, LVDT demodulator"
    inputs = (Port("i_cmd_ma", "mA", 0.0, "servo-valve current command"),)
    outputs = (
        Port("lvdt_pos_mm", "mm", 0.0, "piston position"),
        Port("lvdt_meas_mm", "mm", 0.0, "LVDT reading"),
        Port("servo_current_ma", "mA", 0.0, "servo-valve current"),
        Port("wf_kg_s", "kg/s", 0.0, "fuel flow"),
    )
    parameters: ClassVar[dict[str, float]] = {
        "i_max_ma": 10.0,
        "tau_sv_s": 0.005,
        "k_v": 10.0,  # mm/s per mA
        "x_max_mm": 20.0,
        "wf_max_kg_s": 2.5,
        "tau_lvdt_s": 0.001,
        "lvdt_bits": 0.0,  # 0: no quantisation; 12 in the HIL emulation
        "x0_mm": 0.0,
    }

    def check(self) -> None:
        for k in ("tau_sv_s", "tau_lvdt_s", "x_max_mm", "i_max_ma"):
            if not self.p[k] > 0:
                raise ConfigError(f"block {self.name!r}: {k} must be positive", key=k)

    def reset(self) -> None:
        self.x = min(max(self.p["x0_mm"], 0.0), self.p["x_max_mm"])
        self.i_sv = 0.0
        self.x_meas = self.x
        self._out()

    def _out(self) -> None:
        p = self.p
        xm = self.x_meas
        bits = int(p["lvdt_bits"])
        if bits > 0:
            q = p["x_max_mm"] / (2**bits - 1)
            xm = round(xm / q) * q
        y = self.y
        y["lvdt_pos_mm"] = self.x
        y["lvdt_meas_mm"] = xm
        y["servo_current_ma"] = self.i_sv
        y["wf_kg_s"] = p["wf_max_kg_s"] * self.x / p["x_max_mm"]

    def step(self, t: float, h: float) -> None:
        p = self.p
        i_c = min(max(self.u["i_cmd_ma"], -p["i_max_ma"]), p["i_max_ma"])
        a = math.exp(-h / p["tau_sv_s"])
        # exact integral of the lagged current over the step
        integral = i_c * h + (self.i_sv - i_c) * p["tau_sv_s"] * (1.0 - a)
        self.i_sv = i_c + (self.i_sv - i_c) * a
        self.x = min(max(self.x + p["k_v"] * integral, 0.0), p["x_max_mm"])
        b = math.exp(-h / p["tau_lvdt_s"])
        self.x_meas = b * self.x_meas + (1.0 - b) * self.x
        self._out()


class _Sampled(Block):
    """A block that computes every ``period_s`` (a whole number of communication steps)."""

    def every(self) -> int:
        n = round(self.p["period_s"] / self.h)
        if n < 1 or abs(n * self.h - self.p["period_s"]) > 1e-9 * self.p["period_s"]:
            raise ConfigError(
                f"block {self.name!r}: period_s {self.p['period_s']:g} is not a whole number of "
                f"communication steps of {self.h:g} s",
                key="period_s",
            )
        return n

    def reset(self) -> None:
        self._every = self.every()

    def step(self, t: float, h: float) -> None:
        if self.k % self._every == 0:
            self.sample(t, self._every * h)

    def sample(self, t: float, period: float) -> None:
        raise NotImplementedError


@register
class LvdtLoop(_Sampled):
    kind = "lvdt-loop"
    description = "EEC inner position loop: i_cmd = K_x (x_dmd - x_meas), limited"
    inputs = (Port("x_dmd_mm", "mm"), Port("x_meas_mm", "mm"))
    outputs = (Port("i_cmd_ma", "mA"),)
    parameters: ClassVar[dict[str, float]] = {"k_x": 2.0, "i_max_ma": 10.0, "period_s": 0.001}
    feedthrough: ClassVar[dict[str, tuple[str, ...]]] = {"i_cmd_ma": ("x_dmd_mm", "x_meas_mm")}

    def sample(self, t: float, period: float) -> None:
        i = self.p["k_x"] * (self.u["x_dmd_mm"] - self.u["x_meas_mm"])
        self.y["i_cmd_ma"] = min(max(i, -self.p["i_max_ma"]), self.p["i_max_ma"])


@register
class SampleHold(_Sampled):
    kind = "sample-hold"
    description = "DAQ channel: sample every period_s, output the sample of the previous frame"
    inputs = (Port("u"),)
    outputs = (Port("y"),)
    parameters: ClassVar[dict[str, float]] = {"period_s": 0.005, "delay_frames": 1.0}

    def reset(self) -> None:
        super().reset()
        self._fifo = [self.u["u"]] * int(self.p["delay_frames"])
        self.y["y"] = self.u["u"]

    def sample(self, t: float, period: float) -> None:
        self._fifo.append(self.u["u"])
        self.y["y"] = self._fifo.pop(0)


@register
class Profile(Block):
    kind = "speed-profile"
    description = "the reference test profile: open-loop ramp and hold, PLA steps, open loop"
    outputs = (
        Port("pla_deg", "deg", PLA_DEG[0]),
        Port("closed_loop", "", 0.0),
        Port("x_open_mm", "mm", 0.0),
    )
    parameters: ClassVar[dict[str, float]] = {
        "x_start_mm": 1.20,
        "t_ramp_s": 10.0,
        "t_closed_s": 15.0,
        "t_45_s": 20.0,
        "t_70_s": 30.0,
        "t_90_s": 40.0,
        "t_back_s": 50.0,
        "t_open_s": 60.0,
    }

    def values(self, t: float) -> tuple[float, float, float]:
        p = self.p
        if t < p["t_closed_s"] - 1e-12:
            return PLA_DEG[0], 0.0, p["x_start_mm"] * min(t / p["t_ramp_s"], 1.0)
        if t >= p["t_open_s"] - 1e-12:
            return PLA_DEG[1], 0.0, 0.0
        for key, pla in (("t_back_s", 45.0), ("t_90_s", 90.0), ("t_70_s", 70.0), ("t_45_s", 45.0)):
            if t >= p[key] - 1e-12:
                return pla, 1.0, 0.0
        return PLA_DEG[0], 1.0, 0.0

    def reset(self) -> None:
        self._set(self.t0)

    def _set(self, t: float) -> None:
        self.y["pla_deg"], self.y["closed_loop"], self.y["x_open_mm"] = self.values(t)

    def step(self, t: float, h: float) -> None:
        self._set(t + h)


@register
class SpeedController(_Sampled):
    kind = "speed-controller"
    description = "EEC speed law: PLA -> rate-limited reference, filtered PI scheduled on speed"
    inputs = (
        Port("pla_deg", "deg", PLA_DEG[0]),
        Port("closed_loop", ""),
        Port("x_open_mm", "mm"),
        Port("n1_meas_rpm", "rpm"),
    )
    outputs = (
        Port("lvdt_dmd_mm", "mm"),
        Port("n1_ref_rpm", "rpm"),
        Port("n1_filt_rpm", "rpm"),
        Port("kp_mm_rpm", "mm/rpm"),
        Port("ki_mm_rpm_s", "mm/(rpm.s)"),
    )
    parameters: ClassVar[dict[str, float]] = {
        "period_s": 0.005,
        "rate_rpm_s": 400.0,
        "tau_filt_s": 0.02,
        "tau_cl_s": 0.5,
        "k_n": K_N,
        "wf_per_mm": 0.125,
        "x_min_mm": 0.5,
        "x_max_mm": 20.0,
        "n_sched_lo_rpm": 600.0,
        "n_sched_hi_rpm": 3650.0,
        "open_ramp_s": 5.0,
        "n_full_rpm": 3650.0,
        "tau_rest_s": 2.5,
        "tau_full_s": 1.0,
    }
    feedthrough: ClassVar[
        dict[str, tuple[str, ...]]
    ] = {}  # the PI output is computed from the filtered (lagged) speed

    def reset(self) -> None:
        super().reset()
        self.closed = False
        self.was_closed = False
        self.n_f = self.u["n1_meas_rpm"]
        self.n_ref = self.n_f
        self.integ = 0.0
        self.x = self.u["x_open_mm"]
        self.sw_x = 0.0
        self.sw_t = 0.0
        self._out(0.0, 0.0)

    def gains(self, n: float) -> tuple[float, float]:
        """(Kp, Ki) by pole-zero cancellation at speed ``n`` (reference 2.6)."""
        p = self.p
        n = min(max(n, p["n_sched_lo_rpm"]), p["n_sched_hi_rpm"])
        c = p["k_n"] ** 2 * p["wf_per_mm"] / 2.0
        ki = n / (p["tau_cl_s"] * c)
        return tau_engine(n, p) * ki, ki

    def _out(self, kp: float, ki: float) -> None:
        y = self.y
        y["lvdt_dmd_mm"] = self.x
        y["n1_ref_rpm"] = self.n_ref
        y["n1_filt_rpm"] = self.n_f
        y["kp_mm_rpm"] = kp
        y["ki_mm_rpm_s"] = ki

    def sample(self, t: float, period: float) -> None:
        p, u = self.p, self.u
        a = math.exp(-period / p["tau_filt_s"])
        self.n_f = a * self.n_f + (1.0 - a) * u["n1_meas_rpm"]
        closed = u["closed_loop"] > 0.5
        kp = ki = 0.0
        if closed:
            if not self.closed:  # bumpless switch
                self.integ = self.x
                self.n_ref = self.n_f
            target = float(np.interp(u["pla_deg"], PLA_DEG, PLA_RPM))
            d = p["rate_rpm_s"] * period
            self.n_ref += min(max(target - self.n_ref, -d), d)
            e = self.n_ref - self.n_f
            kp, ki = self.gains(self.n_f)
            lo, hi = p["x_min_mm"], p["x_max_mm"]
            self.integ = min(max(self.integ + ki * e * period, lo), hi)
            self.x = min(max(kp * e + self.integ, lo), hi)
            self.was_closed = True
        else:
            if self.closed:
                self.sw_x, self.sw_t = self.x, t
            if self.was_closed:
                f = min((t - self.sw_t) / p["open_ramp_s"], 1.0)
                self.x = self.sw_x + (u["x_open_mm"] - self.sw_x) * f
            else:
                self.x = u["x_open_mm"]
            self.n_ref = self.n_f
        self.closed = closed
        self._out(kp, ki)


@register
class SpeedSensor(Block):
    kind = "speed-sensor"
    description = "phonic wheel, conditioning circuit (faithful mode) and rising-edge timer"
    inputs = (Port("n1_actual_rpm", "rpm"),)
    outputs = (
        Port("n1_meas_rpm", "rpm", 0.0, "speed from the last tooth period"),
        Port("edge_period_ticks", "", 0.0, "counter ticks between the last two rising edges"),
        Port("edge_time_s", "s", -1.0, "time of the last rising edge"),
        Port("edge_count", "", 0.0, "rising edges so far"),
        Port("n1_at_edge_rpm", "rpm", 0.0, "actual speed at the last edge"),
        Port("n1_meas_err_pct", "%", 0.0, "(measured - actual)/actual at the last edge"),
        Port("edge_err_max_pct", "%", 0.0, "max |error| over edges in the error band so far"),
        Port("phonic_wheel_v", "V", 0.0, "pickup voltage (faithful mode)"),
        Port("cond_square_v", "V", 0.0, "comparator output (faithful mode)"),
    )
    parameters: ClassVar[dict[str, float]] = {
        "teeth": 60.0,
        "f_clk_hz": 1e6,
        "timeout_s": 0.1,
        "faithful": 0.0,  # 1: the 1 us analogue chain; 0: event-driven (fast) timer
        "em_v": 2.0,
        "tau1_s": 10e-6,  # R1 C1
        "gain2": 0.5,  # R3/(R2+R3)
        "tau2_s": 5e-6,  # (R2||R3) C2
        "clamp_v": 0.6,
        "amp_gain": 4.0,
        "amp_sat_v": 3.5,
        "hyst_v": 0.2,
        "high_v": 5.0,
        "err_band_lo_rpm": 600.0,  # edges counted in edge_err_max_pct (reference E2)
        "err_band_hi_rpm": 4000.0,
    }

    def reset(self) -> None:
        self.theta = 0.0  # phase in teeth
        self.n_prev = self.u["n1_actual_rpm"]
        self.last_tick: int | None = None
        self.last_edge_t = -math.inf
        self.count = 0
        self.tick_offset = round(self.t0 * self.p["f_clk_hz"])
        if self.p["faithful"] > 0.5:
            self.zi1 = np.zeros(1)
            self.zi2 = np.zeros(1)
            self.comp_high = False
            self.ratio = round(self.h * self.p["f_clk_hz"])
            if abs(self.ratio / self.p["f_clk_hz"] - self.h) > 1e-12:
                raise ConfigError(
                    f"block {self.name!r}: faithful mode needs the step {self.h:g} s to be a "
                    "whole number of clock ticks",
                    key="f_clk_hz",
                )

    def _phase(self, tau: np.ndarray | float, h: float, n0: float, n1: float):
        c = self.p["teeth"] / 60.0
        return self.theta + c * (n0 * tau + (n1 - n0) * tau * tau / (2.0 * h))

    def _edge(self, t_edge: float, tick: int, n_edge: float) -> None:
        y = self.y
        if self.last_tick is not None and tick > self.last_tick:
            m = tick - self.last_tick
            y["edge_period_ticks"] = float(m)
            y["n1_meas_rpm"] = 60.0 * self.p["f_clk_hz"] / (self.p["teeth"] * m)
            y["n1_at_edge_rpm"] = n_edge
            if n_edge > 0.0:
                err = 100.0 * (y["n1_meas_rpm"] - n_edge) / n_edge
                y["n1_meas_err_pct"] = err
                if self.p["err_band_lo_rpm"] <= n_edge <= self.p["err_band_hi_rpm"]:
                    y["edge_err_max_pct"] = max(y["edge_err_max_pct"], abs(err))
        self.last_tick = tick
        self.last_edge_t = t_edge
        self.count += 1
        y["edge_time_s"] = t_edge
        y["edge_count"] = float(self.count)

    def step(self, t: float, h: float) -> None:
        # the input is the speed at the end of the step (the engine stepped before the sensor
        # in the Gauss-Seidel order); linear in between
        n0, n1 = self.n_prev, self.u["n1_actual_rpm"]
        if self.p["faithful"] > 0.5:
            self._step_faithful(t, h, n0, n1)
        else:
            self._step_fast(t, h, n0, n1)
        self.theta = float(self._phase(h, h, n0, n1))
        self.n_prev = n1
        if t + h - self.last_edge_t > self.p["timeout_s"]:
            self.y["n1_meas_rpm"] = 0.0

    def _step_fast(self, t: float, h: float, n0: float, n1: float) -> None:
        c = self.p["teeth"] / 60.0
        end = float(self._phase(h, h, n0, n1))
        j = math.floor(self.theta) + 1
        a, b = c * (n1 - n0) / (2.0 * h), c * n0
        while j <= end:
            d = j - self.theta  # teeth to go; solve a tau^2 + b tau = d
            disc = b * b + 4.0 * a * d
            tau = (
                2.0 * d / (b + math.sqrt(max(disc, 0.0)))
                if b + math.sqrt(max(disc, 0.0)) > 0
                else h
            )
            t_edge = t + min(max(tau, 0.0), h)
            tick = math.floor(t_edge * self.p["f_clk_hz"] + 1e-9)
            self._edge(t_edge, tick, n0 + (n1 - n0) * (t_edge - t) / h)
            j += 1

    def _step_faithful(self, t: float, h: float, n0: float, n1: float) -> None:
        p = self.p
        r = self.ratio
        dt = h / r
        tau = dt * np.arange(1, r + 1)
        e = p["em_v"] * np.sin(2.0 * math.pi * self._phase(tau, h, n0, n1))
        a1 = math.exp(-dt / p["tau1_s"])
        v1, self.zi1 = lfilter([1.0 - a1], [1.0, -a1], e, zi=self.zi1)
        a2 = math.exp(-dt / p["tau2_s"])
        v2, self.zi2 = lfilter([(1.0 - a2) * p["gain2"]], [1.0, -a2], v1, zi=self.zi2)
        v3 = np.clip(
            np.clip(v2, -p["clamp_v"], p["clamp_v"]) * p["amp_gain"],
            -p["amp_sat_v"],
            p["amp_sat_v"],
        )
        # Schmitt trigger: high above +V_h, low below -V_h, else the previous state
        decided = np.where(v3 > p["hyst_v"], 1, np.where(v3 < -p["hyst_v"], 0, -1))
        idx = np.where(decided >= 0, np.arange(r), -1)
        last = np.maximum.accumulate(idx)
        state = np.where(last >= 0, decided[np.maximum(last, 0)], 1 if self.comp_high else 0)
        prev = np.concatenate(([1 if self.comp_high else 0], state[:-1]))
        k0 = round(t * p["f_clk_hz"])
        for i in np.flatnonzero((state == 1) & (prev == 0)):
            t_edge = t + tau[i]
            self._edge(t_edge, k0 + int(i) + 1, n0 + (n1 - n0) * tau[i] / h)
        self.comp_high = bool(state[-1] == 1)
        self.y["phonic_wheel_v"] = float(e[-1])
        self.y["cond_square_v"] = p["high_v"] if self.comp_high else 0.0
