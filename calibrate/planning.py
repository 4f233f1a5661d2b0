"""Glue between the campaign file and the ``plans`` package: campaign -> plans objects -> Plan.

* :func:`factors`, :func:`constraints`, :func:`design_spec` translate campaign sections;
* :func:`operating_points` resolves the operating points (explicit list, grid, or clustered
  from a drive cycle simulated on the campaign's plant model);
* :func:`plan_from_campaign` makes the plan; :func:`check_plan` validates a plan file against
  a campaign; :func:`plot_plan` draws the pair plot with the infeasible region shaded.
"""

from __future__ import annotations

import contextlib
import io
import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from calibrate import campaign as cmp
from calibrate.outputs import PNG_METADATA
from plans import constraints as pc
from plans import io as pio
from plans import operating as pop
from plans.factors import Factor
from plans.generate import DesignSpec, make_plan
from plans.plan import Plan
from plant.errors import ConfigError, PlanError, PlantError
from plant.fileio import atomic_write_bytes
from plant.signals import BY_NAME as SIGNALS

log = logging.getLogger(__name__)


def factors(campaign: cmp.Campaign) -> list[Factor]:
    """The campaign's factors as :class:`plans.factors.Factor` (unit from the signal
    dictionary when not given)."""
    out = []
    for name, f in campaign.factors.items():
        unit = f.unit or (SIGNALS[name].unit if name in SIGNALS else None)
        out.append(
            Factor(
                name=name,
                low=f.low,
                high=f.high,
                unit=unit,
                step=f.step,
                levels=tuple(f.levels) if f.levels is not None else None,
            )
        )
    return out


def constraints(campaign: cmp.Campaign) -> list[pc.LinearConstraint | pc.TableConstraint]:
    """The campaign's ``[[constraints]]`` as plans constraint objects."""
    out: list[pc.LinearConstraint | pc.TableConstraint] = []
    for i, c in enumerate(campaign.constraints):
        try:
            if isinstance(c, cmp.LinearConstraint):
                out.append(
                    pc.LinearConstraint(
                        dict(c.coefficients), upper=c.upper, lower=c.lower, name=c.name
                    )
                )
            else:
                out.append(
                    pc.TableConstraint(
                        c.factor, c.over, list(c.breakpoints), low=c.low, high=c.high, name=c.name
                    )
                )
        except ConfigError as exc:
            raise ConfigError(f"constraints[{i}]: {exc}", key=f"constraints[{i}]") from None
    return out


def design_spec(campaign: cmp.Campaign) -> DesignSpec:
    """The ``[design]`` section as a :class:`plans.generate.DesignSpec`."""
    d = campaign.design
    return DesignSpec(
        type=d.type,
        points=d.points,
        scope=d.scope,
        model_order=d.model_order,
        center_points=d.center_points,
        candidates=d.candidates,
        options=dict(d.options),
    )


def cycle_trace(campaign: cmp.Campaign) -> pd.DataFrame:
    """Speed / torque trace of the ``[operating_cycle]`` cycle on the campaign's plant model,
    driven with the start calibration (``[plant] cal`` or the shipped baseline).
    """
    from calibrate.startcal import start_calibration
    from plant.cycles import check_cycle_name
    from plant.simulation import simulate_cycle

    oc = campaign.operating_cycle
    if oc is None:
        raise ConfigError("no [operating_cycle] section", key="operating_cycle")
    check_cycle_name(oc.cycle)
    log.info(
        "simulating the %s cycle on %s to derive %d operating points",
        oc.cycle,
        campaign.plant.model,
        oc.points,
    )
    result = simulate_cycle(
        oc.cycle, model=campaign.plant.model, calibration=start_calibration(campaign)
    )
    trace = getattr(result, "trace", result)
    if not isinstance(trace, pd.DataFrame):
        raise PlantError("simulate_cycle did not return a trace DataFrame")
    return trace


def operating_points(campaign: cmp.Campaign) -> pd.DataFrame:
    """Operating points of the campaign: ``op_id, speed_rpm, torque_nm, weight``.

    From ``[[operating_points]]`` (weights normalised), ``[operating_grid]`` (equal weights)
    or ``[operating_cycle]`` (k points clustered from the simulated cycle by dwell time).

    Raises
    ------
    ConfigError
        None of the three is given.
    """
    if campaign.operating_points:
        return pop.explicit_points(
            [
                {"speed_rpm": p.speed_rpm, "torque_nm": p.torque_nm, "weight": p.weight}
                for p in campaign.operating_points
            ]
        )
    if campaign.operating_grid is not None:
        g = campaign.operating_grid
        return pop.grid_points(g.speed_rpm, g.torque_nm)
    if campaign.operating_cycle is not None:
        oc = campaign.operating_cycle
        trace = cycle_trace(campaign)
        return pop.from_trace(
            trace,
            oc.points,
            min_torque_nm=oc.min_torque_nm,
            min_speed_rpm=oc.min_speed_rpm,
            seed=campaign.campaign.seed,
        )
    raise ConfigError(
        "no operating points: give [[operating_points]], [operating_grid] or [operating_cycle]",
        key="operating_points",
    )


_operating_points = operating_points


def weight_mismatch(campaign: cmp.Campaign, ops: pd.DataFrame, trace: pd.DataFrame) -> list[str]:
    """Explicit operating-point weights far from the cycle's time share, one line per point.

    Every fired sample of the cycle ``trace`` (torque above 1 % of the points' largest) is
    given to its nearest operating point (speed and torque scaled to the points' span); a
    point whose weight is off by more than 0.05 and by more than a factor of 2 is named.
    """
    w = ops["weight"].to_numpy(float)
    P = ops[["speed_rpm", "torque_nm"]].to_numpy(float)
    span = np.maximum(np.ptp(P, axis=0), 1.0)
    q = trace["torque_nm"].to_numpy(float)
    fired = q >= 0.01 * max(float(P[:, 1].max()), 1.0)
    X = trace[["speed_rpm", "torque_nm"]].to_numpy(float)[fired]
    if not len(X):
        return []
    near = np.argmin((((X[:, None, :] - P[None]) / span) ** 2).sum(axis=2), axis=1)
    share = np.bincount(near, minlength=len(P)) / len(X)
    out = []
    for i, (wi, si) in enumerate(zip(w, share, strict=True)):
        if abs(wi - si) > 0.05 and not 0.5 <= (wi + 1e-9) / (si + 1e-9) <= 2.0:
            out.append(
                f"operating point {i} ({P[i, 0]:.0f} rpm, {P[i, 1]:.0f} Nm): weight {wi:.3f} "
                f"but {si:.3f} of the fired {cycle_of(campaign)} time is nearest to it"
            )
    return out


def cycle_of(campaign: cmp.Campaign) -> str:
    """The cycle a campaign is tuned on: ``[operating_cycle]``'s, else the first validate one."""
    oc = campaign.operating_cycle
    return oc.cycle if oc is not None else campaign.validate_.cycle_list()[0]


def warn_weights(campaign: cmp.Campaign, ops: pd.DataFrame) -> list[str]:
    """With ``[targets]`` and explicit points: :func:`weight_mismatch` on the tuning cycle
    driven with the start calibration, each line logged as a warning."""
    if not (campaign.targets and campaign.operating_points):
        return []
    from calibrate.startcal import start_calibration
    from plant.simulation import simulate_cycle

    res = simulate_cycle(
        cycle_of(campaign), campaign.plant.model, calibration=start_calibration(campaign)
    )
    lines = weight_mismatch(campaign, ops, res.trace)
    for line in lines:
        log.warning("%s", line)
    return lines


def single_threaded_blas() -> contextlib.AbstractContextManager:
    """Context limiting BLAS to one thread (threadpoolctl, when installed).

    Plan generation multiplies many small matrices; on a loaded machine a multi-threaded BLAS
    spends most of its time synchronising threads (measured 5-10x slower on 2 busy cores).
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def plan_from_campaign(
    campaign: cmp.Campaign,
    *,
    operating_points: pd.DataFrame | None = None,
    feasibility: Callable[[pd.DataFrame], np.ndarray] | None = None,
) -> Plan:
    """Make the campaign's DoE plan.

    Parameters
    ----------
    campaign : Campaign
        A loaded campaign.
    operating_points : DataFrame, optional
        Use these instead of resolving the campaign's (e.g. already clustered from a cycle).
    feasibility : callable, optional
        A boundary / feasibility model ``X_physical DataFrame -> boolean array`` honoured in
        addition to the campaign's constraints (not stored in the plan file).

    Returns
    -------
    Plan
        Stage 0, with ``meta["campaign"]`` and ``meta["campaign_hash"]`` set.
    """
    ops = operating_points if operating_points is not None else _operating_points(campaign)
    _check_size(campaign, len(ops))
    beyond = full_load_problems(campaign, ops)
    if beyond:
        head = beyond[0] if len(beyond) == 1 else f"{len(beyond)} operating points"
        raise PlanError(f"beyond what the plant can run: {head}", problems=beyond)
    cons: list = list(constraints(campaign))
    if feasibility is not None:
        cons.append(pc.FeasibilityConstraint(feasibility, name="feasibility model"))
    local = local_design(campaign)
    with single_threaded_blas():
        plan = make_plan(
            factors(campaign),
            design_spec(campaign),
            operating_points=ops,
            constraints=cons,
            seed=campaign.campaign.seed,
            global_ranges=dict(campaign.design.ranges) or None,
            **local,
        )
    plan.meta["campaign"] = campaign.campaign.name
    if campaign.source_hash:
        plan.meta["campaign_hash"] = campaign.source_hash
    return plan


def local_design(campaign: cmp.Campaign) -> dict[str, Any]:
    """``local_bounds`` / ``start_point`` of :func:`plans.generate.make_plan` (trust region)."""
    from calibrate import startcal

    d = campaign.design
    out: dict[str, Any] = {}
    if d.scope != "local":
        return out
    if d.trust_region:
        out["local_bounds"] = lambda ctx: startcal.trust_bounds(
            campaign, ctx["speed_rpm"], ctx["torque_nm"]
        )
    if d.start_point:

        def start(ctx: Mapping[str, float]) -> dict[str, float]:
            ops = pd.DataFrame([{"op_id": 0, **ctx}])
            row = startcal.start_settings(campaign, ops).iloc[0]
            return {f: float(row[f]) for f in campaign.factors}

        out["start_point"] = start
    return out


def check_plan(plan: Plan, campaign: cmp.Campaign) -> None:
    """Validate a plan against the campaign: its identity (the sidecar's campaign name and
    hash), its rows against its operating points and those against the campaign's, then the
    factors, bounds and constraints.

    Raises
    ------
    PlanError
        Every problem found (see :func:`plan_identity_problems` and
        :func:`plans.io.check_plan`).
    """
    problems = plan_identity_problems(plan, campaign)
    if problems:
        head = problems[0] if len(problems) == 1 else f"{len(problems)} problems"
        raise PlanError(
            f"the plan does not belong to campaign {campaign.campaign.name!r}: {head}",
            problems=problems,
        )
    pio.check_plan(plan, factors(campaign), constraints(campaign))


def plan_identity_problems(plan: Plan, campaign: cmp.Campaign) -> list[str]:
    """Why ``plan`` is not a plan of ``campaign`` (empty: it is).

    The sidecar's campaign name and file hash must be the campaign's; every row must sit at
    its operating point's speed and torque; the operating points must be the campaign's
    (compared directly for explicit and grid points; cycle-derived ones are covered by the
    hash, they follow from the file).
    """
    out: list[str] = []
    name, digest = plan.meta.get("campaign"), plan.meta.get("campaign_hash")
    if name and name != campaign.campaign.name:
        out.append(f"the plan was made for campaign {name!r}")
    if digest and campaign.source_hash and digest != campaign.source_hash:
        out.append(
            f"the plan was made from another version of the campaign file (sha256 "
            f"{str(digest)[:12]}, the file is {campaign.source_hash[:12]}); make a new plan"
        )
    ops = plan.operating_points.set_index("op_id")
    pts = plan.points
    for col in ("speed_rpm", "torque_nm"):
        if col not in pts.columns:
            continue
        want = pts["op_id"].map(ops[col]) if col in ops.columns else None
        if want is None:
            continue
        bad = pts[~np.isclose(pts[col].to_numpy(float), want.to_numpy(float), atol=1e-6)]
        for pid, op, v in zip(bad["point_id"], bad["op_id"], bad[col], strict=True):
            out.append(
                f"point {pid}: {col} {v:g} is not that of its operating point {op} "
                f"({ops.loc[op, col]:g})"
                if op in ops.index
                else f"point {pid}: unknown operating point {op}"
            )
            if len(out) >= 20:
                break
        if len(bad) > 20:
            out.append(f"... and {len(bad) - 20} more points off their operating point ({col})")
    if campaign.operating_points or campaign.operating_grid is not None:
        mine = operating_points(campaign)
        a = np.sort(mine[["speed_rpm", "torque_nm"]].to_numpy(float), axis=0)
        b = np.sort(ops[["speed_rpm", "torque_nm"]].to_numpy(float), axis=0)
        if a.shape != b.shape or not np.allclose(a, b, atol=1e-6):
            out.append(
                "its operating points ("
                + ", ".join(f"{s:g}/{t:g}" for s, t in b[:10])
                + ") are not the campaign's ("
                + ", ".join(f"{s:g}/{t:g}" for s, t in a[:10])
                + ") [rpm/Nm]"
            )
    return out


def full_load_problems(campaign: cmp.Campaign, ops: pd.DataFrame) -> list[str]:
    """Operating points the campaign's plant cannot reach: torque above its full-load curve
    (the baseline calibration's, noise-free) or speed beyond its speed range."""
    try:
        from plant.ecu.baseline import baseline_tables
        from plant.models.steady import full_load
    except ImportError as exc:  # pragma: no cover - the plant package is part of the project
        log.warning("no full-load check of the operating points: %s", exc)
        return []
    model = campaign.plant.model
    try:
        speeds = np.asarray(baseline_tables(model).speed_rpm, float)
    except (KeyError, ValueError, ConfigError) as exc:
        log.warning("no full-load check of the operating points (%s): %s", model, exc)
        return []
    curve = np.array([full_load(model, float(n))["torque_nm"] for n in speeds])
    out = []
    for op, n, t in zip(ops["op_id"], ops["speed_rpm"], ops["torque_nm"], strict=True):
        n, t = float(n), float(t)
        where = f"operating point {op} ({n:g} rpm, {t:g} Nm)"
        if n < speeds[0] or n > speeds[-1]:
            out.append(
                f"{where}: speed outside the {model} engine's {speeds[0]:g}-{speeds[-1]:g} rpm"
            )
            continue
        limit = float(np.interp(n, speeds, curve))
        if t > limit * 1.02 + 1.0:
            out.append(f"{where}: beyond the {model} full-load curve ({limit:.0f} Nm at {n:g} rpm)")
    return out


#: Largest plan :func:`plan_from_campaign` makes (points in total, and candidate points per
#: design); beyond, a clear error instead of minutes of work or a MemoryError.
MAX_PLAN_POINTS = 100_000
MAX_CANDIDATE_VALUES = 50_000_000


def _check_size(campaign: cmp.Campaign, n_ops: int) -> None:
    d = campaign.design
    total = d.points * (n_ops if d.scope == "local" else 1)
    if total > MAX_PLAN_POINTS:
        raise PlanError(
            f"design.points: {d.points} points"
            + (f" x {n_ops} operating points" if d.scope == "local" else "")
            + f" = {total} plan points; at most {MAX_PLAN_POINTS} are supported"
        )
    values = d.candidates * (len(campaign.factors) + 2)
    if values > MAX_CANDIDATE_VALUES:
        raise PlanError(
            f"design.candidates: {d.candidates} candidates x {len(campaign.factors) + 2} "
            f"inputs is too large (at most {MAX_CANDIDATE_VALUES} values)"
        )


# -- plot ---------------------------------------------------------------------------------
def _feasibility_samples(plan: Plan, n: int, seed: int) -> tuple[pd.DataFrame, np.ndarray]:
    rng = np.random.default_rng(seed)
    cols: dict[str, np.ndarray] = {}
    for f in plan.factors:
        x = rng.uniform(f.low, f.high, n)
        cols[f.name] = f.snap(x) if f.discrete else x
    ops = plan.operating_points
    if plan.scope == "global" and plan.meta.get("variables"):
        for v, (lo, hi) in plan.meta["variables"].items():
            cols[v] = rng.uniform(lo, hi, n)
    elif len(ops):
        pick = rng.integers(len(ops), size=n)
        cols["speed_rpm"] = ops["speed_rpm"].to_numpy(float)[pick]
        cols["torque_nm"] = ops["torque_nm"].to_numpy(float)[pick]
    df = pd.DataFrame(cols)
    ok = pc.feasible(df, plan.constraints) if plan.constraints else np.ones(n, dtype=bool)
    return df, ok


def plot_plan(
    plan: Plan, path: str | Path, *, samples: int = 40000, bins: int = 40, seed: int = 0
) -> Path:
    """Pair plot of the design's two-factor projections, infeasible region shaded.

    A global design also shows speed and torque (its operating variables).

    For every factor pair the shading is the share of random points (other factors and the
    operating point drawn at random) in each cell that violate a constraint: dark where the
    pair's values are infeasible whatever the other factors are. Points are coloured by
    operating point, marked by stage. Written atomically (PNG, Agg backend).
    """
    import matplotlib
    from matplotlib.figure import Figure  # no pyplot: renders with the Agg canvas

    variables = list(plan.factors)
    if plan.scope == "global" and plan.meta.get("variables"):
        variables = [
            Factor(v, float(lo), float(hi), unit=SIGNALS[v].unit if v in SIGNALS else None)
            for v, (lo, hi) in plan.meta["variables"].items()
        ] + variables
    names = [f.name for f in variables]
    k = len(names)
    out = Path(path)
    if k < 2:
        raise PlanError("a pair plot needs at least two factors")
    df, ok = _feasibility_samples(plan, samples, seed)
    m = k - 1
    fig = Figure(figsize=(2.6 * m + 1.2, 2.6 * m + 0.6), layout="constrained")
    axes = fig.subplots(m, m, squeeze=False)
    pts = plan.points
    ops = sorted(pts["op_id"].unique())
    cmap = matplotlib.colormaps["viridis"]
    colours = {o: cmap(i / max(1, len(ops) - 1)) for i, o in enumerate(ops)}
    markers = ["o", "^", "s", "D", "v", "P", "X"]
    by = {f.name: f for f in variables}
    for r in range(m):
        for c in range(m):
            ax = axes[r][c]
            if c > r:
                ax.set_axis_off()
                continue
            fx, fy = by[names[c]], by[names[r + 1]]
            if plan.constraints:
                tot, xe, ye = np.histogram2d(
                    df[fx.name],
                    df[fy.name],
                    bins=bins,
                    range=[[fx.low, fx.high], [fy.low, fy.high]],
                )
                bad, _, _ = np.histogram2d(df[fx.name][~ok], df[fy.name][~ok], bins=[xe, ye])
                with np.errstate(invalid="ignore", divide="ignore"):
                    frac = np.where(tot > 0, bad / tot, np.nan)
                ax.imshow(
                    frac.T,
                    origin="lower",
                    extent=(fx.low, fx.high, fy.low, fy.high),
                    aspect="auto",
                    cmap="Greys",
                    vmin=0,
                    vmax=1.4,
                    alpha=0.8,
                    interpolation="nearest",
                )
            for s, grp in pts.groupby("stage"):
                ax.scatter(
                    grp[fx.name],
                    grp[fy.name],
                    s=9,
                    c=[colours[o] for o in grp["op_id"]],
                    marker=markers[int(s) % len(markers)],
                    linewidths=0.3,
                    edgecolors="k",
                    label=f"stage {int(s)}",
                )
            ax.set_xlim(fx.low, fx.high)
            ax.set_ylim(fy.low, fy.high)
            if r == m - 1:
                ax.set_xlabel(f"{fx.name} [{fx.unit}]" if fx.unit else fx.name)
            else:
                ax.tick_params(labelbottom=False)
            if c == 0:
                ax.set_ylabel(f"{fy.name} [{fy.unit}]" if fy.unit else fy.name)
            else:
                ax.tick_params(labelleft=False)
    if pts["stage"].nunique() > 1:
        axes[0][0].legend(fontsize=7, loc="best")
    title = (
        f"{plan.meta.get('design', '')} {plan.scope}: {len(pts)} points, "
        f"{len(ops)} operating points (shaded: share of infeasible settings)"
    )
    fig.suptitle(title, fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=110, format="png", metadata=PNG_METADATA)
    atomic_write_bytes(out, buf.getvalue())
    return out
