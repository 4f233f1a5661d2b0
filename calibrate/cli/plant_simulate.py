"""``calibrate plant simulate`` (drive cycle) and ``calibrate plant steady`` (one point).

``simulate`` drives a shipped cycle with the plant's driver at 1 kHz and prints the cycle
summary (fuel, CO2, NOx, soot, exhaust temperature, tracking, wall time); ``--out`` writes the
trace (CSV or Parquet, atomically). ``steady`` prints every output signal of the noise-free
steady state at one operating point.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path
from typing import Any

from calibrate.cli import add_json, emit
from plant.errors import ConfigError

log = logging.getLogger(__name__)

OUT_SUFFIXES = (".csv", ".parquet")
DEFAULT_MODEL = "pc-2.0"  # --model's default; with --scenario the scenario's model wins
CYCLE_TITLES = {"wltc3b": "WLTC class 3b", "nedc": "NEDC"}


def register(psub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``calibrate plant simulate`` and ``calibrate plant steady``."""
    p = psub.add_parser(
        "simulate",
        parents=[common],
        help="simulate a drive cycle (WLTC class 3b, NEDC)",
        description="Drive a cycle with the plant's driver model (engine + ECU + driveline + "
        "vehicle at 1 kHz) and report fuel, CO2, NOx, soot, exhaust temperature "
        "and speed tracking.",
    )
    p.add_argument(
        "--cycle",
        default="wltc3b",
        help="wltc3b (default), nedc, or a CSV file with the header time_s,speed_kmh",
    )
    p.add_argument(
        "--model",
        default="pc-2.0",
        help="plant, one of 'calibrate plant list' (default pc-2.0); turbojet / gt-2shaft "
        "run --scenario",
    )
    p.add_argument(
        "--out", default=None, metavar="FILE", help="write the trace to FILE (.csv or .parquet)"
    )
    p.add_argument(
        "--cal",
        default=None,
        metavar="FILE",
        help="ECU calibration file (DCM, CDFX, CSV, JSON); labels it lacks come from the "
        "baseline; values outside a label's limits are refused",
    )
    p.add_argument(
        "--clamp-cal",
        action="store_true",
        help="--cal: clamp values outside a label's limits to them (each one reported) "
        "instead of refusing the file",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument(
        "--method",
        choices=("euler", "rk4"),
        default="euler",
        help="integration method (default euler)",
    )
    p.add_argument(
        "--noise",
        action="store_true",
        help="measurement noise on the trace (the summary uses the truth)",
    )
    p.add_argument(
        "--record-hz",
        type=float,
        default=10.0,
        help="trace sample rate, a divisor of 100 Hz (default 10)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="--out: replace a file hil-calibrate did not write (it is moved aside first)",
    )
    p.add_argument(
        "--start-temp-c",
        type=float,
        default=None,
        metavar="DEGC",
        help="coolant and oil at the start, -50..150 degC (default: a conditioned warm engine, "
        "90 degC); e.g. 23 for a cold start as the WLTP soaks the car",
    )
    p.add_argument(
        "--scenario",
        default=None,
        metavar="NAME|FILE",
        help="run a scenario (shipped name or .toml/.csv file) instead of a cycle and print "
        "its checkpoint figures (on the scenario's model unless --model names another); "
        "exit 3 if a check fails; fmi-speed-loop: the seed's FMI co-simulation of an "
        "aero-engine speed loop (--hil: also the HIL run)",
    )
    p.add_argument(
        "--plot", default=None, metavar="FILE.png", help="--scenario: plot the trace to FILE.png"
    )
    from calibrate.cli import turbine_scenarios

    turbine_scenarios.add_arguments(p)
    add_json(p)
    p.set_defaults(func=run_simulate)

    s = psub.add_parser(
        "steady",
        parents=[common],
        help="steady-state engine outputs at one operating point",
        description="Noise-free steady state of the engine at a speed and a torque (fuel "
        "solved for) or a fuel quantity; factors not given come from the "
        "baseline calibration.",
    )
    s.add_argument("--speed-rpm", type=float, default=None, help="engine speed, rpm (car diesel)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--torque-nm", type=float, help="brake torque to hold, Nm")
    g.add_argument("--fuel-mg", type=float, help="injected fuel, mg/cycle/cylinder")
    s.add_argument("--soi-deg", type=float, default=None, help="main injection timing, degCA")
    s.add_argument("--rail-bar", type=float, default=None, help="rail pressure, bar")
    s.add_argument("--egr-pct", type=float, default=None, help="EGR valve, %% (0 closed)")
    s.add_argument("--vgt-pct", type=float, default=None, help="VGT position, %% (20 closed)")
    s.add_argument(
        "--model", default="pc-2.0", help="plant, one of 'calibrate plant list' (default pc-2.0)"
    )
    s.add_argument(
        "--input",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="an input of a plant other than the car diesel (repeatable)",
    )
    add_json(s)
    s.set_defaults(func=run_steady)


# ------------------------------------------------------------------------------ simulate
def _check_out(path: str | None, force: bool = False) -> Path | None:
    """``--out`` checked before the run: a known trace format in an existing folder, and not
    a file hil-calibrate did not write (refused unless ``force``, which moves it aside)."""
    if path is None:
        return None
    out = Path(path)
    if out.suffix.lower() not in OUT_SUFFIXES:
        raise ConfigError(
            f"--out {path}: unknown trace format {out.suffix or '(none)'!r}; "
            f"valid: {', '.join(OUT_SUFFIXES)}",
            key="--out",
        )
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(f"--out {path}: directory {str(parent)!r} does not exist", key="--out")
    if out.suffix.lower() == ".parquet":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise ConfigError(
                "--out .parquet needs pyarrow (pip install pyarrow)", key="--out"
            ) from None
    from calibrate.outputs import aside, guard_file

    if out.suffix.lower() == ".csv" and out.is_file() and out.stat().st_size:
        if not force:  # a CSV carries no mark of its writer: never replaced unasked
            raise ConfigError(
                f"--out {path}: the file exists and a CSV trace carries no mark of who wrote "
                "it, so it is not replaced: choose another path, or --force to move it aside",
                key="--out",
            )
        aside(out)
    guard_file(out, force=force, flag="--out")
    return out


def _write_trace(trace: Any, out: Path) -> None:
    import io

    from plant.fileio import atomic_write_bytes

    if out.suffix.lower() == ".csv":
        data = trace.to_csv(index=False, float_format="%.6g").encode("utf-8")
    else:  # the writer in the file's key-value metadata (found again by calibrate.outputs)
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(trace, preserve_index=False)
        meta = dict(table.schema.metadata or {})
        meta[b"written_by"] = b"hil-calibrate"
        buf = io.BytesIO()
        pq.write_table(table.replace_schema_metadata(meta), buf)
        data = buf.getvalue()
    atomic_write_bytes(out, data)


def run_simulate(args: argparse.Namespace) -> int:
    """Handler of ``calibrate plant simulate``."""
    from calibrate.cli import turbine_scenarios

    if args.start_temp_c is not None and args.scenario is not None:
        raise ConfigError(
            "--start-temp-c is for drive cycles (--cycle); a scenario sets its own initial state",
            key="--start-temp-c",
        )
    if args.scenario == "fmi-speed-loop":
        from calibrate.cli.plant_fmu import run_speed_loop_cmd

        return run_speed_loop_cmd(args, _check_out, _write_trace)
    if turbine_scenarios.handles(args):
        return turbine_scenarios.run(args)
    if args.scenario is not None:
        from calibrate.cli.scenario import run_scenario_cmd

        return run_scenario_cmd(args, _check_out, _write_trace, default_model=DEFAULT_MODEL)
    if args.plot is not None:
        raise ConfigError("--plot needs --scenario", key="--plot")
    from plant.cycles import check_cycle_name, load_cycle
    from plant.family import plant_entry
    from plant.simulation import simulate_cycle

    # resolve and check everything before the (long) run
    entry = plant_entry(args.model)  # unknown: exit 2 naming the family
    if entry.family != "car-diesel":
        raise ConfigError(
            f"--model {args.model}: a drive cycle needs the car diesel's driver and vehicle; "
            f"{args.model} is a {entry.family or 'family'} plant",
            key="--model",
        )
    check_cycle_name(args.cycle)
    if args.seed < 0:
        raise ConfigError(f"--seed {args.seed}: must not be negative", key="--seed")
    if not (math.isfinite(args.record_hz) and args.record_hz > 0):
        raise ConfigError(
            f"--record-hz {args.record_hz}: must be a positive number", key="--record-hz"
        )
    if args.start_temp_c is not None and not (
        math.isfinite(args.start_temp_c) and -50.0 <= args.start_temp_c <= 150.0
    ):
        raise ConfigError(
            f"--start-temp-c {args.start_temp_c}: must be between -50 and 150 degC",
            key="--start-temp-c",
        )
    out = _check_out(args.out, args.force)
    calibration = None
    if args.cal is not None:
        from plant.serve import load_calibration

        calibration = load_calibration(args.cal, clamp=args.clamp_cal)
    duration = float(load_cycle(args.cycle)["time_s"].iloc[-1])

    bar = None
    progress = None
    if sys.stderr.isatty() and not getattr(args, "json", False):
        from tqdm import tqdm

        bar = tqdm(
            total=round(duration), unit="s", desc=f"{args.cycle}", file=sys.stderr, leave=False
        )

        def progress(t: float, total: float) -> None:
            bar.update(round(t) - bar.n)

    try:
        result = simulate_cycle(
            args.cycle,
            args.model,
            calibration=calibration,
            seed=args.seed,
            method=args.method,
            noise=args.noise,
            record_hz=args.record_hz,
            progress=progress,
            start_temp_c=args.start_temp_c,
        )
    finally:
        if bar is not None:
            bar.close()
    if out is not None:
        _write_trace(result.trace, out)
    sm = result.summary
    payload = {
        "cycle": args.cycle,
        "model": args.model,
        "method": args.method,
        "seed": args.seed,
        "vehicle": result.info.get("vehicle"),
        "start_temp_c": args.start_temp_c,
        **{k: float(v) for k, v in sm.items()},
        "out": str(out) if out else None,
        "cal": args.cal,
    }
    title = CYCLE_TITLES.get(args.cycle, args.cycle)
    start = "warm start" if args.start_temp_c is None else f"start at {args.start_temp_c:g} degC"
    lines = [
        f"{title} on {args.model} ({result.info.get('vehicle')}, {args.method}, 1 ms steps, "
        f"{start})",
        f"  distance            {sm['distance_km']:9.2f} km",
        f"  fuel                {sm['fuel_l_100km']:9.2f} L/100 km",
        f"  CO2                 {sm['co2_g_km']:9.1f} g/km",
        f"  NOx (engine-out)    {sm['nox_mg_km']:9.1f} mg/km",
        f"  soot (engine-out)   {sm['soot_mg_km']:9.2f} mg/km",
        f"  max exhaust temp    {sm['t_exh_max_c']:9.1f} degC",
        *(
            [f"  coolant at the end  {sm['t_coolant_end_c']:9.1f} degC"]
            if "t_coolant_end_c" in sm
            else []
        ),
        f"  tracking            {100 * sm['tracking']:9.1f} % of time within +/-2 km/h, +/-1 s",
        f"  wall time           {sm['wall_s']:9.1f} s",
    ]
    if out is not None:
        lines.append(f"  trace               {out} ({len(result.trace)} rows)")
    emit(args, payload, "\n".join(lines))
    return 0


# ------------------------------------------------------------------------------ steady
def run_steady(args: argparse.Namespace) -> int:
    """Handler of ``calibrate plant steady``."""
    from plant import signals, steady_state
    from plant.family import plant_entry

    if plant_entry(args.model).family != "car-diesel":
        return _run_family_steady(args)
    if args.input:
        raise ConfigError(
            "--input is for plants other than the car diesel; use --speed-rpm, --torque-nm ...",
            key="--input",
        )
    if args.speed_rpm is None or (args.torque_nm is None and args.fuel_mg is None):
        raise ConfigError(
            f"{args.model}: give --speed-rpm and one of --torque-nm / --fuel-mg",
            key="--speed-rpm",
        )
    kw: dict[str, Any] = {"speed_rpm": args.speed_rpm}
    if args.torque_nm is not None:
        kw["torque_nm"] = args.torque_nm
    else:
        kw["fuel_mg"] = args.fuel_mg
    for f in ("soi_deg", "rail_bar", "egr_pct", "vgt_pct"):
        v = getattr(args, f)
        if v is not None:
            kw[f] = v
    res = steady_state(args.model, **kw)
    clamped = list(res.get("clamped", []))
    values = {
        k: float(v)
        for k, v in res.items()
        if isinstance(v, int | float) and not isinstance(v, bool)
    }
    payload = {"model": args.model, **values, "clamped": clamped}
    lines = [f"steady state of {args.model} at {args.speed_rpm:g} rpm"]
    for k, v in values.items():
        unit = signals.BY_NAME[k].unit if k in signals.BY_NAME else ""
        desc = signals.BY_NAME[k].description if k in signals.BY_NAME else ""
        lines.append(f"  {k:14s} {v:12.4g} {unit:6s} {desc}")
    if clamped:
        lines.append(f"  clamped to limits: {', '.join(clamped)}")
    emit(args, payload, "\n".join(lines))
    return 0


def _parse_inputs(items: list[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, text = item.partition("=")
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not sep or not name or not math.isfinite(value):
            raise ConfigError(
                f"--input {item!r}: expected NAME=VALUE with a finite number", key="--input"
            )
        out[name.strip()] = value
    return out


def _run_family_steady(args: argparse.Namespace) -> int:
    """``calibrate plant steady --model NAME --input NAME=VALUE ...`` for a family plant."""
    from plant.family import get_plant

    for flag in ("speed_rpm", "torque_nm", "fuel_mg", "soi_deg", "rail_bar", "egr_pct", "vgt_pct"):
        if getattr(args, flag) is not None:
            opt = "--" + flag.replace("_", "-")
            raise ConfigError(f"{opt} is the car diesel's; use --input NAME=VALUE", key=opt)
    inputs = _parse_inputs(args.input)
    plant = get_plant(args.model)
    try:
        for name in inputs:
            plant.signal(name)  # unknown names: exit 2 listing the plant's signals
        try:
            res = plant.steady_state(inputs)
        except NotImplementedError as exc:
            raise ConfigError(f"--model {args.model}: {exc}", key="--model") from None
        units = {s.name: (s.unit, s.description) for s in plant.signals()}
    finally:
        plant.close()
    values = {k: float(v) for k, v in res.items() if isinstance(v, int | float)}
    lines = [f"steady state of {args.model} at {', '.join(args.input) or 'its defaults'}"]
    for k, v in values.items():
        unit, desc = units.get(k, ("", ""))
        lines.append(f"  {k:20s} {v:12.4g} {unit:6s} {desc}")
    emit(args, {"model": args.model, "inputs": inputs, **values}, "\n".join(lines))
    return 0
