"""Cycle calibration: targets in the cycle's units, proved on the plant's drive cycles.

The loop a calibration engineer runs, from measured DoE data to an accepted calibration:

1. **Start figures.** Every ``[validate]`` cycle is driven with the start calibration (the ECU
   baseline or ``[plant] cal``); this gives the reference of relative targets
   (``"0.75 * start"``) and the cycle the operating points stand for.
2. **Targets -> budgets.** A cycle figure (NOx mg/km) is, to first order, proportional to the
   time-weighted sum of its steady-state rate over the operating points,
   ``F ~= c * sum_i w_i r_i * T_fired / D`` (``w_i`` the share of the fired cycle time, ``T`` the
   fired time, ``D`` the distance, ``c`` the ratio of the driven cycle to its quasi-static
   estimate, measured with the start calibration). So a target ``F <= F_max`` becomes the
   weighted budget ``sum_i w_i r_i <= (F_max / F_start) * sum_i w_i r_i(start)``, with the
   start's rates measured at the centre points. :func:`budget_from_target` and
   :func:`figure_from_weighted` are that conversion both ways.
3. **Optimise with validation rounds** (:func:`~calibrate.optimise.campaign.
   optimise_with_validation`): the optimum is measured on the bench, added to the data, the
   models refitted and the misses backed off.
4. **Maps** (:func:`fill_cycle_maps`): the start calibration's maps plus a smooth correction
   fitted to the optimum at the operating points (weighted by their cycle share), kept inside
   the trust region; cells the cycle does not visit keep the start calibration exactly.
5. **Acceptance gate** (:func:`calibrate_cycle`): the maps are driven on every validate cycle;
   if a target is missed every budget is re-scaled by its measured ratio (target / measured)
   and the optimisation repeated, at most ``gate_rounds`` times. Only a calibration that meets
   every target on every cycle is accepted; otherwise the best candidate is returned marked
   rejected.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from calibrate import startcal
from calibrate.campaign import TARGET_RESPONSES
from plant.errors import ConfigError, OptimisationError

log = logging.getLogger(__name__)

#: cycle figures reported per cycle
FIGURES = ("fuel_l_100km", "co2_g_km", "nox_mg_km", "soot_mg_km", "t_exh_max_c")


# ------------------------------------------------------------------------- cycle figures
#: the latest results of :func:`drive` in this process:
#: ``(cycle, id(calibration)) -> (calibration, CycleResult)`` (the object is kept so that a
#: reused id can never return another calibration's drive)
DRIVEN: dict[tuple[str, int], tuple[Any, Any]] = {}


def drive(cycle: str, campaign: Any, calibration: Any = None) -> Any:
    """Drive ``cycle`` (name or CSV) on the campaign's plant; ``None`` = start calibration."""
    from plant.simulation import simulate_cycle

    cal = calibration if calibration is not None else startcal.start_calibration(campaign)
    res = simulate_cycle(cycle, campaign.plant.model, calibration=cal, seed=0)
    if len(DRIVEN) > 16:  # a run keeps the start and its latest rounds, not every trace
        DRIVEN.pop(next(iter(DRIVEN)))
    DRIVEN[(cycle, id(cal))] = (cal, res)
    return res


def driven_or_drive(cycle: str, model: str, *, calibration: Any = None, seed: int = 0) -> Any:
    """A ``simulate`` for :func:`calibrate.validation.validate` reusing :data:`DRIVEN`."""
    from plant.simulation import simulate_cycle

    hit = DRIVEN.get((cycle, id(calibration)))
    if hit is not None and hit[0] is calibration and seed == 0:
        return hit[1]
    return simulate_cycle(cycle, model, calibration=calibration, seed=seed)


def _summary(res: Any) -> dict[str, float]:
    return {k: float(v) for k, v in res.summary.items() if isinstance(v, int | float)}


def fired_share(
    trace: pd.DataFrame, *, min_torque_nm: float = 0.0, min_speed_rpm: float = 0.0
) -> dict[str, float]:
    """``fired_s`` (time at or above the thresholds) and ``duration_s`` of a cycle trace."""
    t = trace["time_s"].to_numpy(float)
    dt = np.append(np.diff(t), np.diff(t)[-1] if t.size > 1 else 0.0)
    keep = (trace["torque_nm"].to_numpy(float) >= min_torque_nm) & (
        trace["speed_rpm"].to_numpy(float) >= min_speed_rpm
    )
    return {"fired_s": float(dt[keep].sum()), "duration_s": float(dt.sum())}


def start_figures(campaign: Any, cache: Path | None = None) -> dict[str, dict[str, Any]]:
    """Per validate cycle: the start calibration's figures and its fired time.

    Cached in ``cache`` (JSON, keyed by plant model and start calibration) because driving a
    cycle takes seconds and a resumed run needs the same reference.
    """
    key = f"{campaign.plant.model}|{campaign.plant.cal}"
    cached: dict[str, Any] = {}
    if cache is not None and cache.is_file():
        try:
            doc = json.loads(cache.read_text(encoding="utf-8"))
            cached = doc.get("cycles", {}) if doc.get("key") == key else {}
        except (OSError, ValueError):
            cached = {}
    oc = campaign.operating_cycle
    thresholds = {
        "min_torque_nm": oc.min_torque_nm if oc else 0.0,
        "min_speed_rpm": oc.min_speed_rpm if oc else 0.0,
    }
    out: dict[str, dict[str, Any]] = {}
    for cyc in cycles_of(campaign):
        if cyc in cached:
            out[cyc] = cached[cyc]
            continue
        log.info("driving %s with the start calibration", cyc)
        res = drive(cyc, campaign)
        out[cyc] = {**_summary(res), **fired_share(res.trace, **thresholds)}
        out[cyc]["_occupancy"] = occupancy_source(res.trace, **thresholds)
    if cache is not None:
        from plant.fileio import atomic_write_text

        atomic_write_text(cache, json.dumps({"key": key, "cycles": out}, indent=1))
    return out


def occupancy_source(
    trace: pd.DataFrame, *, min_torque_nm: float = 0.0, min_speed_rpm: float = 0.0
) -> list[list[float]]:
    """Fired ``[speed, torque, dt]`` samples of a trace, rounded (for the map visit mask)."""
    t = trace["time_s"].to_numpy(float)
    dt = np.append(np.diff(t), np.diff(t)[-1])
    s = trace["speed_rpm"].to_numpy(float)
    q = trace["torque_nm"].to_numpy(float)
    keep = (q >= min_torque_nm) & (s >= min_speed_rpm)
    return [
        [round(a, 1), round(b, 2), round(c, 3)]
        for a, b, c in zip(s[keep], q[keep], dt[keep], strict=True)
    ]


def cycles_of(campaign: Any) -> list[str]:
    """The validate cycles, the tuning cycle (``[operating_cycle]``) first."""
    cyc = campaign.validate_.cycle_list()
    main = campaign.operating_cycle.cycle if campaign.operating_cycle else cyc[0]
    return [main, *[c for c in cyc if c != main]]


# ------------------------------------------------------------------------ targets, budgets
def budget_from_target(target: float, start_figure: float, start_weighted: float) -> float:
    """The weighted steady-state budget for a cycle figure target (see the module notes).

    ``target`` and ``start_figure`` in the figure's unit (mg/km ...), ``start_weighted`` the
    start calibration's weighted rate (g/h ...); returns the budget in the rate's unit.
    """
    if not (start_figure > 0 and math.isfinite(start_figure)):
        raise ConfigError(f"cannot scale a target against a start figure of {start_figure!r}")
    return float(target) / float(start_figure) * float(start_weighted)


def figure_from_weighted(
    weighted: float, *, fired_s: float, distance_km: float, ratio: float = 1.0, scale: float = 1e3
) -> float:
    """Cycle figure from a weighted rate: ``ratio * weighted * fired_h / distance * scale``.

    For NOx: ``weighted`` g/h, ``scale`` 1000 mg/g gives mg/km.
    """
    if not distance_km > 0:
        raise ConfigError(f"cycle distance must be positive, got {distance_km!r}")
    return float(ratio * weighted * fired_s / 3600.0 / distance_km * scale)


@dataclass
class TargetCheck:
    """One target on one cycle, measured."""

    cycle: str
    figure: str
    start: float
    measured: float
    low: float | None
    high: float | None

    @property
    def met(self) -> bool:
        """The measured figure meets the target."""
        ok = math.isfinite(self.measured)
        if self.high is not None:
            ok = ok and self.measured <= self.high
        if self.low is not None:
            ok = ok and self.measured >= self.low
        return ok

    @property
    def ratio(self) -> float:
        """limit / measured (> 1: slack, < 1: missed) for a ``max`` target."""
        lim = self.high if self.high is not None else self.low
        if lim is None or not self.measured > 0:
            return 1.0
        r = lim / self.measured
        return r if self.high is not None else 1.0 / r

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "cycle": self.cycle,
            "figure": self.figure,
            "start": self.start,
            "measured": self.measured,
            "min": self.low,
            "max": self.high,
            "met": self.met,
            "vs_start": self.measured / self.start if self.start else None,
        }


def check_targets(
    campaign: Any, measured: Mapping[str, Mapping[str, float]], start: Mapping[str, Any]
) -> list[TargetCheck]:
    """Every target of every validate cycle against the measured cycle figures."""
    out = []
    for cyc in cycles_of(campaign):
        for fig, bound in campaign.targets.for_cycle(cyc).items():
            lo, hi = bound.resolve(float(start[cyc][fig]))
            out.append(
                TargetCheck(cyc, fig, float(start[cyc][fig]), float(measured[cyc][fig]), lo, hi)
            )
    return out


def represented_share(start_cycle: Mapping[str, Any], figure: str, weighted: float) -> float:
    """Share of a cycle figure that the operating points' quasi-static estimate accounts for.

    ``weighted`` is the start calibration's weighted rate at the points (g/h, or kg/h of fuel
    for ``fuel_l_100km``); the estimate is :func:`figure_from_weighted` over the fired time and
    distance of the start's drive. Capped to 0.2 .. 1 (an estimate above the driven figure:
    all of it is represented).
    """
    from plant.simulation import FUEL_DENSITY_KG_L

    scale = 100.0 / FUEL_DENSITY_KG_L if figure == "fuel_l_100km" else 1e3
    try:
        quasi = figure_from_weighted(
            weighted,
            fired_s=float(start_cycle["fired_s"]),
            distance_km=float(start_cycle["distance_km"]),
            scale=scale,
        )
        fig = float(start_cycle[figure])
    except (KeyError, ConfigError):
        return 1.0
    if not fig > 0:
        return 1.0
    return float(min(1.0, max(quasi / fig, 0.2)))


def initial_budgets(
    campaign: Any, start: Mapping[str, Any], start_weighted: Mapping[str, float]
) -> dict[str, float]:
    """Weighted budgets for the tuning cycle's ``max`` targets (objective's left to the gate).

    The part of the cycle figure the points do not represent (transients, cells between the
    points: ``1 - represented_share``) is assumed not to move, so a cut ``1 - k`` of the figure
    asks the points for ``(1 - k) / share`` (at most 70 %).
    """
    main = cycles_of(campaign)[0]
    budgets: dict[str, float] = {}
    for fig, bound in campaign.targets.for_cycle(main).items():
        resp = TARGET_RESPONSES[fig]
        if resp == campaign.optimisation.objective or bound.max is None:
            continue
        f0 = float(start[main][fig])
        _, hi = bound.resolve(f0)
        k = hi / f0
        if k < 1:
            share = represented_share(start[main], fig, start_weighted[resp])
            k = max(0.3, 1.0 - (1.0 - k) / share)
        b = budget_from_target(k * f0, f0, start_weighted[resp])
        budgets[resp] = min(b, budgets.get(resp, math.inf))
    return budgets


# ---------------------------------------------------------------------- start centre points
def start_rates(
    data: pd.DataFrame, campaign: Any, ops: pd.DataFrame, responses: Sequence[str], fitted: Any
) -> pd.DataFrame:
    """Per operating point: the start calibration's responses (measured centre, else model)."""
    start = startcal.start_settings(campaign, ops).set_index("op_id")
    factors = list(campaign.factors)
    rows = []
    done = data[data["status"] == "done"] if "status" in data.columns else data
    for op in ops.itertuples(index=False):
        x = start.loc[op.op_id, factors].to_numpy(float)
        mine = done[done["op_id"] == op.op_id]
        span = np.array([campaign.factors[f].high - campaign.factors[f].low for f in factors])
        near = np.all(np.abs(mine[factors].to_numpy(float) - x) <= 1e-6 * span, axis=1)
        row: dict[str, Any] = {"op_id": op.op_id, "source": "measured"}
        if near.any():
            for r in responses:
                row[r] = float(mine.loc[near, r].mean())
        else:
            row["source"] = "model"
            frame = pd.DataFrame(
                [
                    {
                        "op_id": op.op_id,
                        "speed_rpm": op.speed_rpm,
                        "torque_nm": op.torque_nm,
                        **dict(zip(factors, x, strict=True)),
                    }
                ]
            )
            pred = fitted.predict(frame, list(responses))
            for r in responses:
                row[r] = float(pred[r].iloc[0])
        rows.append(row)
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------------- the maps
def _occupancy(samples: Sequence[Sequence[float]], x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Dwell seconds on each map node (bilinear share of every fired sample)."""
    from calibrate.maps import interpolation_matrix

    if not samples:
        return np.zeros((y.size, x.size))
    a = np.asarray(samples, dtype=float)
    s = np.clip(a[:, 0], x[0], x[-1])
    q = np.clip(a[:, 1], y[0], y[-1])
    B = interpolation_matrix(x, y, s, q)
    return (B.T @ a[:, 2]).reshape(y.size, x.size)


def fill_cycle_maps(
    campaign: Any,
    settings: pd.DataFrame,
    occupancy: Sequence[Sequence[float]] = (),
    *,
    min_dwell_s: float = 1.0,
) -> list[Any]:
    """The start maps plus a smooth correction towards ``settings`` (see the module notes).

    ``settings``: one row per operating point (``speed_rpm, torque_nm, weight`` and the
    factors). Breakpoints: ``[maps]`` ones when given, else the start map's own.
    """
    from calibrate.maps import MapFill, fill_map

    m = campaign.maps
    labels = {**startcal.FACTOR_LABELS, **m.labels}
    smaps = startcal.start_maps(campaign, [f for f in campaign.factors if f in labels])
    w = settings["weight"].to_numpy(float)
    w = w / w.mean() if w.sum() > 0 else np.ones(len(settings))
    fills = []
    for f, sm in smaps.items():
        x0, y0, _ = startcal.map_grid(sm)
        x = np.asarray(m.speed_rpm, float) if m.speed_rpm else x0
        y = np.asarray(m.torque_nm, float) if m.torque_nm else y0
        prior = np.array([[sm(xv, yv) for xv in x] for yv in y], dtype=float)
        spec = campaign.factors[f]
        fm = fill_map(
            settings["speed_rpm"],
            settings["torque_nm"],
            settings[f],
            x,
            y,
            bounds=(spec.low, spec.high),
            smoothing=m.smoothing,
            weights=w,
            factor=f,
            label=labels[f],
            prior=prior,
            prior_weight=m.prior_weight,
        )
        values = fm.values.copy()
        half = campaign.design.trust_region.get(f)
        if half is not None:
            values = np.clip(values, prior - half, prior + half)
        if occupancy:
            unvisited = _occupancy(occupancy, x, y) < min_dwell_s
            values[unvisited] = prior[unvisited]
        fills.append(MapFill(f, labels[f], x, y, values, fm.unclamped, fm.clamped, fm.residuals))
    return fills


# ---------------------------------------------------------------------------- the loop
@dataclass
class GateRound:
    """One acceptance round: budgets used, model prediction, cycle figures, verdict."""

    round: int
    budgets: dict[str, float]
    predicted: dict[str, float]
    figures: dict[str, dict[str, float]]
    checks: list[TargetCheck]
    validation: list[dict[str, Any]] = field(default_factory=list)
    #: the optimum settings per operating point this round's maps were filled from
    settings: list[dict[str, Any]] = field(default_factory=list)

    @property
    def accepted(self) -> bool:
        """Every target met."""
        return all(c.met for c in self.checks)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "round": self.round,
            "budgets": self.budgets,
            "predicted": self.predicted,
            "figures": self.figures,
            "checks": [c.as_dict() for c in self.checks],
            "accepted": self.accepted,
            "validation": self.validation,
            "settings": self.settings,
        }


@dataclass
class CycleCalibration:
    """Result of :func:`calibrate_cycle`."""

    accepted: bool
    optimum: Any
    maps: list[Any]
    calibration: Any
    data: pd.DataFrame
    start: dict[str, dict[str, Any]]
    start_rates: pd.DataFrame
    rounds: list[GateRound]
    #: the start calibration's weighted steady-state rates (the budgets' reference)
    start_weighted: dict[str, float] = field(default_factory=dict)

    @property
    def best(self) -> GateRound:
        """The round whose maps were kept."""
        return self.rounds[self._best]

    _best: int = -1

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (per cycle: start and new figures)."""
        best = self.best
        per_cycle = {}
        for cyc, figs in best.figures.items():
            per_cycle[cyc] = {
                k: {"start": self.start[cyc].get(k), "new": figs.get(k)} for k in FIGURES
            }
        return {
            "accepted": self.accepted,
            "gate_rounds": len(self.rounds),
            "kept_round": best.round,
            "cycles": per_cycle,
            "checks": [c.as_dict() for c in best.checks],
            "rounds": [r.as_dict() for r in self.rounds],
            "start_rates": self.start_rates.to_dict("records"),
            "start_weighted": self.start_weighted,
        }


def _history(history: Sequence[Any], gate: int, say: Callable[[str], None]) -> list[dict]:
    """The validation rounds of one gate round, JSON-ready, each also said."""
    val = []
    for h in history:
        v = {
            "gate_round": gate,
            "round": h.round,
            "points_used": h.points_used,
            "predicted": h.predicted,
            "measured": h.measured,
            "violations": h.violations,
        }
        val.append(v)
        said = ", ".join(f"{k} {x:.4g}" for k, x in h.predicted.items())
        if h.measured:
            said += "; measured " + ", ".join(f"{k} {x:.4g}" for k, x in h.measured.items())
        say(f"  validation round {h.round}: predicted {said}")
    return val


def _with_budgets(campaign: Any, budgets: Mapping[str, float]) -> Any:
    opt = campaign.optimisation.model_copy(update={"budget": dict(budgets)})
    return campaign.model_copy(update={"optimisation": opt})


def _rescale(
    budgets: Mapping[str, float],
    checks: Sequence[TargetCheck],
    history: Sequence[GateRound] = (),
) -> dict[str, float]:
    """The next round's budgets from the cycle figures measured with this round's.

    Per budget, on its most constraining target: a secant step when two rounds with different
    budgets are known (a cycle figure responds to the weighted budget only partly: transients
    and cells between the operating points do not follow), else the budget times
    ``limit / measured``. Steps are bounded (x0.7 .. x1.25) and aim 0.5 % inside the target.
    """
    out = dict(budgets)
    for resp in budgets:
        figs = [c for c in checks if TARGET_RESPONSES[c.figure] == resp and c.high is not None]
        if not figs:
            continue
        worst = min(figs, key=lambda c: c.ratio)
        b = budgets[resp]
        new = b * worst.ratio
        prev = _previous(history, resp, worst)
        if prev is not None:
            b0, f0 = prev
            slope = (worst.measured - f0) / (b - b0) if b != b0 else 0.0
            if slope > 0:
                new = b + (0.995 * worst.high - worst.measured) / slope
        new = min(max(new, 0.7 * b), 1.25 * b)
        out[resp] = new * 0.995 if new < b else new
    return out


def _previous(
    history: Sequence[GateRound], resp: str, now: TargetCheck
) -> tuple[float, float] | None:
    """``(budget, figure)`` of the latest earlier round with another budget for ``resp``."""
    for rec in reversed(history[:-1]):
        b = rec.budgets.get(resp)
        for c in rec.checks:
            if c.cycle == now.cycle and c.figure == now.figure and b is not None:
                return b, c.measured
    return None


def _calibration(fills: Sequence[Any], campaign: Any) -> Any:
    from calibrate.maps import to_calibration

    return to_calibration(
        fills,
        provenance={
            "tool": "hil-calibrate run (cycle calibration)",
            "campaign": campaign.campaign.name,
            "campaign_hash": campaign.source_hash,
        },
    )


def calibrate_cycle(
    campaign: Any,
    data: pd.DataFrame,
    ops: pd.DataFrame,
    *,
    measure: Callable[[pd.DataFrame], pd.DataFrame] | None,
    cache_dir: Path | None = None,
    progress: Callable[[str], None] | None = None,
    fit: Callable[[pd.DataFrame], Any] | None = None,
) -> CycleCalibration:
    """Optimise for the campaign's ``[targets]`` and prove it on the validate cycles.

    Parameters
    ----------
    campaign : Campaign
        With ``[targets]``.
    data : DataFrame
        Bench measurements (the store's).
    ops : DataFrame
        The store's operating points (``op_id, speed_rpm, torque_nm, weight``).
    measure : callable or None
        Bench measurement of settings for the validation rounds (None: no rounds).
    cache_dir : Path, optional
        Where the start figures are cached.
    progress : callable, optional
        Called with one line per step.
    fit : callable, optional
        ``fit(frame) -> FittedSet`` (default: the campaign's model settings).
    """
    from calibrate.optimise.campaign import default_fit

    say = progress or (lambda _m: None)
    if not campaign.targets:
        raise ConfigError("calibrate_cycle needs [targets] in the campaign", key="targets")
    opt_s = campaign.optimisation
    cache = cache_dir / "start_cycles.json" if cache_dir is not None else None
    say("driving the validate cycles with the start calibration")
    start = start_figures(campaign, cache)
    for cyc in start:
        say(
            f"  start {cyc}: "
            + ", ".join(f"{k} {start[cyc][k]:.4g}" for k in FIGURES if k in start[cyc])
        )
    rounds_v = opt_s.validate_rounds if measure is not None else 0
    fit_fn = fit or default_fit(campaign, ops)
    say(f"fitting, optimising and validating on the bench ({rounds_v} round(s))")
    gate = _Gate(campaign, ops, measure, fit_fn, say, start, data, rounds_v)
    occupancy = start[cycles_of(campaign)[0]].get("_occupancy", [])
    for g in range(opt_s.gate_rounds):
        if g == 0:
            gate.start_budgets(_target_responses(campaign))
        found = gate.optimise(g)
        if found is None:
            break
        rec = gate.judge(g, *found, occupancy)
        if rec.accepted:
            break
        gate.budgets = _rescale(gate.budgets, rec.checks, gate.rounds)
    return gate.result()


def _target_responses(campaign: Any) -> list[str]:
    """The responses of every cycle's targets and the objective, sorted."""
    return sorted(
        {TARGET_RESPONSES[k] for c in cycles_of(campaign) for k in campaign.targets.for_cycle(c)}
        | {campaign.optimisation.objective}
    )


@dataclass
class _Gate:
    """The acceptance gate of :func:`calibrate_cycle`: what it carries from round to round."""

    campaign: Any
    ops: pd.DataFrame
    measure: Callable[[pd.DataFrame], pd.DataFrame] | None
    fit: Callable[[pd.DataFrame], Any]
    say: Callable[[str], None]
    #: the start calibration's figures per cycle (:func:`start_figures`)
    start: dict[str, dict[str, Any]]
    #: the measurements, grown by every validation round
    data: pd.DataFrame
    #: validation rounds of the first gate round (later ones measure at most one)
    rounds_v: int
    budgets: dict[str, float] = field(default_factory=dict)
    fitted: Any = None
    rates: pd.DataFrame | None = None
    start_weighted: dict[str, float] = field(default_factory=dict)
    rounds: list[GateRound] = field(default_factory=list)
    #: the best candidate so far: its round, score and ``(optimum, fills, calibration)``
    best_i: int = -1
    best_score: float = -math.inf
    best: tuple[Any, list[Any], Any] | None = None

    def start_budgets(self, responses: Sequence[str]) -> None:
        """Fit the models, rate the start calibration at the points, set the first budgets."""
        self.fitted = self.fit(self.data)
        rates = start_rates(self.data, self.campaign, self.ops, responses, self.fitted)
        w = self.ops.set_index("op_id")["weight"]
        self.rates = rates
        self.start_weighted = {
            r: float((rates.set_index("op_id")[r] * w).sum() / w.sum()) for r in responses
        }
        self.budgets = initial_budgets(self.campaign, self.start, self.start_weighted)
        self.say("  budgets: " + ", ".join(f"{k} <= {v:.4g}" for k, v in self.budgets.items()))

    def optimise(self, g: int) -> tuple[Any, list[Any]] | None:
        """Gate round ``g``'s optimum, measured on the bench: ``(optimum, validation rounds)``.

        A budget beyond reach is relaxed to the least reachable (+2 %) and tried once more;
        when that fails too the first round raises, a later one returns ``None`` (the gate
        stops with the candidates it has).
        """
        try:
            # every round's optimum is measured before its maps are driven: after the budgets
            # are re-scaled the optimum moves, and the models alone were 20 % optimistic there
            return self._optimise(self.rounds_v if g == 0 else min(self.rounds_v, 1))
        except OptimisationError as exc:
            if not exc.least:
                raise
            # a budget beyond reach: take the best the models say is reachable (the gate will
            # then reject it, with its figures, unless the cycle turns out better)
            self.say(f"  {exc}; trying the least reachable instead")
            self.budgets = {**self.budgets, **{k: v * 1.02 for k, v in exc.least.items()}}
            try:
                return self._optimise(min(self.rounds_v, 1))
            except OptimisationError as exc2:
                if g == 0:
                    raise
                self.say(f"  gate round {g}: no optimum ({exc2})")
                return None

    def _optimise(self, rounds: int) -> tuple[Any, list[Any]]:
        """Optimise with the current budgets and ``rounds`` validation rounds (data grows)."""
        from calibrate.optimise.campaign import optimise_with_validation

        opt, self.data, history = optimise_with_validation(
            self.data,
            _with_budgets(self.campaign, self.budgets),
            self.measure,
            rounds=rounds,
            maps=False,
            operating_points=self.ops,
            fit=self.fit,
            fitted=self.fitted,
        )
        return opt, history

    def judge(
        self, g: int, opt: Any, history: Sequence[Any], occupancy: Sequence[Sequence[float]]
    ) -> GateRound:
        """Fill and drive round ``g``'s maps, check every target, keep the best candidate."""
        campaign = self.campaign
        self.fitted = opt.fitted
        val = _history(history, g, self.say)
        fills = fill_cycle_maps(campaign, opt.settings, occupancy)
        cal = _calibration(fills, campaign)
        figures: dict[str, dict[str, float]] = {}
        for cyc in cycles_of(campaign):
            figures[cyc] = _summary(drive(cyc, campaign, cal))
        checks = check_targets(campaign, figures, self.start)
        rec = GateRound(
            g,
            dict(self.budgets),
            dict(opt.cycle.totals),
            figures,
            checks,
            val,
            opt.settings.to_dict("records"),
        )
        self.rounds.append(rec)
        self.say(
            f"gate round {g}: "
            + "; ".join(
                f"{c.cycle} {c.figure} {c.measured:.4g} ({c.measured / c.start:.3f} x start, "
                f"{'ok' if c.met else 'MISSED'})"
                for c in checks
            )
        )
        score = -sum(max(0.0, 1.0 - c.ratio) for c in checks)
        if rec.accepted or score > self.best_score:
            self.best_i, self.best_score, self.best = g, score, (opt, fills, cal)
        return rec

    def result(self) -> CycleCalibration:
        """The kept candidate (the accepted one, else the least missing)."""
        if self.best is None:
            raise OptimisationError("no candidate calibration: the optimisation failed", binding=[])
        opt, fills, cal = self.best
        start = {
            k: {kk: vv for kk, vv in v.items() if kk != "_occupancy"} for k, v in self.start.items()
        }
        res = CycleCalibration(
            accepted=self.rounds[self.best_i].accepted,
            optimum=opt,
            maps=fills,
            calibration=cal,
            data=self.data,
            start=start,
            start_rates=self.rates if self.rates is not None else pd.DataFrame(),
            rounds=self.rounds,
            start_weighted=self.start_weighted,
        )
        res._best = self.best_i
        return res


def plan_hash(settings: pd.DataFrame) -> str:
    """Short hash of a settings table (names validation stores so a resume reuses them)."""
    return hashlib.sha256(settings.round(9).to_csv(index=False).encode()).hexdigest()[:10]


def _carried(start_cycle: Mapping[str, Any], figure: str, weighted: float, ref: float) -> float:
    """The cycle figure when the points' weighted rate goes from ``ref`` to ``weighted``: the
    represented share follows, the rest stays (the budgets' model, see the module notes)."""
    share = represented_share(start_cycle, figure, ref)
    return float(start_cycle[figure]) * (1.0 - share + share * weighted / ref)


def tradeoff(
    campaign: Any,
    res: CycleCalibration,
    *,
    trade: str = "nox_mg_km",
    factors: Sequence[float] = (0.55, 0.65, 0.75, 0.85, 1.0),
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Cycle fuel against a cycle figure over a sweep of its target, from the models.

    Every sweep point re-optimises with the ``trade`` budget at ``k`` x the start's weighted
    rate (the other budgets as accepted) and converts the weighted totals to the tuning cycle's
    figures by the start calibration's measured ratio (see the module notes).
    """
    from calibrate.optimise.campaign import optimise_campaign

    main = cycles_of(campaign)[0]
    resp = TARGET_RESPONSES[trade]
    obj = campaign.optimisation.objective
    fuel_fig = "fuel_l_100km"
    sw, st = res.start_weighted, res.start[main]
    if resp not in sw or obj not in sw or res.optimum.fitted is None:
        return {}
    pts = []
    for k in factors:
        budgets = {**res.best.budgets, resp: k * sw[resp]}
        try:
            opt = optimise_campaign(
                res.optimum.fitted, _with_budgets(campaign, budgets), pareto=False, maps=False
            )
        except OptimisationError as exc:
            if progress:
                progress(f"  trade-off at {k:g} x start {resp}: infeasible ({exc})")
            continue
        tot = opt.cycle.totals
        pts.append(
            {
                "factor": k,
                trade: _carried(st, trade, tot[resp], sw[resp]),
                fuel_fig: _carried(st, fuel_fig, tot[obj], sw[obj]),
            }
        )
    return {"cycle": main, "figure": trade, "points": pts}
