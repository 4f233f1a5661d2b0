"""Vehicle and driveline parameters: mass, road load, wheel, gearbox, clutch, brakes, starter.

The vehicle is described by a :class:`VehicleParams` (documented values, SI units unless the
name says otherwise) and packed into one flat ``float64`` vector (:func:`pack`, ``V_*`` index
constants) for the numba driveline kernel in :mod:`plant.models.driveline`.

Road load is the WLTP coast-down form ``F = f0 + f1 v + f2 v^2`` with ``v`` in km/h, as the
type-approval documents state it. The default ``car-1600`` values are those of a typical
1600 kg C-segment diesel estate with a 6-speed manual gearbox:

==========================  =================  ====================================================
quantity                    value              note
==========================  =================  ====================================================
test mass m                 1600 kg            WLTP test mass (kerb + 100 kg + payload share)
f0                          140 N              rolling resistance ~0.009
f1                          0.35 N/(km/h)
f2                          0.0325 N/(km/h)^2  Cd A ~0.65 m^2; ~26 kW road load at 130 km/h
wheel (dynamic) radius      0.316 m            205/55 R16
wheel + axle inertia        3.2 kg m^2         all four wheels (~2 % equivalent mass)
gear ratios 1..6            3.58 2.09 1.34 0.97 0.78 0.65
gear efficiency             0.96 .. 0.98       per gear (direct-ish 4th best)
final drive                 3.45, eta 0.98     ~53 km/h per 1000 rpm in 6th
clutch capacity             550 Nm static      kinetic/static friction ratio 0.85 (stick-slip)
input shaft + disc inertia  0.015 kg m^2
brakes                      6000 Nm            total at the wheels at 100 % pedal (~1.2 g)
starter                     70 Nm stall        linear torque-speed line, no-load at 450 rpm
==========================  =================  ====================================================

``truck-18t`` (used with the ``hd-12.7`` engine) is an 18 t rigid truck with a 6-speed
range of ratios; it is provided so the heavy-duty engine can be run on the road too.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import numpy as np

from plant.errors import UnknownNameError

log = logging.getLogger(__name__)

N_GEARS_MAX = 6

# --- layout of the packed parameter vector ---------------------------------------------------
V_MASS = 0
V_F0 = 1  # N
V_F1 = 2  # N/(m/s)
V_F2 = 3  # N/(m/s)^2
V_RW = 4  # m
V_JW = 5  # kg m2
V_IFD = 6
V_ETAFD = 7
V_NGEAR = 8
V_RATIO = 9  # 9 .. 9+6 : ratios[0..6], ratios[0] = 0 (neutral)
V_ETAG = V_RATIO + N_GEARS_MAX + 1  # 16 .. 22
V_TCLMAX = V_ETAG + N_GEARS_MAX + 1  # 23
V_MUK = V_TCLMAX + 1
V_JIN = V_MUK + 1
V_TBRAKE = V_JIN + 1
V_TST0 = V_TBRAKE + 1
V_NST0 = V_TST0 + 1
V_JE = V_NST0 + 1  # engine inertia, copied from the engine preset
V_DYNO_RATE = V_JE + 1  # dyno speed-control ramp rate, rpm/s
V_SAFE_RATE = V_DYNO_RATE + 1  # safe state: speed ramp to idle, rpm/s
N_V = V_SAFE_RATE + 1

KMH = 1.0 / 3.6


@dataclass(frozen=True)
class VehicleParams:
    """Vehicle, driveline and bench parameters (see the module table for the defaults).

    Attributes
    ----------
    mass_kg : float
        Test mass.
    f0_n, f1_n_kmh, f2_n_kmh2 : float
        WLTP road-load coefficients, ``F = f0 + f1 v + f2 v^2`` with ``v`` in km/h.
    wheel_radius_m, wheel_inertia_kgm2 : float
        Dynamic rolling radius and the inertia of all wheels and axles.
    ratios : tuple of float
        Gear ratios of gears 1..n.
    gear_eff : tuple of float
        Efficiency of each gear.
    final_drive, final_drive_eff : float
        Axle ratio and efficiency.
    clutch_capacity_nm : float
        Static friction torque of the fully engaged clutch.
    clutch_kinetic_ratio : float
        Kinetic / static friction ratio (< 1 gives stick-slip).
    input_inertia_kgm2 : float
        Clutch disc and gearbox input shaft inertia.
    brake_torque_nm : float
        Total brake torque at the wheels at 100 % brake pedal.
    starter_torque_nm, starter_noload_rpm : float
        Starter motor stall torque and no-load speed (linear characteristic).
    dyno_ramp_rpm_s : float
        Ramp rate of the dynamometer's speed set-point in speed mode.
    safe_ramp_rpm_s : float
        Ramp rate to idle speed in the safe state.
    """

    name: str = "car-1600"
    mass_kg: float = 1600.0
    f0_n: float = 140.0
    f1_n_kmh: float = 0.35
    f2_n_kmh2: float = 0.0325
    wheel_radius_m: float = 0.316
    wheel_inertia_kgm2: float = 3.2
    ratios: tuple[float, ...] = (3.58, 2.09, 1.34, 0.97, 0.78, 0.65)
    gear_eff: tuple[float, ...] = (0.96, 0.97, 0.975, 0.98, 0.975, 0.97)
    final_drive: float = 3.45
    final_drive_eff: float = 0.98
    clutch_capacity_nm: float = 550.0
    clutch_kinetic_ratio: float = 0.85
    input_inertia_kgm2: float = 0.015
    brake_torque_nm: float = 6000.0
    starter_torque_nm: float = 70.0
    starter_noload_rpm: float = 450.0
    dyno_ramp_rpm_s: float = 3000.0
    safe_ramp_rpm_s: float = 1000.0

    def road_load_n(self, v_kmh: float | np.ndarray) -> float | np.ndarray:
        """Road-load force (N) at ``v_kmh`` (km/h), for v >= 0."""
        return self.f0_n + self.f1_n_kmh * v_kmh + self.f2_n_kmh2 * np.square(v_kmh)

    def kmh_per_1000rpm(self, gear: int) -> float:
        """Vehicle speed per 1000 engine rpm in ``gear`` (1-based)."""
        w = 1000.0 * np.pi / 30.0 / (self.ratios[gear - 1] * self.final_drive)
        return float(w * self.wheel_radius_m * 3.6)

    def as_dict(self) -> dict[str, object]:
        """Plain-dict view (for JSON and reports)."""
        return asdict(self)


VEHICLES: dict[str, VehicleParams] = {
    "car-1600": VehicleParams(),
    "truck-18t": VehicleParams(
        name="truck-18t",
        mass_kg=18000.0,
        f0_n=1500.0,
        f1_n_kmh=5.0,
        f2_n_kmh2=0.22,
        wheel_radius_m=0.50,
        wheel_inertia_kgm2=60.0,
        ratios=(9.0, 5.6, 3.6, 2.3, 1.45, 1.0),
        gear_eff=(0.96, 0.97, 0.97, 0.975, 0.98, 0.99),
        final_drive=3.9,
        final_drive_eff=0.97,
        clutch_capacity_nm=4000.0,
        input_inertia_kgm2=0.25,
        brake_torque_nm=90000.0,
        starter_torque_nm=900.0,
        starter_noload_rpm=350.0,
        dyno_ramp_rpm_s=1500.0,
        safe_ramp_rpm_s=500.0,
    ),
}

#: Default vehicle of each engine preset.
MODEL_VEHICLE: dict[str, str] = {"pc-2.0": "car-1600", "hd-12.7": "truck-18t"}


def vehicle(name: str) -> VehicleParams:
    """The vehicle preset ``name`` (UnknownNameError lists the valid names)."""
    try:
        return VEHICLES[name]
    except KeyError:
        raise UnknownNameError("vehicle", name, VEHICLES) from None


def vehicle_for_model(model: str) -> VehicleParams:
    """The default vehicle of engine preset ``model`` (the car for unknown presets)."""
    return VEHICLES[MODEL_VEHICLE.get(model, "car-1600")]


def pack(v: VehicleParams, engine_inertia_kgm2: float) -> np.ndarray:
    """Pack ``v`` (and the engine inertia) into the kernel's parameter vector."""
    if len(v.ratios) > N_GEARS_MAX or len(v.ratios) != len(v.gear_eff) or not v.ratios:
        raise ValueError(f"vehicle {v.name!r}: 1..{N_GEARS_MAX} gears with one efficiency each")
    a = np.zeros(N_V)
    a[V_MASS] = v.mass_kg
    a[V_F0] = v.f0_n
    a[V_F1] = v.f1_n_kmh * 3.6  # N/(km/h) -> N/(m/s)
    a[V_F2] = v.f2_n_kmh2 * 3.6**2  # N/(km/h)^2 -> N/(m/s)^2
    a[V_RW] = v.wheel_radius_m
    a[V_JW] = v.wheel_inertia_kgm2
    a[V_IFD] = v.final_drive
    a[V_ETAFD] = v.final_drive_eff
    a[V_NGEAR] = len(v.ratios)
    a[V_ETAG] = 1.0
    for g, (r, e) in enumerate(zip(v.ratios, v.gear_eff, strict=True), start=1):
        a[V_RATIO + g] = r
        a[V_ETAG + g] = e
    a[V_TCLMAX] = v.clutch_capacity_nm
    a[V_MUK] = v.clutch_kinetic_ratio
    a[V_JIN] = v.input_inertia_kgm2
    a[V_TBRAKE] = v.brake_torque_nm
    a[V_TST0] = v.starter_torque_nm
    a[V_NST0] = v.starter_noload_rpm
    a[V_JE] = engine_inertia_kgm2
    a[V_DYNO_RATE] = v.dyno_ramp_rpm_s
    a[V_SAFE_RATE] = v.safe_ramp_rpm_s
    return a
