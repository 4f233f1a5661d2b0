"""The cycle-calibration stages of ``calibrate run`` for a campaign with ``[targets]``.

After the bench has measured the plan, :func:`run_cycle_stages` runs
:func:`calibrate.cyclecal.calibrate_cycle` (validation rounds measured on the same plant,
acceptance gate on every validate cycle) and writes the run directory:

- accepted: ``result/`` (as ``calibrate optimise`` writes it), ``calibration.<fmt>`` for every
  ``[export]`` format, ``validation/<cycle>/`` reports, ``cycle.json``;
- rejected: nothing under those names; the best candidate goes to ``rejected/`` (its maps as
  ``calibration.rejected.dcm`` and its figures) and ``cycle.json`` says why.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd

from calibrate import cyclecal
from calibrate.jsonio import to_jsonable

log = logging.getLogger(__name__)

_EXT = {"dcm": "dcm", "cdfx": "cdfx", "csv": "csv", "json": "json"}


def _run_side_plan(
    campaign: Any,
    campaign_text: str,
    ops: pd.DataFrame,
    pts: pd.DataFrame,
    store: Path,
    *,
    address: str | None,
    progress: bool | None,
    purpose: str,
) -> pd.DataFrame:
    """Measure ``pts`` (plan rows) on the bench into their own ``store``; its measurements."""
    from bench.runner import run_campaign
    from calibrate import planning
    from calibrate.benchspec import bench_spec
    from calibrate.fitting import load_store
    from plans.plan import Plan

    plan = Plan(
        points=pts,
        factors=planning.factors(campaign),
        meta={"campaign": campaign.campaign.name, "scope": "local", "purpose": purpose},
        operating_points=ops,
    )
    # a few validation points: on one plant, without a cluster of their own
    spec = dataclasses.replace(bench_spec(campaign, campaign_text), workers=None)
    run_campaign(spec, plan, store, address=address, progress=progress)
    return load_store(store).measurements


def bench_measure(
    campaign: Any,
    campaign_text: str,
    ops: pd.DataFrame,
    out_dir: Path,
    *,
    address: str | None = None,
    progress: bool | None = None,
) -> Callable[[pd.DataFrame], pd.DataFrame]:
    """``measure(settings) -> measurements``: run the settings on the bench as a small plan.

    Each call is its own store ``validation-<n>-<hash>.db`` in ``out_dir`` (named by the
    settings, so a resumed run reuses a finished measurement instead of repeating it).
    """
    from calibrate import planning

    counter = itertools.count()
    factors = planning.factors(campaign)
    names = [f.name for f in factors]

    def measure(settings: pd.DataFrame) -> pd.DataFrame:
        n = next(counter)
        pts = settings[["op_id", "speed_rpm", "torque_nm", *names]].copy().reset_index(drop=True)
        for f in factors:  # the bench sets what a plan may hold: inside the range, on the step
            v = pts[f.name].clip(f.low, f.high)
            if f.step:
                v = f.low + ((v - f.low) / f.step).round() * f.step
            pts[f.name] = v.clip(f.low, f.high)
        pts.insert(0, "point_id", range(len(pts)))
        pts["stage"] = 1
        pts["order"] = range(len(pts))
        store = out_dir / f"validation-{n}-{cyclecal.plan_hash(pts)}.db"
        return _run_side_plan(
            campaign,
            campaign_text,
            ops,
            pts,
            store,
            address=address,
            progress=progress,
            purpose="validation",
        )

    return measure


def augment_short_points(
    campaign: Any,
    rundir: Any,
    data: pd.DataFrame,
    ops: pd.DataFrame,
    campaign_text: str,
    *,
    address: str | None = None,
    progress: bool | None = None,
    say: Callable[[str], None] = log.info,
) -> pd.DataFrame:
    """Measure more points where limits left fewer than two per model parameter.

    Operating points short of ``2 * parameters`` valid measurements get a maximin
    augmentation inside their trust region, away from the infeasible points, measured into
    ``augment-<hash>.db``. Returns the new measurements (empty when none were needed).
    """
    from calibrate import planning
    from plans.augment import augment
    from plans.designs import n_parameters

    plan = rundir.read_plan()
    need = 2 * n_parameters(plan.space, campaign.design.model_order)
    done = data[data["status"] == "done"].groupby("op_id").size()
    counts = done.reindex(ops["op_id"], fill_value=0)
    short = counts[counts < need]
    if short.empty:
        return data.iloc[0:0]
    n = int((need - short).max())
    say(
        f"augmenting {len(short)} operating point(s) short of {need} valid points "
        f"({', '.join(f'op {o}: {c}' for o, c in short.items())}) by {n} each"
    )
    bad = data.loc[data["status"] != "done", "point_id"].astype(int).tolist()
    with planning.single_threaded_blas():
        aug = augment(
            plan,
            n,
            infeasible=bad or None,
            constraints=planning.constraints(campaign),
            model_order=campaign.design.model_order,
            seed=campaign.campaign.seed,
            ops=[int(o) for o in short.index],
            local_bounds=planning.local_design(campaign).get("local_bounds"),
        )
    new = aug.points[aug.points["stage"] == aug.points["stage"].max()].reset_index(drop=True)
    store = rundir.need("root") / f"augment-{cyclecal.plan_hash(new)}.db"
    return _run_side_plan(
        campaign,
        campaign_text,
        ops,
        new,
        store,
        address=address,
        progress=progress,
        purpose="augmentation",
    )


def _save_json(path: Path, doc: Any) -> None:
    from calibrate.jsonio import dumps
    from plant.fileio import atomic_write_text

    atomic_write_text(path, dumps(doc, indent=1))


def run_cycle_stages(
    campaign: Any,
    rundir: Any,
    *,
    address: str | None = None,
    progress: bool | None = None,
    say: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Optimise for ``[targets]``, gate on the cycles, write ``rundir`` (see the module)."""
    from calibrate.validation import validate
    from plant.ecu.formats import dump_file

    say = say or (lambda m: log.info("%s", m))
    out = rundir.need("root")
    sd = rundir.read_store()
    ops = sd.operating_points
    text = campaign.source_text or sd.campaign_text
    data = sd.measurements
    extra = augment_short_points(
        campaign, rundir, data, ops, text, address=address, progress=progress, say=say
    )
    if len(extra):
        data = pd.concat([data, extra], ignore_index=True)
    measure = None
    if campaign.optimisation.validate_rounds:
        measure = bench_measure(campaign, text, ops, out, address=address, progress=progress)
    res = cyclecal.calibrate_cycle(
        campaign, data, ops, measure=measure, cache_dir=out, progress=say
    )
    summary = to_jsonable(res.summary())
    files: list[str] = []
    if not res.accepted:
        rej = out / "rejected"
        rej.mkdir(exist_ok=True)
        dump_file(res.calibration, rej / "calibration.rejected.dcm", "dcm")
        _save_json(rej / "figures.json", summary)
        files.append(str(rej))
    else:
        opt_s = campaign.optimisation.model_copy(update={"budget": res.best.budgets})
        camp_final = campaign.model_copy(update={"optimisation": opt_s})
        res.optimum.maps = res.maps
        rundir.write_result(camp_final, res.optimum.fitted, res.optimum)
        res.optimum.fitted.save(rundir.need("models"))
        files += [str(rundir.models), str(rundir.result)]
        for fmt in campaign.export.formats:
            target = rundir.calibration_file(fmt)
            dump_file(res.calibration, target, fmt)
            files.append(str(target))
        say("trade-off sweep of the NOx target on the models")
        summary["tradeoff"] = to_jsonable(cyclecal.tradeoff(campaign, res, progress=say))
        start_cal = cyclecal.startcal.start_calibration(campaign)
        for cyc in cyclecal.cycles_of(campaign):
            rep = validate(
                res.calibration,
                baseline=start_cal,
                cycle=cyc,
                model=campaign.plant.model,
                limits=list(campaign.limits),
                simulate=cyclecal.driven_or_drive,
            )
            rep.runs[0].source = str(rundir.calibration_file("dcm"))
            rep.runs[1].source = "start calibration"
            d = validation_dir(rundir, cyc)
            rep.save(d)
            files.append(str(d))
    _save_json(out / "cycle.json", summary)
    files.append(str(out / "cycle.json"))
    summary["files"] = files
    return summary


def validation_dir(rundir: Any, cycle: str) -> Path:
    """Where the validation report of ``cycle`` goes (the tuning cycle's is ``validation``)."""
    return rundir.need("validation") / Path(cycle).stem
