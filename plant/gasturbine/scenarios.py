"""The gas turbine's named scenario and its checkpoint figures (reference §4, E2-E4).

``load-steps`` (E2): 50 % load, 1 s ramps to 75 % at 20 s and 100 % at 40 s, back to 50 % at
60 s, 90 s. MIL is the reference set (one-tick I/O delay, the paper's SIL with the rig's
round trip); HIL serves the engine in another process and compares with the delay-free SIL
(E3). Several sampling times give the sweep of E4 (oscillation grows with T_s).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

from plant.checkpoints import Checkpoint, ScenarioResult, within
from plant.errors import ConfigError, UnknownNameError
from plant.gasturbine.controller import GtControllerSettings
from plant.gasturbine.experiments import LOAD_STEPS, compare, load_step_figures, run_loop

SCENARIOS = {"load-steps": LOAD_STEPS}
REF = "gas_turbine_003 §4"


def load_step_checks(f: dict[str, float], cs: GtControllerSettings) -> list[Checkpoint]:
    """E2's assertions (limits, settling, steady error, rates, response)."""
    r = f"{REF} E2"
    acc, dec = 100 * cs.ndot_acc, 100 * cs.ndot_dec
    out = [
        within("N_PT min after +25 %", f["npt_min_step1"], 0.95, 1.07, "-", r),
        within("N_PT min after +25 % (2)", f["npt_min_step2"], 0.95, 1.07, "-", r),
        within("N_PT max after -50 %", f["npt_max_drop"], 0.95, 1.07, "-", r),
        within("N_GG max", f["ngg_max"], 0.0, cs.n_gg_max, "-", r),
        within("steady N_PT error", f["steady_error_pct"], 0.0, 0.1, "%", r),
        within("ndot_GG min", f["ndot_gg_min_pct_s"], dec - 1.0, math.inf, "%/s", r),
        within("ndot_GG max", f["ndot_gg_max_pct_s"], -math.inf, acc + 1.0, "%/s", r),
        within("N_GG +0.1 % after step 1", f["ngg_response_1_s"], 0.0, 0.6, "s", r),
        within("N_GG +0.1 % after step 2", f["ngg_response_2_s"], 0.0, 0.6, "s", r),
    ]
    out += [
        within(f"settling after step {i}", f[f"settling_{i}_s"], 0, 8.0, "s", r) for i in (1, 2, 3)
    ]
    return out


def sil_hil_checks(d: dict[str, float]) -> list[Checkpoint]:
    """E3's SIL-vs-HIL tolerances."""
    r = f"{REF} E3"
    return [
        within("SIL-HIL N_GG rms", d["ngg_pct_rms"], 0.0, 0.3, "%", r),
        within("SIL-HIL N_PT rms", d["npt_pct_rms"], 0.0, 0.3, "%", r),
        within("SIL-HIL N_GG max", d["ngg_pct_max"], 0.0, 1.0, "%", r),
        within("SIL-HIL N_PT max", d["npt_pct_max"], 0.0, 1.0, "%", r),
        within("SIL-HIL fuel rms", d["fuel_pct_rms"], 0.0, 1.0, "%", r + " (of design fuel)"),
        within("SIL-HIL fuel max", d["fuel_pct_max"], 0.0, 5.0, "%", r + " (of design fuel)"),
    ]


def run_scenario(
    name: str,
    *,
    sampling_ms: int = 53,
    hil: bool = False,
    settings: GtControllerSettings | None = None,
) -> ScenarioResult:
    """Run the named scenario at one sampling time, MIL (reference set) or HIL."""
    if name not in SCENARIOS:
        raise UnknownNameError("gt-2shaft scenario", name, tuple(SCENARIOS))
    prof = SCENARIOS[name]
    cs = (settings or GtControllerSettings()).with_(period_s=sampling_ms / 1000.0)
    stats: dict = {}
    if hil:
        from plant.gasturbine.hil import run_hil_loop

        trace, stats = run_hil_loop(prof, settings=cs)
    else:
        trace = run_loop(prof, settings=cs, delay_ticks=1)
    figures = load_step_figures(trace, prof)
    checks = load_step_checks(figures, cs)
    if hil:
        sil = run_loop(prof, settings=cs, delay_ticks=0)
        diff = compare(sil, trace)
        figures.update({f"sil_vs_hil_{k}": v for k, v in diff.items()})
        checks += sil_hil_checks(diff)
    return ScenarioResult(name, "hil" if hil else "mil", trace, figures, checks, stats)


def sweep_checks(results: Sequence[ScenarioResult], periods_ms: Sequence[int]) -> list[Checkpoint]:
    """E4: the oscillation after a step grows with the sampling time."""
    if len(results) < 2:
        return []
    r = f"{REF} E4"
    order = np.argsort(periods_ms)
    res = [results[i] for i in order]
    out = []
    for key, label in (("af_step1_pct", "+25 % step"), ("af_drop_pct", "-50 % step")):
        vals = [x.figures[key] for x in res]
        rising = all(b > a for a, b in itertools.pairwise(vals))
        out.append(within(f"A_F rises with T_s ({label})", float(rising), 1.0, 1.0, "-", r))
    a = res[0].figures["af_step1_pct"]
    b = res[-1].figures["af_step1_pct"]
    out.append(within("A_F(longest)/A_F(shortest), +25 %", b / a, 1.3, math.inf, "-", r))
    ra = res[0].figures["npt_residual_pp_pct"]
    rb = res[-1].figures["npt_residual_pp_pct"]
    out.append(within("N_PT residual longest - shortest", rb - ra, 1e-9, math.inf, "%", r))
    return out


def parse_sampling(text: str | int | Sequence[int]) -> list[int]:
    """``"53"``, ``"53,75,102"`` or ints -> list of whole milliseconds (5..500)."""
    items = text.split(",") if isinstance(text, str) else [text] if isinstance(text, int) else text
    out = []
    for it in items:
        try:
            v = int(str(it).strip())
        except ValueError:
            raise ConfigError(
                f"--sampling-ms {text}: {it!r} is not a whole number of ms", key="--sampling-ms"
            ) from None
        if not 5 <= v <= 500:
            raise ConfigError(f"--sampling-ms {v}: must be 5 .. 500 ms", key="--sampling-ms")
        out.append(v)
    return out
