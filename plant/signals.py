"""The plant's signal dictionary: the single source of truth for every signal name.

Names carry their unit (``speed_rpm``, ``t_exh_c``). Every other layer (DBC file, UDP layout,
store, maps, reports) uses these names; the DBC and the UDP layout are derived from this table
(see :mod:`plant.link.can` and :mod:`plant.link.protocol`) and a test checks them against it.

Each signal has a physical range (``low``..``high``) and a resolution; on CAN it is packed as an
unsigned integer ``raw = round((value - low) / resolution)`` in the message named by
``can_message``, in table order, after the message's alive counter and CRC byte.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Literal

from plant.errors import SignalError

Kind = Literal["setpoint", "measured", "both"]


@dataclass(frozen=True, slots=True)
class Signal:
    """One signal of the plant.

    Attributes
    ----------
    name : str
        Signal name, unit included (``nox_g_h``).
    unit : str
        Physical unit as shown to users and written into files.
    low, high : float
        Physical range; values outside are clamped on the wire.
    resolution : float
        Quantisation step on CAN.
    kind : {"setpoint", "measured", "both"}
        Whether the signal is commanded, measured, or both.
    description : str
        One line for documentation, DBC comments and report axes.
    can_message : str
        Name of the CAN message that carries it.
    """

    name: str
    unit: str
    low: float
    high: float
    resolution: float
    kind: Kind
    description: str
    can_message: str

    @property
    def can_bits(self) -> int:
        """Bit length needed on CAN for the range at the resolution."""
        steps = round((self.high - self.low) / self.resolution)
        return max(1, math.ceil(math.log2(steps + 1)))

    def clamp(self, value: float) -> float:
        """Clamp ``value`` to the physical range."""
        return min(max(value, self.low), self.high)


_S = Signal
SIGNALS: tuple[Signal, ...] = (
    # --- set-points and actuators -------------------------------------------------------
    _S(
        "speed_rpm",
        "rpm",
        0.0,
        8000.0,
        0.25,
        "both",
        "Engine speed (dyno speed demand in n-alpha mode)",
        "PLANT_SPEED",
    ),
    _S(
        "torque_nm",
        "Nm",
        -1000.0,
        4000.0,
        0.1,
        "both",
        "Engine brake torque (torque demand / load)",
        "PLANT_SPEED",
    ),
    _S(
        "pedal_pct", "%", 0.0, 100.0, 0.01, "setpoint", "Accelerator pedal position", "PLANT_DEMAND"
    ),
    _S(
        "fuel_mg",
        "mg",
        0.0,
        400.0,
        0.01,
        "both",
        "Injected fuel per cycle and cylinder",
        "PLANT_ACTUATORS",
    ),
    _S(
        "soi_deg",
        "degCA",
        -20.0,
        30.0,
        0.01,
        "both",
        "Main injection timing, degCA before TDC",
        "PLANT_ACTUATORS",
    ),
    _S("rail_bar", "bar", 0.0, 3000.0, 0.1, "both", "Common-rail pressure", "PLANT_ACTUATORS"),
    _S(
        "egr_pct", "%", 0.0, 100.0, 0.01, "both", "EGR valve position (0 closed)", "PLANT_ACTUATORS"
    ),
    _S(
        "vgt_pct",
        "%",
        0.0,
        100.0,
        0.01,
        "both",
        "VGT position (20 = closed, 100 = open)",
        "PLANT_ACTUATORS",
    ),
    # --- measured engine channels ----------------------------------------------------------
    _S("fuel_kg_h", "kg/h", 0.0, 250.0, 0.001, "measured", "Fuel mass flow", "PLANT_FUEL"),
    _S(
        "bsfc_g_kwh",
        "g/kWh",
        0.0,
        5000.0,
        0.1,
        "measured",
        "Brake specific fuel consumption",
        "PLANT_FUEL",
    ),
    _S("power_kw", "kW", -500.0, 1000.0, 0.01, "measured", "Brake power", "PLANT_FUEL"),
    _S(
        "nox_g_h",
        "g/h",
        0.0,
        5000.0,
        0.01,
        "measured",
        "Engine-out NOx mass flow",
        "PLANT_EMISSIONS",
    ),
    _S(
        "nox_ppm",
        "ppm",
        0.0,
        10000.0,
        0.1,
        "measured",
        "Engine-out NOx concentration",
        "PLANT_EMISSIONS",
    ),
    _S(
        "soot_g_h",
        "g/h",
        0.0,
        500.0,
        0.001,
        "measured",
        "Engine-out soot mass flow",
        "PLANT_EMISSIONS",
    ),
    _S(
        "soot_mg_m3",
        "mg/m3",
        0.0,
        2000.0,
        0.01,
        "measured",
        "Engine-out soot concentration in the exhaust",
        "PLANT_EMISSIONS",
    ),
    _S(
        "t_exh_c",
        "degC",
        -50.0,
        1300.0,
        0.05,
        "measured",
        "Exhaust manifold (turbine inlet) temperature, sensor with thermal lag",
        "PLANT_THERMAL",
    ),
    _S(
        "t_coolant_c",
        "degC",
        -50.0,
        150.0,
        0.05,
        "measured",
        "Coolant temperature",
        "PLANT_THERMAL",
    ),
    _S("pcp_bar", "bar", 0.0, 400.0, 0.01, "measured", "Peak cylinder pressure", "PLANT_THERMAL"),
    _S("turbo_krpm", "krpm", 0.0, 400.0, 0.01, "measured", "Turbocharger speed", "PLANT_AIR"),
    _S(
        "lambda",
        "-",
        0.0,
        20.0,
        0.001,
        "measured",
        "Air-fuel equivalence ratio (oxygen based); 20 when not fuelled",
        "PLANT_AIR",
    ),
    _S(
        "egr_rate_pct",
        "%",
        0.0,
        100.0,
        0.01,
        "measured",
        "EGR mass fraction of the intake flow",
        "PLANT_AIR",
    ),
    _S(
        "p_boost_bar",
        "bar",
        0.0,
        8.0,
        0.0001,
        "measured",
        "Intake manifold pressure (absolute)",
        "PLANT_AIR",
    ),
    _S(
        "p_exh_bar",
        "bar",
        0.0,
        10.0,
        0.0001,
        "measured",
        "Exhaust manifold pressure (absolute)",
        "PLANT_AIR",
    ),
    # --- vehicle side ---------------------------------------------------------------------
    _S("vehicle_kmh", "km/h", 0.0, 300.0, 0.01, "measured", "Vehicle speed", "PLANT_VEHICLE"),
    _S("gear", "-", 0.0, 6.0, 1.0, "measured", "Engaged gear (0 = neutral)", "PLANT_VEHICLE"),
    _S(
        "clutch",
        "-",
        0.0,
        1.0,
        0.001,
        "measured",
        "Clutch engagement (0 open .. 1 locked)",
        "PLANT_VEHICLE",
    ),
    _S("brake_pct", "%", 0.0, 100.0, 0.01, "measured", "Driver's brake pedal", "PLANT_VEHICLE"),
)

BY_NAME: Mapping[str, Signal] = {s.name: s for s in SIGNALS}

#: Calibration factors a bench may override in the ECU (as a calibration tool would).
FACTORS: tuple[str, ...] = ("fuel_mg", "soi_deg", "rail_bar", "egr_pct", "vgt_pct")

#: Signals the plant measures and streams.
MEASURED: tuple[str, ...] = tuple(s.name for s in SIGNALS if s.kind in ("measured", "both"))

#: Signals that can be commanded.
SETPOINTS: tuple[str, ...] = tuple(s.name for s in SIGNALS if s.kind in ("setpoint", "both"))


def get(name: str) -> Signal:
    """Return the :class:`Signal` called ``name``.

    Raises
    ------
    SignalError
        If there is no such signal; the message lists the valid names.
    """
    try:
        return BY_NAME[name]
    except KeyError:
        raise SignalError(
            f"unknown signal {name!r}; valid: {', '.join(sorted(BY_NAME))}",
            signal=name,
            valid=BY_NAME,
        ) from None


def unit(name: str) -> str:
    """Unit of signal ``name``."""
    return get(name).unit


def check_values(values: Mapping[str, float], allowed: Iterable[str] | None = None) -> None:
    """Refuse unknown names and non-finite values.

    Parameters
    ----------
    values : mapping
        Signal name to value.
    allowed : iterable of str, optional
        Restrict the names to this set (e.g. :data:`FACTORS`).

    Raises
    ------
    SignalError
        Naming the first unknown signal, or the first NaN / infinite value.
    """
    allowed_set = set(allowed) if allowed is not None else set(BY_NAME)
    for name, value in values.items():
        if name not in allowed_set:
            raise SignalError(
                f"unknown signal {name!r}; valid here: {', '.join(sorted(allowed_set))}",
                signal=name,
                valid=allowed_set,
            )
        try:
            fvalue = float(value)
        except (TypeError, ValueError):
            raise SignalError(
                f"signal {name!r}: value {value!r} is not a number", signal=name
            ) from None
        if not math.isfinite(fvalue):
            raise SignalError(f"signal {name!r}: value {fvalue} is not finite", signal=name)
