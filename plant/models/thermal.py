"""Engine warm-up: coolant and oil temperatures, thermostat, cold friction.

A two-node lumped model driven by the engine's heat rejection (no I/O, numba):

* heat into the engine structure ``Q = K_Q * fuel power`` (fuel mass flow x lower heating
  value; a diesel rejects about a quarter to a third of its fuel energy to coolant and oil);
  the share ``A_OIL`` goes to the oil, the rest to the coolant;
* coolant node (coolant plus the block metal), heat capacity ``C_COOL`` per litre of
  displacement: ``C_c dTc/dt = (1 - a) Q + UA_co (To - Tc) - s(Tc) UA_rad (Tc - Tamb)
  - UA_loss (Tc - Tamb)``;
* thermostat opening ``s(Tc)`` rises linearly from 0 at ``T_OPEN`` (82 degC) to 1 at
  ``T_FULL`` (95 degC): the radiator only cools a warm engine, so a cold engine warms up
  quickly and a warm one is held near 85 to 95 degC;
* oil node: ``C_o dTo/dt = a Q - UA_co (To - Tc) - UA_loss_o (To - Tamb)``;
* cold friction: the friction mean effective pressure of the engine model (a warm-engine
  fit, oil at ``T_FRIC`` = 80 degC or warmer) is multiplied by
  ``1 + K_FRIC * clip((T_FRIC - To) / (T_FRIC - 20), 0, 1.5)``: +60 % at 20 degC oil
  (viscosity), nothing once warm, so the thermostat-held warm engine (82 to 95 degC) behaves
  exactly as the warm-engine model and the steady-state truth. The extra friction torque comes off
  the brake torque, so whatever holds speed or torque (ECU idle governor, driver, dyno)
  fuels more: the cold-start share of a cycle shows in the fuel consumed.

Sizes scale with the displacement (per litre values below); the preset engines start warm
(``T_WARM`` 90 degC coolant and oil), as a bench engine conditioned before a test does. A cold
start is a state with lower temperatures (:func:`plant.models.engine.set_temperatures`).

Magnitudes (pc-2.0, 2 L): coolant node 56 kJ/K, warm-up from 20 to 82 degC at a 15 kW
part-load heat rejection in about 4 minutes, at idle (about 1.5 kW) in about 40 minutes;
radiator 320 W/K per litre when open.
"""

from __future__ import annotations

from numba import njit

#: share of the fuel power rejected to coolant and oil
K_Q = 0.28
#: share of that heat going into the oil
A_OIL = 0.15
#: heat capacities per litre of displacement (J/K/L): coolant + block, oil + its metal
C_COOL_L = 28_000.0
C_OIL_L = 6_000.0
#: conductances per litre (W/K/L): radiator fully open, coolant <-> oil, losses to ambient
UA_RAD_L = 320.0
UA_CO_L = 120.0
UA_LOSS_L = 8.0
UA_LOSS_OIL_L = 3.0
#: thermostat: starts opening / fully open (degC)
T_OPEN = 82.0
T_FULL = 95.0
#: the preset's start temperature (degC)
T_WARM = 90.0
#: oil temperature from which on the friction fit holds (degC)
T_FRIC = 80.0
#: friction increase per (T_WARM - To) / (T_WARM - 20 degC)
K_FRIC = 0.6


@njit(cache=True)
def thermostat(t_cool: float) -> float:
    """Opening 0..1 of the thermostat at coolant temperature ``t_cool`` (degC)."""
    return min(max((t_cool - T_OPEN) / (T_FULL - T_OPEN), 0.0), 1.0)


@njit(cache=True)
def friction_factor(t_oil: float) -> float:
    """Multiplier of the warm-engine friction at oil temperature ``t_oil`` (degC)."""
    return 1.0 + K_FRIC * min(max((T_FRIC - t_oil) / (T_FRIC - 20.0), 0.0), 1.5)


@njit(cache=True)
def thermal_rates(t_cool, t_oil, q_w, t_amb, v_d_l):
    """``(dTc/dt, dTo/dt)`` in K/s for heat rejection ``q_w`` (W) and ambient ``t_amb``."""
    qo = A_OIL * q_w
    qc = q_w - qo
    x_co = UA_CO_L * v_d_l * (t_oil - t_cool)
    rad = thermostat(t_cool) * UA_RAD_L * v_d_l * (t_cool - t_amb)
    loss = UA_LOSS_L * v_d_l * (t_cool - t_amb)
    d_c = (qc + x_co - rad - loss) / (C_COOL_L * v_d_l)
    d_o = (qo - x_co - UA_LOSS_OIL_L * v_d_l * (t_oil - t_amb)) / (C_OIL_L * v_d_l)
    return d_c, d_o


@njit(cache=True)
def thermal_step(t_cool, t_oil, fuel_kg_h, q_hv, t_amb, v_d_l, dt):
    """Advance both temperatures by ``dt`` (explicit Euler: the time constants are minutes,
    the step milliseconds to seconds; sub-stepped above 1 s). Returns ``(Tc, To)``."""
    q_w = K_Q * max(fuel_kg_h, 0.0) / 3600.0 * q_hv
    n = int(dt) + 1
    h = dt / n
    for _ in range(n):
        d_c, d_o = thermal_rates(t_cool, t_oil, q_w, t_amb, v_d_l)
        t_cool += h * d_c
        t_oil += h * d_o
    return t_cool, t_oil
