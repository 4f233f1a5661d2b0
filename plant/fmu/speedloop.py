"""The seed co-simulation: the aero-engine speed loop under the master, and its figures.

:func:`build` assembles the loop of :mod:`plant.fmu.seed` (reference section 1) with the
Gauss-Seidel order controller -> actuator -> engine -> sensor chain at a 1 ms macro step:

* ``all-digital``: the engine, the fuel actuator and the speed-sensor chain are FMUs
  (exported from the blocks with pythonfmu, cached per process) or, with ``fmus=False``,
  native blocks; the profile, the PI speed law and the LVDT loop are blocks (as the paper's
  Simulink master keeps them native);
* ``hil``: the EEC (PI speed law, with the test profile on its lever input) runs in a
  separate process, a client of the plant side served by the plant server over the UDP plant
  link in the lockstep clock (:mod:`plant.fmu.hil`, one STEP round trip per 5 ms frame), and
  sees the plant only through the 5 ms DAQ: the measured speed and the LVDT demand pass a
  sample-and-hold with a one-frame delay, the LVDT reading is 12-bit, the timer is event
  driven. :func:`simulate` with ``hil=True`` runs the same HIL loop in one process (the
  reference the link run is tested against).

:func:`figures` computes the reference's experiments E2-E5 from a run; :func:`plant.fmu.hil.run`
does both runs and returns the figures with their pass/fail against the reference's
tolerances.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from plant.errors import ConfigError
from plant.fmu.catalog import make_block
from plant.fmu.master import Connection, FmuComponent, Master

log = logging.getLogger(__name__)

STEP_S = 1e-3
STOP_S = 70.0
FRAME_S = 0.005
#: (start, end, target rpm, previous target) of the closed-loop stages (reference section 3)
STAGES = (
    (15.0, 20.0, 1000.0),
    (20.0, 30.0, 2000.0),
    (30.0, 40.0, 3000.0),
    (40.0, 50.0, 3600.0),
    (50.0, 60.0, 2000.0),
)
RATE_RPM_S = 400.0
#: Tolerances of the reference's section 4
TOL = {
    "e2_max_err_pct": 0.4,
    "e3_max_dev_mm": 0.5,
    "e3_end_dev_mm": 0.2,
    "e4_overshoot_pct": 2.0,
    "e4_settle_margin_s": 2.0,
    "e4_mean_err_pct": 0.2,
    "e5_max_diff_pct": 1.0,
    "e5_end_diff_pct": 0.5,
}
RECORD = (
    "engine.n1_rpm",
    "sensor.n1_meas_rpm",
    "sensor.edge_err_max_pct",
    "controller.n1_ref_rpm",
    "controller.lvdt_dmd_mm",
    "actuator.lvdt_pos_mm",
    "actuator.wf_kg_s",
    "profile.closed_loop",
    "profile.pla_deg",
)
FMU_BLOCKS = {"engine": "jt9d-engine", "actuator": "fuel-actuator", "sensor": "speed-sensor"}
_FMU_CACHE: dict[tuple[str, tuple[tuple[str, float], ...]], Path] = {}
_FMU_DIR: tempfile.TemporaryDirectory[str] | None = None


# ------------------------------------------------------------------------------ building
def block_fmu(kind: str, params: Mapping[str, float] | None = None) -> Path:
    """The block ``kind`` exported as an FMU, built once per process (temporary directory)."""
    global _FMU_DIR
    from plant.fmu.export import export_block

    key = (kind, tuple(sorted((params or {}).items())))
    if key not in _FMU_CACHE:
        if _FMU_DIR is None:
            _FMU_DIR = tempfile.TemporaryDirectory(prefix="hilcal_seed_fmus_")
        name = f"{kind.replace('-', '_')}_{len(_FMU_CACHE)}.fmu"
        _FMU_CACHE[key] = export_block(
            kind, Path(_FMU_DIR.name) / name, parameters=dict(params or {}), step_s=STEP_S
        )
    return _FMU_CACHE[key]


def build(
    *,
    hil: bool = False,
    fmus: bool = True,
    faithful: bool = False,
    plant_side: bool = False,
    call_logger: Callable[[str, str], None] | None = None,
    profile: Mapping[str, float] | None = None,
) -> Master:
    """The speed loop under a :class:`Master` (see the module docstring).

    ``plant_side`` (with ``hil``): without the profile and the EEC, which run in the
    controller process (:mod:`plant.fmu.hil`); the LVDT demand ``daq_x.u`` is then an input
    set from outside (:meth:`Master.set`).
    """
    from plant.fmu.description import open_fmu

    if plant_side and not hil:
        raise ConfigError("plant_side needs hil: the all-digital loop has no link", key="hil")
    params: dict[str, dict[str, float]] = {
        "engine": {},
        "actuator": {"lvdt_bits": 12.0} if hil else {},
        "sensor": {"faithful": 1.0} if faithful and not hil else {},
    }
    comps: dict[str, Any] = {}
    if not plant_side:
        comps["profile"] = make_block("speed-profile", "profile", **(profile or {}))
        comps["controller"] = make_block("speed-controller", "controller")
    if hil:
        comps["daq_x"] = make_block("sample-hold", "daq_x", period_s=FRAME_S)
    comps["lvdt"] = make_block("lvdt-loop", "lvdt")
    for name, kind in FMU_BLOCKS.items():
        if fmus:
            logger = (lambda msg, _n=name: call_logger(_n, msg)) if call_logger else None
            model = open_fmu(block_fmu(kind, params[name]))
            comps[name] = FmuComponent(model, name, call_logger=logger, owns_model=True)
        else:
            comps[name] = make_block(kind, name, **params[name])
    if hil:
        comps["daq_n"] = make_block("sample-hold", "daq_n", period_s=FRAME_S)
    speed_to_ctrl = "daq_n.y" if hil else "sensor.n1_meas_rpm"
    dmd_to_lvdt = "daq_x.y" if hil else "controller.lvdt_dmd_mm"
    conns = [
        Connection(dmd_to_lvdt, "lvdt.x_dmd_mm"),
        Connection("actuator.lvdt_meas_mm", "lvdt.x_meas_mm"),
        Connection("lvdt.i_cmd_ma", "actuator.i_cmd_ma"),
        Connection("actuator.wf_kg_s", "engine.wf_kg_s"),
        Connection("engine.n1_rpm", "sensor.n1_actual_rpm"),
    ]
    if hil:
        conns.append(Connection("sensor.n1_meas_rpm", "daq_n.u"))
    if not plant_side:
        conns += [
            Connection("profile.pla_deg", "controller.pla_deg"),
            Connection("profile.closed_loop", "controller.closed_loop"),
            Connection("profile.x_open_mm", "controller.x_open_mm"),
            Connection(speed_to_ctrl, "controller.n1_meas_rpm"),
        ]
        if hil:
            conns.append(Connection("controller.lvdt_dmd_mm", "daq_x.u"))
    try:
        return Master(comps, conns, STEP_S)
    except BaseException:
        for c in comps.values():
            c.close()
        raise


def simulate(
    stop_s: float = STOP_S, record: Sequence[str] = RECORD, **kw: Any
) -> dict[str, np.ndarray]:
    """Build, run to ``stop_s`` in this process and close; the recorded trace.

    With ``hil=True`` this is the HIL loop (DAQ sample-and-holds) run in one process; the HIL
    run with the EEC in its own process over the plant link is
    :func:`plant.fmu.hil.simulate_link`, and :func:`plant.fmu.hil.run` runs both.
    """
    hil = bool(kw.get("hil"))
    demand = "daq_x.y" if hil else "controller.lvdt_dmd_mm"
    with build(**kw) as master:
        out = master.run(stop_s, record=list(dict.fromkeys([*record, demand])))
    out["lvdt.x_dmd_mm"] = out[demand]
    return out


# ------------------------------------------------------------------------------ figures
def _window(t: np.ndarray, a: float, b: float) -> np.ndarray:
    return (t >= a - 1e-9) & (t < b - 1e-9)


def figures(
    trace: Mapping[str, np.ndarray], digital: Mapping[str, np.ndarray] | None = None
) -> dict[str, Any]:
    """Experiments E2-E5 of the reference from a trace (``digital``: the all-digital trace
    to compare a HIL run with)."""
    t = trace["time_s"]
    n = trace["engine.n1_rpm"]
    nm = trace["sensor.n1_meas_rpm"]
    dev = np.abs(trace["actuator.lvdt_pos_mm"] - trace["lvdt.x_dmd_mm"])
    closed = _window(t, STAGES[0][0] + 0.01, STAGES[-1][1])
    out: dict[str, Any] = {
        "e2_max_err_pct": float(trace["sensor.edge_err_max_pct"][-1]),
        "e3_max_dev_mm": float(dev[closed].max()),
        "e3_end_dev_mm": float(max(dev[_window(t, b - 2.0, b)].max() for _, b, _ in STAGES)),
        "stages": [],
    }
    prev = float(np.interp(STAGES[0][0], t, n))
    for a, b, target in STAGES:
        w = _window(t, a, b)
        up = target >= prev
        ramp = abs(target - prev) / RATE_RPM_S
        over = (n[w].max() - target if up else target - n[w].min()) / target * 100.0
        outside = np.flatnonzero(np.abs(n[w] - target) > 0.01 * target)
        settle = float(t[w][outside[-1]] - a + STEP_S) if outside.size else 0.0
        last = _window(t, b - 2.0, b)
        mean_err = abs(nm[last].mean() - target) / target * 100.0
        out["stages"].append(
            {
                "t_s": a,
                "target_rpm": target,
                "overshoot_pct": float(max(over, 0.0)),
                "settle_s": settle,
                "ramp_s": ramp,
                "mean_err_pct": float(mean_err),
            }
        )
        prev = target
    st = out["stages"]
    out["e4_overshoot_pct"] = max(s["overshoot_pct"] for s in st)
    out["e4_settle_margin_s"] = max(s["settle_s"] - s["ramp_s"] for s in st)
    out["e4_mean_err_pct"] = max(s["mean_err_pct"] for s in st)
    if digital is not None:
        nd = np.interp(t, digital["time_s"], digital["engine.n1_rpm"])
        rel = np.abs(n - nd) / np.maximum(nd, 1.0) * 100.0
        out["e5_max_diff_pct"] = float(rel[_window(t, 15.0, 60.0)].max())
        out["e5_end_diff_pct"] = float(max(rel[_window(t, b - 3.0, b)].max() for _, b, _ in STAGES))
    out["pass"] = {k: out[k] <= v for k, v in TOL.items() if k in out}
    return out


def plot(result: Mapping[str, Any], path: str | Path) -> Path:
    """Measured vs actual speed, reference, LVDT position vs demand (PNG, written atomically)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from plant.fileio import atomic_write_bytes

    tr = result["traces"]
    fig, ax = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    d = tr["all_digital"]
    ax[0].plot(d["time_s"], d["engine.n1_rpm"], label="N1 actual (all-digital)")
    ax[0].plot(d["time_s"], d["sensor.n1_meas_rpm"], "--", label="N1 measured")
    ax[0].plot(d["time_s"], d["controller.n1_ref_rpm"], ":", label="N1 reference")
    if "hil" in tr:
        ax[0].plot(tr["hil"]["time_s"], tr["hil"]["engine.n1_rpm"], label="N1 actual (HIL)")
    ax[0].set_ylabel("rpm")
    ax[0].legend(loc="upper left")
    ok = d["engine.n1_rpm"] > 300.0
    err = np.where(
        ok,
        (d["sensor.n1_meas_rpm"] - d["engine.n1_rpm"])
        / np.maximum(d["engine.n1_rpm"], 1.0)
        * 100.0,
        np.nan,
    )
    ax[1].plot(d["time_s"], err, lw=0.5)
    ax[1].set_ylabel("measured - actual, %")
    ax[1].set_ylim(-1.0, 1.0)
    ax[2].plot(d["time_s"], d["actuator.lvdt_pos_mm"], label="LVDT position")
    ax[2].plot(d["time_s"], d["lvdt.x_dmd_mm"], "--", label="LVDT demand")
    ax[2].set_ylabel("mm")
    ax[2].set_xlabel("time, s")
    ax[2].legend(loc="upper left")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, metadata={"Software": "hil-calibrate"})
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)
