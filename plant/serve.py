"""``python -m plant serve``: run the plant and serve it over UDP (and CAN) until a signal.

Prints ``listening udp://HOST:PORT`` (and ``listening can://IFACE/CHANNEL``) on stdout when
ready, runs until SIGINT or SIGTERM (or ``--duration-s``), then closes the transports and
prints the statistics (one JSON object with ``--json``).

:func:`add_arguments` and :func:`run` are shared with the calibration CLI's ``plant serve``, so
their arguments are identical.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import gc
import json
import logging
import math
import signal
import sys
import threading
from typing import Any

from plant.errors import ConfigError, TransportError

log = logging.getLogger(__name__)

#: Highest step, stream and link rate accepted (Hz).
MAX_RATE_HZ = 100_000.0

DESCRIPTION = (
    "Run the plant executive and serve it over UDP (and CAN) until SIGINT or "
    "SIGTERM. Prints 'listening udp://HOST:PORT' when ready."
)


#: Range of every numeric serve option: flag -> (low, high, low excluded).
RANGES: dict[str, tuple[float, float, bool]] = {
    "--seed": (0, 2**32 - 1, False),
    "--rate-hz": (0.0, 100_000.0, True),
    "--stream-hz": (0.0, 100_000.0, True),
    "--max-speedup": (0.0, 1e6, False),
    "--watchdog-ms": (100.0, 5000.0, False),
    "--spin-us": (0.0, 100_000.0, False),
    "--rt-priority": (1, 99, False),
    "--duration-s": (0.0, 1e8, True),
    "--link-hz": (0.0, 100_000.0, True),
    "--fmu-step-s": (0.0, 3600.0, True),
}


def check_numbers(args: argparse.Namespace) -> None:
    """Every numeric option in its range (:data:`RANGES`): ``ConfigError`` (exit 2, one
    line) naming the option, its value and the range otherwise."""
    for flag, (low, high, low_open) in RANGES.items():
        value = getattr(args, flag[2:].replace("-", "_"), None)
        if value is None:
            continue
        span = f"> {low:g} and <= {high:g}" if low_open else f"in {low:g}..{high:g}"
        if isinstance(low, int):
            span = f"in {low}..{high}"
        if not (math.isfinite(value) and low <= value <= high) or (low_open and value == low):
            raise ConfigError(f"{flag} {value:g}: must be {span}", key=flag)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the serve options (everything but ``--json``) to ``p`` (every number is
    range-checked by :func:`check_numbers` when the server starts)."""
    _add_plant_options(p)
    _add_clock_options(p)
    _add_network_options(p)
    _add_vehicle_options(p)
    _add_fmu_options(p)


def _add_plant_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model",
        default="pc-2.0",
        help="plant model, one of 'python -m plant list' (default pc-2.0)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument(
        "--cal",
        default=None,
        metavar="FILE",
        help="ECU calibration file to load (values outside a label's limits are refused)",
    )
    p.add_argument(
        "--clamp-cal",
        action="store_true",
        help="--cal: clamp values outside a label's limits to them (each one reported) "
        "instead of refusing the file",
    )
    p.add_argument("--part", choices=("both", "engine", "vehicle"), default="both")
    p.add_argument("--method", choices=("euler", "rk4"), default="euler")
    p.add_argument("--no-noise", action="store_true", help="measured = truth")
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a family plant's reset parameter (repeatable), e.g. --param ecu_internal=0",
    )


def _add_clock_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clock", choices=("realtime", "fast", "lockstep"), default="realtime")
    p.add_argument(
        "--rate-hz",
        type=float,
        default=1000.0,
        help="base step rate (default 1000)",
    )
    p.add_argument(
        "--stream-hz",
        type=float,
        default=100.0,
        help="measurement stream rate in simulation time, at most --rate-hz (default 100)",
    )
    p.add_argument(
        "--max-speedup",
        type=float,
        default=10.0,
        help="fast clock: at most this many times real time (0 = uncapped; default 10)",
    )
    p.add_argument(
        "--watchdog-ms",
        type=float,
        default=300.0,
        help="watchdog timeout, 100..5000 ms (default 300)",
    )
    p.add_argument(
        "--spin-us",
        type=float,
        default=200.0,
        help="realtime clock: busy-wait before each deadline (default 200 us)",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        metavar="N",
        help="run the executive with the SCHED_FIFO real-time priority N (1..99; "
        "needs CAP_SYS_NICE); recommended for the realtime clock",
    )
    p.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="stop by itself after this many wall seconds",
    )


def _add_network_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--udp",
        default="127.0.0.1:47800",
        metavar="HOST:PORT",
        help="UDP address to listen on (port 0 = a free port; default "
        "127.0.0.1:47800); 'none' disables UDP",
    )
    p.add_argument(
        "--can",
        default=None,
        metavar="INTERFACE/CHANNEL",
        help="also serve on a python-can bus, e.g. udp_multicast/ff11::1:2",
    )
    p.add_argument(
        "--xcp",
        default=None,
        metavar="HOST:PORT",
        help="also serve the ECU over XCP on Ethernet (UDP, e.g. 127.0.0.1:5555; the A2L "
        "file: 'calibrate plant a2l')",
    )
    p.add_argument(
        "--allow-remote",
        action="store_true",
        help="allow a non-loopback --udp host (requires --key)",
    )
    p.add_argument(
        "--key",
        default=None,
        metavar="FILE",
        help="shared key file: commands must carry an HMAC-SHA256",
    )


def _add_vehicle_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--engine",
        default=None,
        metavar="ADDRESS",
        help="--part vehicle: the engine server (udp://host:port)",
    )
    p.add_argument(
        "--coupling",
        choices=("m-alpha", "n-alpha"),
        default="m-alpha",
        help="--part vehicle: M-alpha (dyno load torque) or n-alpha (dyno speed)",
    )
    p.add_argument(
        "--link-hz",
        type=float,
        default=100.0,
        help="--part vehicle: coupling link rate in simulation time (default 100)",
    )


def _add_fmu_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--fmu",
        default=None,
        metavar="MODEL.fmu",
        help="serve an FMI 2.0 FMU instead of --model (see --map, --fmu-start, --fmu-step-s)",
    )
    p.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="SIGNAL=VARIABLE",
        help="--fmu: project signal -> FMU variable (the variable's causality picks the side; "
        "give a signal twice for its demand and its measurement); repeatable",
    )
    p.add_argument(
        "--fmu-start",
        action="append",
        default=[],
        metavar="VARIABLE=VALUE",
        help="--fmu: start value of an FMU parameter or input; repeatable",
    )
    p.add_argument(
        "--fmu-step-s",
        type=float,
        default=None,
        help="--fmu: communication step (default: the FMU's default experiment step)",
    )


def _make_plant(args: argparse.Namespace) -> Any:
    from plant.family import plant_entry

    if getattr(args, "fmu", None):
        from plant.fmu.plant import served_from_args

        return served_from_args(args.fmu, args.map, args.fmu_start, args.fmu_step_s)
    entry = plant_entry(args.model)  # unknown model: exit 2 naming the family
    if entry.family != "car-diesel":
        return _make_family_plant(args)
    if getattr(args, "param", None):
        raise ConfigError(f"--param applies to family plants, not to {args.model}", key="param")
    from plant.executive import Plant

    if args.stream_hz > args.rate_hz:
        raise ConfigError(
            f"--stream-hz {args.stream_hz:g} is faster than the step rate --rate-hz "
            f"{args.rate_hz:g}",
            key="stream_hz",
        )
    calibration = (
        load_calibration(args.cal, clamp=getattr(args, "clamp_cal", False)) if args.cal else None
    )
    if not args.rate_hz > 0:
        raise ConfigError(f"--rate-hz must be positive, got {args.rate_hz}", key="rate_hz")
    return Plant(
        args.model,
        part=args.part,
        calibration=calibration,
        seed=args.seed,
        method=args.method,
        dt_s=1.0 / args.rate_hz,
        noise=not args.no_noise,
    )


def load_calibration(path: str, *, clamp: bool = False) -> Any:
    """The calibration file at ``path`` for the ECU, its values checked against each label's
    physical limits (:func:`plant.ecu.labels.check_limits`): refused (``ConfigError`` naming
    label, cell and limit), or with ``clamp`` clamped to them with every clamped cell
    reported on stderr."""
    try:
        from plant.ecu.formats import load_file
        from plant.ecu.labels import clamp_to_limits
    except ImportError as exc:
        raise ConfigError(f"--cal: calibration formats not available: {exc}", key="cal") from exc
    data = load_file(path)
    if not clamp:
        return data  # the ECU refuses values beyond the limits when it takes the file
    data, report = clamp_to_limits(data)
    for line in report:
        sys.stderr.write(f"--clamp-cal: {path}: {line}\n")
    return data


def served_plant_from_serve_args(serve_args: Any) -> Any:
    """The plant that ``serve`` with these (FMU) arguments would serve, for in-process use."""
    p = argparse.ArgumentParser(add_help=False)
    add_arguments(p)
    args = p.parse_args(list(serve_args))
    check_numbers(args)
    return _make_plant(args)


def _make_family_plant(args: argparse.Namespace) -> Any:
    """A plant of the family other than the car diesel, served by input and output name."""
    from plant.family import get_plant
    from plant.link.served import ServedPlant

    for flag, given in (
        ("--cal", args.cal is not None),
        ("--clamp-cal", bool(getattr(args, "clamp_cal", False))),
        ("--part", args.part != "both"),
        ("--method", args.method != "euler"),
        ("--engine", args.engine is not None),
    ):
        if given:
            raise ConfigError(f"{flag} applies to the car diesel, not to {args.model}", key=flag)
    model = get_plant(args.model)
    if abs(args.rate_hz - model.model_rate_hz) > 1e-9 and args.rate_hz != 1000.0:
        raise ConfigError(
            f"--rate-hz {args.rate_hz:g}: {args.model} runs at its own {model.model_rate_hz:g} Hz",
            key="rate_hz",
        )
    params = _params(getattr(args, "param", []))
    if "seed" in {s.name for s in model.parameters()}:
        params.setdefault("seed", args.seed)
    if params:
        model.reset(**params)
    return ServedPlant(model)


def _params(items: list[str]) -> dict[str, float]:
    """``NAME=VALUE`` strings -> reset parameters (ConfigError naming a malformed one)."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise ConfigError(f"--param {item!r}: expected NAME=NUMBER", key="param")
    return out


def _transports(args: argparse.Namespace, key: bytes | None, plant: Any = None) -> list[Any]:
    out: list[Any] = []
    if args.udp and args.udp.lower() != "none":
        from plant.link.transport_udp import UdpServerTransport, parse_hostport

        host, port = parse_hostport(args.udp)
        out.append(UdpServerTransport(host, port, key=key, allow_remote=args.allow_remote))
    elif args.allow_remote:
        raise ConfigError("--allow-remote applies to --udp", key="allow_remote")
    if args.can:
        iface, sep, channel = args.can.partition("/")
        if not iface or not sep or not channel:
            raise ConfigError(f"--can {args.can!r} must be INTERFACE/CHANNEL", key="can")
        try:
            from plant.link.transport_can import CanServerTransport
        except ImportError as exc:
            raise ConfigError(f"--can: CAN support not available ({exc})", key="can") from exc
        can_codec = None
        model = getattr(plant, "model", None)  # a family plant behind plant.link.served
        if model is not None and hasattr(plant, "stream_signals"):
            from plant.link.can.family import FamilyCodec

            can_codec = FamilyCodec(model)
        out.append(CanServerTransport(iface, channel, can_codec=can_codec))
    if not out:
        raise ConfigError("nothing to serve on: give --udp HOST:PORT and/or --can", key="udp")
    return out


def _start(transports: list[Any], xcp: Any, args: argparse.Namespace) -> None:
    """Open every transport (and the XCP server); an address that cannot be bound (in use,
    not this machine's, no permission) is bad input naming the option and the address."""
    for t in transports:
        flag = "--can" if type(t).__name__.startswith("Can") else "--udp"
        try:
            t.start()
        except TransportError as exc:
            _close_all(transports, xcp)
            given = args.can if flag == "--can" else args.udp
            raise ConfigError(f"{flag} {given}: {_bind_reason(exc)}", key=flag) from exc
    if xcp is not None:
        try:
            xcp.start()
        except TransportError as exc:
            _close_all(transports, xcp)
            raise ConfigError(f"--xcp {args.xcp}: {_bind_reason(exc)}", key="--xcp") from exc


def _bind_reason(exc: TransportError) -> str:
    cause = exc.__cause__
    if isinstance(cause, OSError) and cause.errno == errno.EADDRINUSE:
        return "address already in use (another server is listening there; choose another port)"
    if isinstance(cause, OSError) and cause.errno == errno.EADDRNOTAVAIL:
        return "not an address of this machine"
    if isinstance(cause, OSError) and cause.errno == errno.EACCES:
        return "permission denied (ports below 1024 need privileges)"
    return str(exc)


def _close_all(transports: list[Any], xcp: Any) -> None:
    for t in transports:
        with contextlib.suppress(Exception):
            t.close()
    if xcp is not None:
        with contextlib.suppress(Exception):
            xcp.close()


def _set_rt_priority(priority: int) -> None:
    """SCHED_FIFO for the calling (runner) thread."""
    import os

    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        raise ConfigError(f"--rt-priority {priority} is outside {lo}..{hi}", key="rt_priority")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        raise ConfigError(
            f"--rt-priority {priority}: cannot set SCHED_FIFO ({exc}); run "
            "with CAP_SYS_NICE or leave the option out",
            key="rt_priority",
        ) from exc
    log.info("runner thread on SCHED_FIFO priority %d", priority)


def run(args: argparse.Namespace) -> int:
    """Handler of ``python -m plant serve`` (also wrapped by the calibration CLI)."""
    from plant.link.auth import load_key
    from plant.link.server import PlantServer, ServerConfig

    check_numbers(args)
    key = load_key(args.key) if args.key else None
    config = ServerConfig(
        clock=args.clock,
        stream_hz=args.stream_hz,
        watchdog_s=args.watchdog_ms / 1e3,
        max_speedup=args.max_speedup,
        spin_s=args.spin_us / 1e6,
        part=args.part,
        model=args.model,
    )
    if args.engine and args.part != "vehicle":
        raise ConfigError("--engine is only for --part vehicle", key="engine")
    if args.part == "vehicle" and not args.engine:
        raise ConfigError("--part vehicle needs --engine ADDRESS (the engine server)", key="engine")
    plant = _make_plant(args)
    transports = _transports(args, key, plant)
    coupling = None
    if args.part == "vehicle":
        from plant.link.coupling import EngineCoupling

        coupling = EngineCoupling.connect(
            args.engine, mode=args.coupling, link_hz=args.link_hz, dt_s=1.0 / args.rate_hz
        )
    server = PlantServer(plant, transports, config, coupling=coupling)
    xcp = None
    if args.xcp:
        from plant.link.xcp.server import for_plant

        xcp = for_plant(plant, args.xcp, allow_remote=args.allow_remote)

    stop = threading.Event()
    old = {}

    def _on_signal(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        old[sig] = signal.signal(sig, _on_signal)
    timer = None
    if args.duration_s is not None:
        timer = threading.Timer(args.duration_s, stop.set)
        timer.daemon = True
    try:
        _start(transports, xcp, args)
        for t in transports:
            sys.stdout.write(f"listening {t.address}\n")
        if xcp is not None:
            sys.stdout.write(f"listening {xcp.address}\n")
        sys.stdout.flush()
        gc.collect()
        gc.freeze()  # keep the collector's pauses off the real-time loop
        if args.rt_priority is not None:
            _set_rt_priority(args.rt_priority)
        if timer is not None:
            timer.start()
        server.serve_forever(stop)
    except TransportError:
        for t in transports:
            t.close()
        raise
    finally:
        if xcp is not None:
            xcp.close()
        if timer is not None:
            timer.cancel()
            if timer.is_alive():
                timer.join()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    stats = server.statistics()
    payload = {"state": server.state.name.lower(), "statistics": stats}
    if xcp is not None:
        payload["xcp"] = xcp.counters
    pace = stats["pacing"]
    lat = pace["lateness"]
    text = (
        f"stopped after {stats['steps']} steps ({stats['time_s']:.3f} s simulated, "
        f"{stats['wall_s']:.1f} s wall); clock {pace['mode']}: overruns "
        f"{pace['overruns']}, lateness p50 {lat['p50_us']:.0f} us, p99 {lat['p99_us']:.0f} "
        f"us, max {lat['max_us']:.0f} us; watchdog trips {stats['watchdog_trips']}"
    )
    emit(args, payload, text)
    return 0


def emit(args: argparse.Namespace, payload: dict[str, Any], text: str) -> None:
    """Print ``payload`` as one JSON line with ``--json``, else ``text``."""
    if getattr(args, "json", False):
        sys.stdout.write(json.dumps(payload, default=_json_default, allow_nan=False) + "\n")
    else:
        sys.stdout.write(text.rstrip("\n") + "\n")
    sys.stdout.flush()


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if hasattr(obj, "__fspath__"):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
