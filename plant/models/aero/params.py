"""Parameters and default tables of the aviation diesel (6-cylinder boxer, direct-drive
constant-speed propeller).

Values follow ``shared/reference/aero_diesel_000.md`` section 3 and the equations of its
section 2; the paper (Kučera et al., BUT) gives the structure but no numbers, so every value
here is an engineering assumption chosen to meet the reference's figures (rated 172.5 kW at
2200 rpm, 749 N m, 35.6 kg/h, idle 800 rpm at 14.8 % rack). The tables are *generated* from
the reference's formulas by :func:`default_tables`; replace them with manufacturer data by
passing other :class:`~plant.models.aero.tables.Table` objects to :class:`AeroParams`.

:func:`pack` turns the parameters into the kernel's ``float64`` vector (indices ``P_*``) and
the packed tables (indices ``T_*``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from plant.errors import ConfigError
from plant.models.aero.tables import Table
from plant.models.aero.tables import pack as pack_tables

#: Lower heating value of diesel / Jet-A, J/kg.
H_U = 42.8e6
#: Number of cylinders (the kernel has six injection slots, 120 degCA apart).
N_CYL = 6
#: Firing order, cylinder labels of slots 0..5 (labels only; slot j fires at 120 j degCA).
FIRING_ORDER = (1, 4, 5, 2, 3, 6)

# --- table indices in the packed array ------------------------------------------------------
T_TORQUE, T_FUEL, T_OIL = range(3)
TABLE_NAMES = ("cyl_torque_nm", "fuel_delivery_mg", "oil_p_bar")


def _eta(n: float) -> float:
    """Indicated efficiency of the default torque table (0 below 100 rpm)."""
    return 0.45 * min(1.0, 0.5 + n / 800.0) if n >= 100.0 else 0.0


def default_tables(q_max_mg: float = 90.0) -> dict[str, Table]:
    """The reference's default tables.

    * ``cyl_torque_nm(n, q)``: ``eta(n) q 1e-6 H_u / (4 pi)`` per cylinder on the reference
      grid (n 0..2600 rpm, q 0..100 mg), ``eta = 0.45 min(1, 0.5 + n/800)`` from 100 rpm;
    * ``fuel_delivery_mg(rack, n)``: ``q_max rack / 100`` (in-line pump, no speed effect);
    * ``oil_p_bar(T_oil, n)``: ``min(6, 2.4 (n/1000) (1 + 0.012 (90 - T_oil)))``.
    """
    n_grid = [0.0, 100.0, 250.0, 400.0, 600.0, 800.0, 1000.0, 1400.0, 1800.0, 2200.0, 2600.0]
    q_grid = [0.0, 5.0, 10.0, 20.0, 40.0, 60.0, 80.0, 90.0, 100.0]
    torque = [[_eta(n) * q * 1e-6 * H_U / (4.0 * math.pi) for n in n_grid] for q in q_grid]
    rack = [float(r) for r in range(0, 101, 10)]
    fuel = [[q_max_mg * r / 100.0 for _ in (0.0, 3000.0)] for r in rack]
    t_oil = [-40.0, -20.0, 0.0, 20.0, 40.0, 60.0, 80.0, 90.0, 100.0, 120.0, 140.0]
    n_oil = [0.0, 500.0, 1000.0, 1500.0, 2000.0, 2500.0, 3000.0]
    oil = [
        [min(6.0, 2.4 * (n / 1000.0) * (1.0 + 0.012 * (90.0 - t))) for t in t_oil] for n in n_oil
    ]
    return {
        "cyl_torque_nm": Table("cyl_torque_nm", n_grid, q_grid, torque, 0.0, 400.0),
        # axes: x = n (rpm), y = rack (%)
        "fuel_delivery_mg": Table("fuel_delivery_mg", [0.0, 3000.0], rack, fuel, 0.0, q_max_mg),
        # axes: x = oil temperature (degC), y = n (rpm)
        "oil_p_bar": Table("oil_p_bar", t_oil, n_oil, oil, 0.0, 6.0),
    }


@dataclass(frozen=True)
class AeroParams:
    """Physical parameters of the aviation diesel plant (SI unless the name says otherwise).

    Every field is a number except ``tables`` (name -> :class:`Table`, see
    :func:`default_tables`). Use :func:`dataclasses.replace` to change values.
    """

    # crankshaft, shaft, propeller inertia
    j_e: float = 0.5  # engine inertia, kg m2
    j_p: float = 2.5  # propeller inertia, kg m2
    k_s: float = 1.5e5  # shaft stiffness, N m / rad
    c_s: float = 50.0  # shaft damping, N m s / rad
    dphi0: float = 0.0  # initial shaft twist, rad
    rigid: bool = False  # one rigid mass J_e + J_p instead of the two-mass shaft
    # friction T_fr = fr0 + fr1 n + fr2 n^2 (n in rpm) while turning
    fr0: float = 40.0
    fr1: float = 0.010
    fr2: float = 3.5e-6
    # fuel system
    q_max_mg: float = 90.0  # full-rack delivery, mg/stroke/cylinder
    tau_rise_s: float = 0.030  # pump pressure rise delay
    tau_fall_s: float = 0.015  # pump pressure fall delay
    # ambient correction k_amb = min(1, (p_t/p_ref)^a (t_ref/T_t)^b): flat-rated to 10 000 ft
    kamb_p_ref_pa: float = 69680.0
    kamb_t_ref_k: float = 268.34
    kamb_exp_p: float = 0.7
    kamb_exp_t: float = 0.5
    # turbocharger
    n_rated_rpm: float = 2200.0
    tc_max_krpm: float = 110.0
    tau_tc_s: float = 0.8
    tc_x_max: float = 1.2
    wg_base_bar: float = 1.00  # wastegate target p = base + gain r^2 (r = N/N_max)
    wg_gain_bar: float = 2.05
    comp_gain: float = 3.4  # compressor capability p_t (1 + gain r^2)
    eta_comp: float = 0.72
    intercool_keep: float = 0.3  # share of the compressor temperature rise left after the cooler
    # exhaust
    exh_dt0_k: float = 120.0
    exh_dt1_k: float = 560.0
    exh_exp: float = 0.9
    exh_boost_k: float = 1.1
    exh_speed_bar: float = 0.05
    # cylinder heads (each)
    c_head_j_k: float = 6000.0
    head_heat_share: float = 0.05
    head_g0_w_k: float = 1.0
    head_g1_w_k: float = 1.3
    head_exp: float = 0.8
    slipstream_m_s_rpm: float = 0.012  # cooling air speed added by the propeller per rpm
    # oil
    c_oil_j_k: float = 40000.0
    oil_heat_share: float = 0.12
    oil_g0_w_k: float = 150.0
    oil_g1_w_k: float = 30.0
    thermostat_open_c: float = 70.0
    thermostat_band_k: float = 15.0
    thermostat_min: float = 0.1
    # fuel temperature
    tau_fuel_t_s: float = 120.0
    fuel_oil_share: float = 0.1
    # starter
    starter_mode: str = "A"  # "A" speed-ramp with overrunning clutch, "B" torque-speed line
    starter_rpm: float = 250.0
    tau_starter_s: float = 0.2
    starter_off_rpm: float = 300.0
    starter_stall_nm: float = 250.0  # mode B
    starter_free_rpm: float = 312.0  # mode B
    starter_engage_rad_s: float = 1.0  # engages only from (nearly) rest
    # propeller and governor
    prop_d_m: float = 2.0
    cp0: float = 0.065
    cp_slope_deg: float = 0.004
    beta_fine_deg: float = 12.0
    beta_max_deg: float = 40.0
    ct_factor: float = 1.6  # thrust F = ct_factor C_P rho n^2 D^4
    gov_ki: float = 0.60  # deg / (rpm s)
    gov_kp: float = 0.10  # deg / rpm
    gov_slew_deg_s: float = 25.0
    tables: dict[str, Table] = field(default_factory=default_tables)

    def __post_init__(self) -> None:
        problems = []
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("tables", "starter_mode", "rigid"):
                continue
            if not isinstance(v, int | float) or not math.isfinite(v):
                problems.append(f"{f.name}={v!r}: must be a finite number")
        for name in ("j_e", "j_p", "k_s", "q_max_mg", "tau_rise_s", "tau_fall_s", "tau_tc_s"):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be positive")
        if self.starter_mode not in STARTER_MODES:
            problems.append(f"starter_mode {self.starter_mode!r}: valid: A, B")
        if not self.beta_fine_deg < self.beta_max_deg:
            problems.append("beta_fine_deg must be below beta_max_deg")
        missing = [n for n in TABLE_NAMES if n not in self.tables]
        if missing:
            problems.append(f"tables missing: {', '.join(missing)}")
        if problems:
            raise ConfigError(
                f"aero-diesel parameters: {'; '.join(problems)}", problems=problems, key="params"
            )


STARTER_MODES = {"A": 0.0, "B": 1.0}

#: Names of the packed scalar parameters, in vector order.
PARAM_NAMES: tuple[str, ...] = (*(f.name for f in fields(AeroParams) if f.name != "tables"), "h_u")
PARAM_INDEX = {n: k for k, n in enumerate(PARAM_NAMES)}
N_P = len(PARAM_NAMES)
# kernel indices, in PARAM_NAMES order (tests/plant/aero checks the correspondence)
(
    P_J_E,
    P_J_P,
    P_K_S,
    P_C_S,
    P_DPHI0,
    P_RIGID,
    P_FR0,
    P_FR1,
    P_FR2,
    P_Q_MAX,
    P_TAU_RISE,
    P_TAU_FALL,
    P_KAMB_P,
    P_KAMB_T,
    P_KAMB_EP,
    P_KAMB_ET,
    P_N_RATED,
    P_TC_MAX,
    P_TAU_TC,
    P_TC_XMAX,
    P_WG_BASE,
    P_WG_GAIN,
    P_COMP_GAIN,
    P_ETA_COMP,
    P_IC_KEEP,
    P_EXH_DT0,
    P_EXH_DT1,
    P_EXH_EXP,
    P_EXH_BOOST,
    P_EXH_SPEED,
    P_C_HEAD,
    P_HEAD_SHARE,
    P_HEAD_G0,
    P_HEAD_G1,
    P_HEAD_EXP,
    P_SLIP,
    P_C_OIL,
    P_OIL_SHARE,
    P_OIL_G0,
    P_OIL_G1,
    P_TH_OPEN,
    P_TH_BAND,
    P_TH_MIN,
    P_TAU_FUEL_T,
    P_FUEL_OIL,
    P_ST_MODE,
    P_ST_RPM,
    P_TAU_ST,
    P_ST_OFF,
    P_ST_STALL,
    P_ST_FREE,
    P_ST_ENGAGE,
    P_PROP_D,
    P_CP0,
    P_CP_SLOPE,
    P_BETA_FINE,
    P_BETA_MAX,
    P_CT_FACTOR,
    P_GOV_KI,
    P_GOV_KP,
    P_GOV_SLEW,
    P_H_U,
) = range(N_P)


def pack(params: AeroParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(p, flat, index)``: the scalar vector and the packed tables of ``params``."""
    d = asdict(params)
    d.pop("tables")
    d["starter_mode"] = STARTER_MODES[params.starter_mode]
    d["rigid"] = 1.0 if params.rigid else 0.0
    d["h_u"] = H_U
    p = np.array([float(d[n]) for n in PARAM_NAMES])
    flat, index = pack_tables([params.tables[n] for n in TABLE_NAMES])
    return p, flat, index
