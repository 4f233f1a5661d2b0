"""A campaign's whole optimisation: problems from the campaign, cycle, Pareto fronts, maps.

:func:`build_problems` turns a :class:`~calibrate.fitting.FittedSet` and a campaign into one
:class:`~calibrate.optimise.point.PointProblem` per operating point: factor bounds (tightened
by table constraints over speed or torque), the ``[optimisation]`` response limits with the
``margin_sigma`` back-off, the convex hull of that point's measurements, the campaign's linear
constraints evaluated at the point, table constraints between factors, and the feasibility
classifier when there is one. :func:`optimise_campaign` solves the cycle problem, traces a
fuel vs NOx Pareto front per point and fills the maps.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from calibrate.maps import MapFill, baseline_priors, fill_maps
from calibrate.optimise.cycle import CycleProblem, CycleResult, optimise_cycle
from calibrate.optimise.pareto import pareto_front
from calibrate.optimise.point import Linear, PointProblem
from plant.errors import ConfigError, OptimisationError

log = logging.getLogger(__name__)


def _table_curve(c: Any, value: float | np.ndarray, side: str) -> float | np.ndarray:
    vals = getattr(c, side)
    return np.interp(value, c.breakpoints, vals)


def build_problems(
    fitted: Any,
    campaign: Any,
    *,
    use_hull: bool = True,
    use_feasibility: bool = True,
    backoff: Mapping[Any, Mapping[str, float]] | None = None,
) -> list[PointProblem]:
    """One :class:`PointProblem` per operating point of ``fitted`` (see the module notes).

    ``backoff`` tightens limits per point: ``{op_id: {response: amount}}`` (subtracted from a
    ``max``, added to a ``min``).
    """
    opt = campaign.optimisation
    factors = list(fitted.factors)
    needed = _check_models(fitted, campaign, factors)
    limits = {k: (b.min, b.max) for k, b in opt.constraints.items()}
    problems = []
    for row in fitted.operating_points.itertuples(index=False):
        op, speed, torque = row.op_id, float(row.speed_rpm), float(row.torque_nm)
        label = f"op {op} ({speed:.0f} rpm, {torque:.0f} Nm)"
        pc = _point_constraints(campaign, factors, speed, torque, label)
        if use_hull and fitted.hulls is not None and op in fitted.hulls.hulls_:
            A, b = fitted.hulls.hulls_[op].linear_constraints()
            pc.linear.append(Linear(A, b, "hull"))
        if use_feasibility and fitted.feasibility is not None:
            pc.boundaries["feasibility"] = _feasibility_boundary(fitted.feasibility, speed, torque)
        problems.append(
            PointProblem(
                factors=factors,
                lower=pc.lower,
                upper=pc.upper,
                predict=fitted.point_predictor(
                    op, sorted(needed | ({"nox_g_h"} & set(fitted.responses)))
                ),
                objective=opt.objective,
                limits=_backed_off(limits, (backoff or {}).get(op, {})),
                margin_sigma=opt.margin_sigma,
                linear=pc.linear,
                boundaries=pc.boundaries,
                label=label,
            )
        )
    return problems


def _check_models(fitted: Any, campaign: Any, factors: list[str]) -> set[str]:
    """The responses the optimisation needs; :class:`ConfigError` when the models lack one."""
    opt = campaign.optimisation
    missing = [f for f in factors if f not in campaign.factors]
    if missing:
        raise ConfigError(f"the models' factors {missing} are not in the campaign")
    needed = {opt.objective, *opt.constraints, *opt.budget}
    absent = sorted(n for n in needed if n not in fitted.responses)
    if absent:
        raise ConfigError(
            f"optimisation needs model(s) for {', '.join(absent)}; fitted: "
            f"{', '.join(fitted.responses)}"
        )
    return needed


@dataclass
class _PointConstraints:
    """What the campaign's constraints leave of one operating point's factor space."""

    #: factor bounds (table constraints over speed or torque and the trust region applied)
    lower: np.ndarray
    upper: np.ndarray
    linear: list[Linear] = field(default_factory=list)
    #: nonlinear constraints ``g(X) >= 0`` by name
    boundaries: dict[str, Any] = field(default_factory=dict)


def _point_constraints(
    campaign: Any, factors: list[str], speed: float, torque: float, label: str
) -> _PointConstraints:
    """The campaign's ``[[constraints]]`` and trust region at one operating point.

    Raises :class:`OptimisationError` when a constraint excludes the point or leaves a factor
    no range.
    """
    lo = np.array([campaign.factors[f].low for f in factors], dtype=float)
    hi = np.array([campaign.factors[f].high for f in factors], dtype=float)
    pc = _PointConstraints(lo, hi)
    for ci, c in enumerate(campaign.constraints):
        cname = c.name or f"constraints[{ci}]"
        if c.kind == "linear":
            pc.linear += _linear_rows(c, cname, factors, speed, torque, label)
        elif c.over in ("speed_rpm", "torque_nm"):
            v = speed if c.over == "speed_rpm" else torque
            k = factors.index(c.factor)
            if c.low is not None:
                lo[k] = max(lo[k], float(_table_curve(c, v, "low")))
            if c.high is not None:
                hi[k] = min(hi[k], float(_table_curve(c, v, "high")))
        else:
            kf, ko = factors.index(c.factor), factors.index(c.over)
            pc.boundaries[cname] = _table_boundary(c, kf, ko)
    if getattr(campaign.design, "trust_region", None):
        from calibrate.startcal import trust_bounds

        for f, (tlo, thi) in trust_bounds(campaign, speed, torque).items():
            if f in factors:
                k = factors.index(f)
                lo[k], hi[k] = max(lo[k], tlo), min(hi[k], thi)
    if np.any(lo >= hi):
        bad = [f for f, a, b in zip(factors, lo, hi, strict=True) if a >= b]
        raise OptimisationError(
            f"{label}: table constraints leave no range for {', '.join(bad)}", binding=bad
        )
    return pc


def _linear_rows(
    c: Any, cname: str, factors: list[str], speed: float, torque: float, label: str
) -> list[Linear]:
    """A linear constraint at one operating point as ``A x <= b`` rows (speed, torque fixed).

    A constraint on speed and torque alone gives no rows: it admits the point or raises
    :class:`OptimisationError`.
    """
    a = np.array([c.coefficients.get(f, 0.0) for f in factors])
    coef = c.coefficients
    off = coef.get("speed_rpm", 0.0) * speed + coef.get("torque_nm", 0.0) * torque
    if not a.any():
        val = off
        if (c.upper is not None and val > c.upper) or (c.lower is not None and val < c.lower):
            raise OptimisationError(
                f"{label}: {cname} excludes this operating point", binding=[cname]
            )
        return []
    rows = []
    if c.upper is not None:
        rows.append(Linear(a, [c.upper - off], cname))
    if c.lower is not None:
        rows.append(Linear(-a, [off - c.lower], cname))
    return rows


def _table_boundary(c: Any, kf: int, ko: int) -> Callable[[np.ndarray], np.ndarray]:
    """A table constraint between two factors (columns ``kf``, ``ko``) as ``g(X) >= 0``."""

    def table(X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(X)
        g = np.full(len(X), np.inf)
        if c.low is not None:
            g = np.minimum(g, X[:, kf] - _table_curve(c, X[:, ko], "low"))
        if c.high is not None:
            g = np.minimum(g, _table_curve(c, X[:, ko], "high") - X[:, kf])
        return g

    return table


def _feasibility_boundary(clf: Any, speed: float, torque: float) -> Callable[..., np.ndarray]:
    """The feasibility classifier at one operating point as ``g(X) >= 0`` over the factors."""

    def feas(X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(X)
        full = np.column_stack([np.full(len(X), speed), np.full(len(X), torque), X])
        return clf.constraint(full)

    return feas


def _backed_off(
    limits: Mapping[str, tuple[float | None, float | None]], backoff: Mapping[str, float]
) -> dict[str, tuple[float | None, float | None]]:
    """``limits`` (``(min, max)`` per response) tightened by ``backoff`` per response."""
    lim_op = dict(limits)
    for name, amount in backoff.items():
        a, b = lim_op.get(name, (None, None))
        lim_op[name] = (None if a is None else a + amount, None if b is None else b - amount)
    return lim_op


@dataclass
class CampaignOptimum:
    """Everything :func:`optimise_campaign` produces.

    Attributes
    ----------
    cycle : CycleResult
    settings : DataFrame
        One row per operating point: op_id, speed_rpm, torque_nm, weight, factors, predicted
        responses (``S`` and ``S_sd``).
    pareto : DataFrame
        Pareto fronts of all points (``op_id`` column).
    maps : list of MapFill
    """

    cycle: CycleResult
    settings: pd.DataFrame
    pareto: pd.DataFrame
    maps: list[MapFill] = field(default_factory=list)
    #: the FittedSet the optimum was found on (set by :func:`optimise_with_validation`)
    fitted: Any = None

    @property
    def clamped(self) -> list[dict[str, Any]]:
        """Every clamped map cell."""
        return [c for m in self.maps for c in m.clamped]


def optimise_campaign(
    fitted: Any,
    campaign: Any,
    *,
    pareto: bool = True,
    pareto_trade: str = "nox_g_h",
    seed: int | None = None,
    maps: bool = True,
    backoff: Mapping[Any, Mapping[str, float]] | None = None,
    budget_backoff: Mapping[str, float] | None = None,
) -> CampaignOptimum:
    """Optimise the campaign's cycle, trace Pareto fronts and fill the maps.

    ``backoff`` (per point and response) and ``budget_backoff`` (per budget) tighten the
    campaign's limits and budgets, e.g. from validation measurements.

    Raises
    ------
    OptimisationError
        Infeasible point or budget (naming the binding constraint).
    ConfigError
        A response the optimisation needs has no model.
    """
    opt = campaign.optimisation
    seed = campaign.campaign.seed if seed is None else seed
    problems = build_problems(fitted, campaign, backoff=backoff)
    ops = fitted.operating_points
    budget = {k: v - (budget_backoff or {}).get(k, 0.0) for k, v in opt.budget.items()}
    cp = CycleProblem(
        points=problems,
        weights=ops["weight"].to_numpy(float),
        objective=opt.objective,
        budget=budget,
        smoothness=opt.smoothness,
        positions=ops[["speed_rpm", "torque_nm"]].to_numpy(float),
        margin_sigma=opt.margin_sigma,
    )
    cyc = optimise_cycle(cp, starts=opt.starts, seed=seed)
    settings = _settings_frame(ops, cyc)
    front = pd.DataFrame()
    if pareto and pareto_trade in fitted.responses and pareto_trade != opt.objective:
        front = _pareto_fronts(problems, ops, campaign, pareto_trade, seed)
    fills = _campaign_maps(settings, fitted, campaign) if maps else []
    return CampaignOptimum(cycle=cyc, settings=settings, pareto=front, maps=fills)


def _settings_frame(ops: pd.DataFrame, cyc: CycleResult) -> pd.DataFrame:
    """The cycle optimum per operating point: point, weight, factors, responses and sd."""
    rows = []
    for op, x, r, s in zip(
        ops.itertuples(index=False), cyc.settings, cyc.responses, cyc.sd, strict=True
    ):
        row: dict[str, Any] = {
            "op_id": op.op_id,
            "speed_rpm": float(op.speed_rpm),
            "torque_nm": float(op.torque_nm),
            "weight": float(op.weight),
            **x,
        }
        for k in r:
            row[k] = r[k]
            row[f"{k}_sd"] = s[k]
        rows.append(row)
    return pd.DataFrame(rows)


def _pareto_fronts(
    problems: list[PointProblem], ops: pd.DataFrame, campaign: Any, trade: str, seed: int
) -> pd.DataFrame:
    """Every point's objective against ``trade`` front (``op_id`` column); a failed one warns."""
    opt = campaign.optimisation
    fronts = []
    for op, p in zip(ops.itertuples(index=False), problems, strict=True):
        try:
            fr = pareto_front(
                p,
                trade,
                points=opt.pareto_points,
                starts=max(2, opt.starts // 2),
                seed=seed,
            )
        except OptimisationError as exc:
            log.warning("no Pareto front for %s: %s", p.label, exc)
            continue
        fr.insert(0, "op_id", op.op_id)
        fronts.append(fr)
    return pd.concat(fronts, ignore_index=True) if fronts else pd.DataFrame()


def _campaign_maps(settings: pd.DataFrame, fitted: Any, campaign: Any) -> list[MapFill]:
    """The ``[maps]`` filled from the optimum settings (on the baseline when asked)."""
    priors = None
    if campaign.maps.prior == "baseline" and campaign.maps.speed_rpm and campaign.maps.torque_nm:
        priors = baseline_priors(
            campaign.plant.model,
            fitted.factors,
            campaign.maps.speed_rpm,
            campaign.maps.torque_nm,
        )
    return fill_maps(
        settings,
        {f: (campaign.factors[f].low, campaign.factors[f].high) for f in fitted.factors},
        speed_bp=campaign.maps.speed_rpm,
        torque_bp=campaign.maps.torque_nm,
        labels=campaign.maps.labels,
        smoothing=campaign.maps.smoothing,
        weights=None,
        priors=priors,
        prior_weight=campaign.maps.prior_weight,
        **_map_shape(campaign),
    )


def _map_shape(campaign: Any) -> dict[str, Mapping[str, Any]]:
    m = campaign.maps
    out: dict[str, Mapping[str, Any]] = {}
    for key, table in (("gradient_limits", m.gradient_limits), ("monotonic", m.monotonic)):
        unknown = sorted(set(table) - set(campaign.factors))
        if unknown:
            raise ConfigError(
                f"maps.{key}: {', '.join(unknown)} not a factor "
                f"(factors: {', '.join(campaign.factors)})",
                key=f"maps.{key}",
            )
    if m.gradient_limits:
        out["gradient_limits"] = {
            k: (v.get("speed_rpm"), v.get("torque_nm")) for k, v in m.gradient_limits.items()
        }
    if m.monotonic:
        out["monotonic"] = {
            k: {("x" if a == "speed_rpm" else "y"): s for a, s in v.items()}
            for k, v in m.monotonic.items()
        }
    return out


@dataclass
class ValidationRound:
    """One round of :func:`optimise_with_validation`.

    Attributes
    ----------
    round : int
    points_used : int
        Measured points the models of this round were fitted on.
    predicted : dict
        Weighted totals predicted by the models at the round's optimum.
    measured : dict
        Weighted totals measured at the round's optimum (empty when not measured).
    violations : list of str
        Limits / budgets the measurement of the optimum violated.
    """

    round: int
    points_used: int
    predicted: dict[str, float]
    measured: dict[str, float]
    violations: list[str] = field(default_factory=list)

    @property
    def validated(self) -> bool:
        """Measured, and nothing violated."""
        return bool(self.measured) and not self.violations


def _violations(
    campaign: Any,
    meas: pd.DataFrame,
    w: np.ndarray,
    excess: dict[Any, dict[str, float]] | None = None,
    budget_excess: dict[str, float] | None = None,
) -> tuple[dict[str, float], list[str]]:
    opt = campaign.optimisation
    totals: dict[str, float] = {}
    bad: list[str] = []
    excess = {} if excess is None else excess
    budget_excess = {} if budget_excess is None else budget_excess
    if "status" in meas.columns:
        bad += [
            f"op {o}: not measurable"
            for o, st in zip(meas["op_id"], meas["status"], strict=True)
            if st != "done"
        ]
    for name in sorted({opt.objective, *opt.constraints, *opt.budget}):  # fixed key order
        if name in meas.columns:
            totals[name] = float(np.nansum(w * meas[name].to_numpy(float)))
    for name, lim in opt.constraints.items():
        if name not in meas.columns:
            continue
        for o, v in zip(meas["op_id"], meas[name].to_numpy(float), strict=True):
            over = 0.0
            if lim.max is not None and not v <= lim.max:
                over = v - lim.max
            elif lim.min is not None and not v >= lim.min:
                over = lim.min - v
            if over > 0:
                bad.append(f"op {o}: {name} = {v:.4g}")
                excess.setdefault(o, {})[name] = over
    for name, b in opt.budget.items():
        if name in totals and not totals[name] <= b:
            bad.append(f"budget {name}: {totals[name]:.4g} > {b:g}")
            budget_excess[name] = totals[name] - b
    return totals, bad


def default_fit(campaign: Any, ops: pd.DataFrame | None) -> Any:
    """``fit(frame) -> FittedSet`` with the campaign's responses, models and factor bounds."""
    from calibrate.fitting import fit_responses

    factors = list(campaign.factors)

    def fit(fr: pd.DataFrame) -> Any:
        return fit_responses(
            fr,
            factors,
            campaign.responses.signals,
            campaign.model,
            transforms=campaign.responses.transform,
            operating_points=ops,
            factor_bounds={f: (campaign.factors[f].low, campaign.factors[f].high) for f in factors},
            seed=campaign.campaign.seed,
            kfold=False,
        )

    return fit


def optimise_with_validation(
    frame: pd.DataFrame,
    campaign: Any,
    measure: Any,
    *,
    rounds: int = 3,
    fit: Any = None,
    pareto: bool = False,
    maps: bool = True,
    operating_points: pd.DataFrame | None = None,
    fitted: Any = None,
) -> tuple[CampaignOptimum, pd.DataFrame, list[ValidationRound]]:
    """Optimise, measure the optimum, add it to the data, refit and optimise again.

    The model-based calibration loop with validation points: each round fits the models,
    optimises, and measures the optimum settings (``measure(settings) -> frame`` with the
    measurements frame's columns, one row per operating point). When the measurement meets
    every ``[optimisation]`` limit and budget the optimum is validated and returned; else the
    measurements are added to the data (the models become exact where it matters) and the
    next round starts with the violated limits / budgets backed off by the measured excess
    (accumulated, plus 0.2 % of the limit), a constraint back-off as on a real bench. After
    ``rounds`` measured rounds without success the last optimum is returned (its violations
    are in the history). ``rounds = 0``: fit and optimise only.

    Parameters
    ----------
    frame : DataFrame
        Measurements (as for :func:`calibrate.fitting.fit_responses`).
    campaign : Campaign
    measure : callable
        ``measure(settings DataFrame) -> DataFrame`` (settings: ``op_id``, ``speed_rpm``,
        ``torque_nm`` and the factors).
    rounds : int
        Maximum number of validation measurements.
    fit : callable, optional
        ``fit(frame) -> FittedSet`` (default: :func:`~calibrate.fitting.fit_responses` with the
        campaign's responses, transforms, model settings and factor bounds).
    operating_points : DataFrame, optional
        ``op_id, speed_rpm, torque_nm, weight`` (the store's); default: the campaign's
        explicit ``[[operating_points]]`` in order (op_id 0, 1, ...).
    fitted : FittedSet, optional
        Models already fitted on ``frame`` (round 0 then does not refit).

    Returns
    -------
    optimum : CampaignOptimum
        Of the last round (maps and Pareto fronts computed for it when asked).
    data : DataFrame
        The measurements the last round's models were fitted on.
    history : list of ValidationRound
    """
    if rounds < 0:
        raise ConfigError(f"rounds must be >= 0, got {rounds}")
    ops = operating_points
    if ops is None and campaign.operating_points:
        ops = _campaign_points(campaign)
    if fit is None:
        fit = default_fit(campaign, ops)

    data = frame.copy()
    history: list[ValidationRound] = []
    back = _Backoff()
    k = 0
    while True:
        fitted = fit(data) if (fitted is None or k > 0) else fitted
        opt = back.optimise(fitted, campaign, pareto=False, maps=False)
        n_used = int((data["status"] == "done").sum()) if "status" in data.columns else len(data)
        rec = ValidationRound(k, n_used, dict(opt.cycle.totals), {})
        history.append(rec)
        if k < rounds:
            meas = _measure_optimum(campaign, opt, measure, rec, back)
        if k >= rounds or rec.validated:
            break
        data = _with_measurements(data, meas)
        k += 1
    if pareto or maps:
        opt = back.optimise(fitted, campaign, pareto=pareto, maps=maps)
    opt.fitted = fitted
    return opt, data, history


def _campaign_points(campaign: Any) -> pd.DataFrame:
    """The campaign's explicit ``[[operating_points]]`` as a frame (op_id 0, 1, ...)."""
    return pd.DataFrame(
        [
            {"op_id": i, "speed_rpm": o.speed_rpm, "torque_nm": o.torque_nm, "weight": o.weight}
            for i, o in enumerate(campaign.operating_points)
        ]
    )


@dataclass
class _Backoff:
    """Limit back-offs accumulated over validation rounds (see :func:`optimise_campaign`)."""

    #: per operating point and response
    points: dict[Any, dict[str, float]] = field(default_factory=dict)
    #: per budget
    budgets: dict[str, float] = field(default_factory=dict)

    def optimise(self, fitted: Any, campaign: Any, *, pareto: bool, maps: bool) -> CampaignOptimum:
        """:func:`optimise_campaign` with these back-offs."""
        return optimise_campaign(
            fitted,
            campaign,
            pareto=pareto,
            maps=maps,
            backoff=self.points,
            budget_backoff=self.budgets,
        )

    def add(
        self,
        campaign: Any,
        excess: Mapping[Any, Mapping[str, float]],
        budget_excess: Mapping[str, float],
    ) -> None:
        """Back off by the measured excess plus 0.2 % of the limit (or budget)."""
        cons, budget = campaign.optimisation.constraints, campaign.optimisation.budget
        backoff, budget_backoff = self.points, self.budgets
        for o, per in excess.items():
            for name, over in per.items():
                ref = abs(cons[name].max if cons[name].max is not None else cons[name].min)
                backoff.setdefault(o, {})[name] = (
                    backoff.get(o, {}).get(name, 0.0) + over + 0.002 * ref
                )
        for name, over in budget_excess.items():
            budget_backoff[name] = budget_backoff.get(name, 0.0) + over + 0.002 * abs(budget[name])


def _measure_optimum(
    campaign: Any, opt: CampaignOptimum, measure: Any, rec: ValidationRound, back: _Backoff
) -> pd.DataFrame:
    """Measure the optimum's settings, note totals and violations in ``rec``, back off."""
    factors = list(campaign.factors)
    meas = measure(opt.settings[["op_id", "speed_rpm", "torque_nm", *factors]])
    w = opt.settings["weight"].to_numpy(float)
    excess: dict[Any, dict[str, float]] = {}
    bexcess: dict[str, float] = {}
    rec.measured, rec.violations = _violations(campaign, meas, w, excess, bexcess)
    back.add(campaign, excess, bexcess)
    log.info("validation round %d: %s", rec.round, rec.violations or "validated")
    return meas


def _with_measurements(data: pd.DataFrame, meas: pd.DataFrame) -> pd.DataFrame:
    """``data`` with the rows of ``meas`` appended (numbered on from the last ``point_id``)."""
    next_id = int(data["point_id"].max()) + 1 if "point_id" in data.columns else len(data)
    meas = meas.copy()
    meas["point_id"] = np.arange(next_id, next_id + len(meas))
    return pd.concat([data, meas], ignore_index=True)
