"""The catalogue of design types and their options (data only: cheap to import, used by the
campaign schema to validate ``[design]`` at load)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from plant.errors import ConfigError

CLASSICAL = (
    "full_factorial",
    "fractional_factorial",
    "plackett_burman",
    "box_behnken",
    "ccd",
    "ccc",
    "cci",
    "ccf",
)
SPACE_FILLING = ("lhs", "lhs_maximin", "sobol", "halton", "random")
OPTIMAL = ("d_optimal", "i_optimal")
#: Every design type accepted by :func:`make_design`.
DESIGN_TYPES = CLASSICAL + SPACE_FILLING + OPTIMAL

#: Options each design type understands (anything else is an error).
OPTIONS: dict[str, tuple[str, ...]] = {
    "full_factorial": ("levels",),
    "fractional_factorial": ("resolution", "generators"),
    "plackett_burman": (),
    "box_behnken": (),
    "ccd": ("face", "alpha"),
    "ccc": ("alpha",),
    "cci": ("alpha",),
    "ccf": ("alpha",),
    "lhs": (),
    "lhs_maximin": ("iterations",),
    "sobol": (),
    "halton": (),
    "random": (),
    "d_optimal": ("starts", "max_iter", "replicates"),
    "i_optimal": ("starts", "max_iter", "replicates"),
}


def check_options(design_type: str, options: Mapping[str, Any]) -> None:
    """Raise :class:`ConfigError` for an unknown design type or option."""
    if design_type not in DESIGN_TYPES:
        raise ConfigError(
            f"design.type: unknown design {design_type!r}; valid: {', '.join(DESIGN_TYPES)}",
            key="design.type",
        )
    bad = sorted(set(options) - set(OPTIONS[design_type]))
    if bad:
        valid = ", ".join(OPTIONS[design_type]) or "none"
        raise ConfigError(
            f"design.options: {', '.join(bad)} not understood by {design_type!r} (valid: {valid})",
            key="design.options",
        )
