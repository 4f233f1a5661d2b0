"""Text output of the calibrate commands (the tables a user reads when ``--json`` is not given).

Each function renders the ``as_dict()`` of a pipeline outcome (or the outcome itself) as the
lines the command prints; the commands only choose between this and the JSON object.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from calibrate.exporting import ExportResult
    from calibrate.pipeline import PlanOutcome
    from plans.plan import Plan

_PLAN_COLS = [
    ("n_points", "n", "{:d}"),
    ("points_per_parameter", "n/p", "{:.2f}"),
    ("d_efficiency", "D-eff", "{:.4f}"),
    ("condition_number", "cond", "{:.2f}"),
    ("min_distance", "min dist", "{:.4f}"),
    ("cl2_discrepancy", "CL2", "{:.5f}"),
    ("replicates", "reps", "{:d}"),
]


def _fmt(v: Any, spec: str = "{:.4g}") -> str:
    if v is None:
        return "-"
    try:
        return spec.format(v)
    except (ValueError, TypeError):
        return str(v)


def _columns(head: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    out = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    out += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return out


def plan_table(plan: Plan) -> str:
    """Quality metrics per operating point of a plan, and the worst case."""
    q = plan.meta.get("quality", {})
    ops = plan.operating_points.set_index("op_id")
    head = ["op", "speed_rpm", "torque_nm", "weight"] + [c[1] for c in _PLAN_COLS]
    rows = []
    for g in q.get("per_op", []):
        o = g["op_id"]
        rows.append(
            [
                str(o),
                f"{ops.loc[o, 'speed_rpm']:.0f}",
                f"{ops.loc[o, 'torque_nm']:.1f}",
                f"{ops.loc[o, 'weight']:.3f}",
            ]
            + [_fmt(g.get(k), s) for k, _, s in _PLAN_COLS]
        )
    s = q.get("summary", {})
    label = "worst" if rows else "all"  # n is the total, the other columns the worst case
    rows.append([label, "", "", ""] + [_fmt(s.get(k), s_) for k, _, s_ in _PLAN_COLS])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True))]
    for i, r in enumerate(rows):
        if i == len(rows) - 1 and len(rows) > 1:
            lines.append("  ".join("-" * w for w in widths))
        lines.append("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)))
    return "\n".join(lines)


def plan_text(outcome: PlanOutcome) -> str:
    """``calibrate plan``: headline, quality table, notes, files written."""
    d, plan = outcome.as_dict(), outcome.plan
    stages = d["stages"]
    text = [
        f"plan {d['campaign']!r}: {d['design']} ({d['scope']}), "
        f"{d['n_points']} points over {d['n_operating_points']} operating points, "
        f"model order {d['model_order']} ({d['quality'].get('n_parameters')} "
        f"parameters), seed {d['seed']}"
        + (f", stages {stages[0]}..{stages[-1]}" if len(stages) > 1 else ""),
        plan_table(plan),
    ]
    if d["notes"].get("replaced_infeasible"):
        text.append(
            f"{d['notes']['replaced_infeasible']} design points outside the constraints "
            "were replaced by feasible ones"
        )
    if d["files"]:
        text.append(f"wrote {d['files'][0]} and {d['files'][1]}")
    if d["plot"]:
        text.append(f"wrote {d['plot']}")
    return "\n".join(text)


def bench_text(summary: dict[str, Any]) -> str:
    """``calibrate bench run``: counts by status, and the rate of this run."""
    c = summary["counts"]
    lines = [
        f"store {summary['store']}: {c['done']} done, {c['infeasible']} infeasible, "
        f"{c['unstable']} unstable, {c['failed']} failed, {c['pending']} pending "
        f"(of {c['total']})"
    ]
    if summary.get("ran"):
        lines.append(
            f"ran {summary['ran']} points in {summary['wall_s']:.1f} s wall "
            f"({summary['points_per_min']:.1f} points/min, "
            f"{summary['sim_s']:.0f} s sim time, {summary['reconnects']} reconnects)"
        )
    return "\n".join(lines)


def status_text(payload: dict[str, Any]) -> str:
    """``calibrate bench status``."""
    counts, events = payload["counts"], payload["last_events"]
    lines = [
        f"campaign {payload['campaign']} (sha256 {str(payload['hash'])[:12]}), "
        f"store {payload['store']}"
    ]
    lines += [
        f"  {k:<10} {counts[k]}"
        for k in ("done", "infeasible", "unstable", "failed", "running", "pending", "total")
    ]
    if events:
        lines.append("last limit events:")
        lines += [
            f"  point {e['point_id']} t={e['time_s']:.2f} s {e['signal']} {e['level']} "
            f"{e['side']} {e['kind']} value {_fmt(e['value'])} (level {_fmt(e['threshold'])})"
            for e in events
        ]
    return "\n".join(lines)


def quality_text(rows: list[dict[str, Any]]) -> str:
    """``calibrate fit``: the model quality table."""
    head = ["response", "model", "scope", "transform", "n"]
    head += ["RMSE", "R2", "LOO RMSE", "CV RMSE", "outliers"]
    body = [
        [
            r["response"],
            r["model"],
            r["scope"],
            r["transform"],
            str(r["n"]),
            _fmt(r["rmse"]),
            _fmt(r["r2"], "{:.4f}"),
            _fmt(r["loo_rmse"]),
            _fmt(r["cv_rmse"]),
            ",".join(str(o) for o in r["outliers"][:8]) + ("..." if len(r["outliers"]) > 8 else "")
            or "-",
        ]
        for r in rows
    ]
    return "\n".join(_columns(head, body))


def optimise_text(doc: dict[str, Any]) -> str:
    """``calibrate optimise``: settings per operating point, totals, budgets."""
    factors = list(doc["points"][0]["settings"]) if doc["points"] else []
    lines = [
        f"campaign {doc['campaign']}: {doc['objective']} minimised over "
        f"{len(doc['points'])} operating points ({doc['method']})"
    ]
    head = ["op", "speed", "torque", "weight", *factors, doc["objective"]]
    lines.append("  ".join(f"{h:>10}" for h in head))
    for p in doc["points"]:
        vals = [
            str(p["op_id"]),
            f"{p['speed_rpm']:.0f}",
            f"{p['torque_nm']:.1f}",
            f"{p['weight']:.3f}",
            *[f"{p['settings'][f]:.3f}" for f in factors],
            f"{p['predicted'][doc['objective']]['mean']:.4g}",
        ]
        lines.append("  ".join(f"{v:>10}" for v in vals))
    lines.append("weighted totals: " + ", ".join(f"{k} {v:.4g}" for k, v in doc["totals"].items()))
    for k, b in doc["budget"].items():
        lines.append(f"budget {k}: {b['used']:.4g} of {b['limit']:.4g}")
    if doc["clamped"]:
        lines.append(f"{len(doc['clamped'])} map cell(s) clamped to factor bounds")
    lines.append(f"written to {doc['output']}")
    return "\n".join(lines)


def export_text(res: ExportResult) -> str:
    """``calibrate export``: what was written."""
    desc = ", ".join(f"{n} {k}{'s' if n != 1 else ''}" for k, n in res.kinds.items())
    return f"wrote {res.path} ({res.format}, {res.labels} labels: {desc or 'none'})"


def _cycle_lines(c: dict[str, Any]) -> list[str]:
    verdict = "ACCEPTED" if c["accepted"] else "REJECTED (exit 3): no calibration exported"
    lines = [f"cycle calibration {verdict} after {c['gate_rounds']} gate round(s)"]
    lines.append(f"  {'cycle':<10} {'figure':<14} {'start':>10} {'new':>10} {'ratio':>7}  target")
    for ch in c["checks"]:
        lim = ch["max"] if ch["max"] is not None else ch["min"]
        op = "<=" if ch["max"] is not None else ">="
        ratio = ch["vs_start"] if ch["vs_start"] is not None else float("nan")
        name = ch["cycle"].rsplit("/", 1)[-1].removesuffix(".csv")
        lines.append(
            f"  {name:<10} {ch['figure']:<14} {ch['start']:>10.4g} {ch['measured']:>10.4g} "
            f"{ratio:>7.3f}  {op} {lim:.4g} {'ok' if ch['met'] else 'MISSED'}"
        )
    return lines


def run_text(s: dict[str, Any]) -> str:
    """``calibrate run`` / ``demo``: points, models, drive cycle, wall times, files."""
    lines = [f"campaign {s['campaign']} -> {s['output']}"]
    c = s["bench"]["counts"]
    lines.append(
        f"points: {c.get('done', 0)} measured, {c.get('infeasible', 0)} infeasible, "
        f"{c.get('unstable', 0)} unstable, {c.get('failed', 0)} failed, "
        f"{c.get('pending', 0)} pending (of {c.get('total', 0)})"
    )
    if not s.get("complete"):
        lines.append("not complete: re-run the same command to measure the remaining points")
        return "\n".join(lines)
    if "cycle" in s:
        lines += _cycle_lines(s["cycle"])
    if s.get("models"):
        lines.append("models:")
        lines.append(f"  {'response':<12} {'model':<6} {'n':>4} {'R2':>8} {'LOO RMSE':>10}")
    for m in s.get("models", []):
        r2 = "-" if m["r2"] is None else f"{m['r2']:.4f}"
        loo = "-" if m["loo_rmse"] is None else f"{m['loo_rmse']:.4g}"
        lines.append(f"  {m['response']:<12} {m['model']:<6} {m['n']:>4} {r2:>8} {loo:>10}")
    val = s.get("validate", {})
    if val:
        keys = ("fuel_l_100km", "co2_g_km", "nox_mg_km", "soot_mg_km", "t_exh_max_c")
        names = list(val)
        lines.append("drive cycle: " + "  ".join(f"{n:>14}" for n in ["", *names]))
        for k in keys:
            vals = ["-" if val[n].get(k) is None else f"{val[n][k]:.4g}" for n in names]
            lines.append(f"             {k:>14}" + "".join(f"  {v:>14}" for v in vals))
    lines.append("stage wall times: " + ", ".join(f"{k} {v:.1f} s" for k, v in s["stages"].items()))
    lines.append("files:")
    lines += [f"  {f}" for f in s["files"]]
    return "\n".join(lines)
