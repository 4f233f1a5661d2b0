"""Glue between the campaign file and the ``bench`` package: campaign -> bench settings.

The bench knows nothing of calibrate's :class:`~calibrate.campaign.Campaign`; it is driven by
its own dataclasses (:mod:`bench.settings`). This module translates (as
:mod:`calibrate.planning` does for plans):

* :func:`limit_specs` - ``[[limits]]`` -> one :class:`bench.settings.LimitSpec` per level;
* :func:`bench_settings` - ``[factors]``, ``[bench]``, ``[[limits]]`` -> BenchSettings;
* :func:`plant_spec` - ``[plant]`` and the campaign seed -> PlantSpec;
* :func:`campaign_record` - name, hash, factors and text for the store;
* :func:`bench_spec` - all of them (what :func:`bench.runner.run_campaign` takes).
"""

from __future__ import annotations

import json
from collections.abc import Iterable

from bench.control import HoldSettings
from bench.limits import LEVELS
from bench.settings import (
    BenchSettings,
    BenchSpec,
    CampaignRecord,
    FactorRange,
    LimitSpec,
    PlantSpec,
)
from bench.steady import DEFAULT_TOLERANCES, Tolerance
from calibrate.campaign import Campaign, Limit
from plant.errors import ConfigError


def limit_specs(limits: Iterable[Limit]) -> list[LimitSpec]:
    """Expand campaign ``[[limits]]`` sections into one :class:`LimitSpec` per level."""
    out: list[LimitSpec] = []
    for lim in limits:
        for level in LEVELS:
            for side in ("high", "low"):
                value = getattr(lim, f"{level}_{side}")
                if value is not None:
                    out.append(
                        LimitSpec(
                            lim.signal,
                            level,
                            side,
                            float(value),
                            float(lim.persistence_s),
                            float(lim.hysteresis),
                        )
                    )
    return out


def _tolerances(campaign: Campaign) -> dict[str, Tolerance]:
    b = campaign.bench
    if b.steady:
        return {k: Tolerance(v.range, v.slope_per_s) for k, v in b.steady.items()}
    tolerances = dict(DEFAULT_TOLERANCES)
    if b.hold == "torque" and "torque_nm" in tolerances:
        # the default torque tolerance follows the torque hold's tolerance
        tolerances["torque_nm"] = Tolerance(
            max(4.0 * b.torque_tol_nm, tolerances["torque_nm"].range),
            tolerances["torque_nm"].slope_per_s,
        )
    return tolerances


def bench_settings(campaign: Campaign) -> BenchSettings:
    """The executor settings of a loaded campaign."""
    b = campaign.bench
    return BenchSettings(
        factors=list(campaign.factors),
        bounds={f: (float(v.low), float(v.high)) for f, v in campaign.factors.items()},
        limits=limit_specs(campaign.limits),
        tolerances=_tolerances(campaign),
        hold=HoldSettings(
            hold=b.hold,
            torque_tol_nm=b.torque_tol_nm,
            trim_gain_per_s=b.trim_gain_per_s,
            ramps=dict(b.ramp_per_s),
        ),
        settle_s=b.settle_s,
        window_s=b.window_s,
        measure_s=b.measure_s,
        timeout_s=b.timeout_s,
        max_attempts=b.max_attempts,
        max_retries=b.max_retries,
        approach_steps=b.approach_steps,
        dwell_s=b.dwell_s,
        recover_s=b.recover_s,
        speed_tol_rpm=b.speed_tol_rpm,
        safe_speed_rpm=b.safe_speed_rpm,
        safe_torque_nm=b.safe_torque_nm,
        control_period_s=b.control_period_s,
        trace_hz=b.trace_hz,
    )


def plant_spec(campaign: Campaign) -> PlantSpec:
    """The ``[plant]`` section (and the campaign's seed) as a :class:`PlantSpec`."""
    pl = campaign.plant
    return PlantSpec(
        model=pl.model,
        address=pl.address,
        clock=pl.clock,
        seed=int(campaign.campaign.seed),
        cal=pl.cal,
        max_speedup=float(pl.max_speedup),
        stream_hz=float(pl.stream_hz),
        watchdog_ms=float(pl.watchdog_ms),
        serve_args=_fmu_serve_args(campaign),
        calibration=pl.calibration,
        xcp=pl.xcp,
        measure=tuple(campaign.responses.signals),
        xcp_factors=pl.xcp_factors,
        map_labels=tuple(sorted(campaign.maps.labels.items())),
    )


def _fmu_serve_args(campaign: Campaign) -> tuple[str, ...]:
    """``[plant] fmu`` as ``calibrate plant serve`` arguments (the FMU path relative to the
    campaign file)."""
    from pathlib import Path

    pl = campaign.plant
    if pl.fmu is None:
        return ()
    path = Path(pl.fmu)
    if not path.is_absolute() and campaign.source_path:
        path = Path(campaign.source_path).parent / path
    args = ["--fmu", str(path)]
    for sig, target in pl.signals.items():
        for var in [target] if isinstance(target, str) else list(target.values()):
            args += ["--map", f"{sig}={var}"]
    for var, value in pl.fmu_start.items():
        args += ["--fmu-start", f"{var}={value!r}"]
    if pl.fmu_step_s is not None:
        args += ["--fmu-step-s", repr(pl.fmu_step_s)]
    return tuple(args)


def campaign_record(campaign: Campaign, text: str | None = None) -> CampaignRecord:
    """Name, hash, factors and source text of a campaign, as the store keeps them.

    Parameters
    ----------
    campaign : Campaign
        The loaded campaign (its ``source_hash`` identifies the file).
    text : str, optional
        The campaign file's text (without it the campaign is kept as JSON).
    """
    if text is None:
        text = json.dumps(campaign.model_dump(mode="json", by_alias=True))
    return CampaignRecord(
        name=str(campaign.campaign.name),
        sha256=str(campaign.source_hash),
        factors=tuple(
            FactorRange(name, float(f.low), float(f.high), f.unit)
            for name, f in campaign.factors.items()
        ),
        text=text,
    )


def bench_spec(
    campaign: Campaign, text: str | None = None, *, workers: int | None = None
) -> BenchSpec:
    """Everything the bench needs from a campaign.

    Parameters
    ----------
    campaign : Campaign
        The loaded campaign.
    text : str, optional
        The campaign file's text (kept in a new store).
    workers : int, optional
        Distribute the points over this many workers (default: the campaign's
        ``[bench] workers``; neither: one plant in this process).
    """
    if workers is None:
        workers = campaign.bench.workers
    if workers is not None and int(workers) < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}", key="workers")
    return BenchSpec(
        campaign=campaign_record(campaign, text),
        settings=bench_settings(campaign),
        plant=plant_spec(campaign),
        workers=int(workers) if workers is not None else None,
    )
