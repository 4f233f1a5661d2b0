"""What the bench needs to know, in the bench's own terms (no campaign object).

The bench is driven by plain dataclasses; whoever holds a campaign file adapts it into them
(the campaign tool's ``benchspec`` module does, as its ``planning`` module does for plans):

- :class:`LimitSpec` - one level (warn / soft / hard, high / low) of one measured channel;
- :class:`BenchSettings` - everything the point executor needs (factors and their ranges,
  limits, steady-state tolerances, hold mode, timing);
- :class:`PlantSpec` - which plant and how to reach or start it;
- :class:`CampaignRecord` - what the store keeps of the campaign (name, hash, factors, the
  source text);
- :class:`BenchSpec` - the three above together (what :func:`bench.runner.run_campaign`
  takes).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from bench.control import HoldSettings
from bench.steady import DEFAULT_TOLERANCES, Tolerance

Level = Literal["warn", "soft", "hard"]
Side = Literal["high", "low"]


@dataclass(frozen=True, slots=True)
class LimitSpec:
    """One level of one channel.

    Attributes
    ----------
    signal : str
        Measured signal name.
    level : {"warn", "soft", "hard"}
        Severity.
    side : {"high", "low"}
        ``high``: trips above ``threshold``; ``low``: below.
    threshold : float
        The level.
    persistence_s : float
        How long the channel must stay beyond the level before it trips.
    hysteresis : float
        A latched level may only be reset once the channel is this far back inside.
    """

    signal: str
    level: Level
    side: Side
    threshold: float
    persistence_s: float = 0.2
    hysteresis: float = 0.0

    def beyond(self, value: float) -> bool:
        """True when ``value`` is beyond the level."""
        return value > self.threshold if self.side == "high" else value < self.threshold

    def recovered(self, value: float) -> bool:
        """True when ``value`` is back inside by the hysteresis band."""
        if self.side == "high":
            return value <= self.threshold - self.hysteresis
        return value >= self.threshold + self.hysteresis

    @property
    def key(self) -> str:
        """``signal:level_side``, e.g. ``t_exh_c:soft_high``."""
        return f"{self.signal}:{self.level}_{self.side}"


@dataclass
class BenchSettings:
    """Everything the point executor needs: factors, limits, tolerances, hold and timing.

    Attributes
    ----------
    factors : list of str
        Factor names (ECU overrides), in campaign order.
    bounds : dict
        Factor name -> (low, high).
    limits : list of LimitSpec
        The watched limit levels.
    tolerances : dict
        Steady-state tolerance per signal.
    hold : HoldSettings
        Torque / fuel hold, its tolerance, trim gain and ramp rates.
    settle_s, window_s, measure_s, timeout_s : float
        Steady-state gate timing (sim seconds).
    max_attempts : int
        Soft-limit approach attempts before a point is infeasible.
    max_retries : int
        Retries of a point after a link fault.
    approach_steps, dwell_s, recover_s : int, float, float
        Approach in this many steps, each held at least ``dwell_s``; a soft limit must
        recover within ``recover_s``.
    speed_tol_rpm, safe_speed_rpm, safe_torque_nm : float
        Operating-point tolerance and the safe operating point of a hard-limit reaction.
    control_period_s, trace_hz : float
        Set-point period and trace rate.
    """

    factors: list[str]
    bounds: dict[str, tuple[float, float]]
    limits: list[LimitSpec] = field(default_factory=list)
    tolerances: dict[str, Tolerance] = field(default_factory=lambda: dict(DEFAULT_TOLERANCES))
    hold: HoldSettings = field(default_factory=HoldSettings)
    settle_s: float = 3.0
    window_s: float = 3.0
    measure_s: float = 2.0
    timeout_s: float = 60.0
    max_attempts: int = 3
    max_retries: int = 2
    approach_steps: int = 2
    dwell_s: float = 0.5
    recover_s: float = 10.0
    speed_tol_rpm: float = 20.0
    safe_speed_rpm: float = 1000.0
    safe_torque_nm: float = 0.0
    control_period_s: float = 0.05
    trace_hz: float = 10.0

    @property
    def nominal(self) -> dict[str, float]:
        """Centre of the factor ranges (the setting an operating point is entered with)."""
        return {f: 0.5 * (lo + hi) for f, (lo, hi) in self.bounds.items()}


@dataclass(frozen=True)
class PlantSpec:
    """Which plant the bench runs on and how the embedded / in-process one is started.

    Attributes
    ----------
    model : str
        Plant model preset.
    address : str
        ``embedded`` | ``inproc[://clock]`` | ``udp://host:port`` | ``can://iface/channel``.
    clock : {"fast", "realtime", "lockstep"}
        Clock of an embedded / in-process plant (``lockstep`` makes the bench step it).
    seed : int
        Noise seed of an embedded / in-process plant.
    cal : str, optional
        ECU calibration file.
    max_speedup, stream_hz, watchdog_ms : float
        Embedded / in-process server settings.
    serve_args : tuple of str
        More ``calibrate plant serve`` arguments of an embedded plant (an FMU: ``--fmu``,
        ``--map``, ``--fmu-start``).
    calibration : {"overrides", "xcp"}
        How the factors reach the ECU: the plant link's override commands, or ``DOWNLOAD``
        to the ECU's labels over XCP with the measurement by DAQ (:mod:`bench.xcpsession`).
    xcp : str, optional
        ``HOST:PORT`` of the ECU's XCP on Ethernet (an embedded / in-process plant serves it
        on a free loopback port when not given).
    measure : tuple of str
        Signals measured through DAQ besides those the bench watches (the responses).
    xcp_factors : {"override", "map"}
        Through XCP, write the ECU's dedicated override labels or the set-point map cells
        around the operating point.
    map_labels : tuple of (factor, label)
        The map of a factor for ``xcp_factors = "map"`` (the campaign's ``[maps] labels``).
    """

    model: str = "pc-2.0"
    address: str = "embedded"
    clock: str = "fast"
    seed: int = 0
    cal: str | None = None
    max_speedup: float = 100.0
    stream_hz: float = 20.0
    watchdog_ms: float = 5000.0
    serve_args: tuple[str, ...] = ()
    calibration: str = "overrides"
    xcp: str | None = None
    measure: tuple[str, ...] = ()
    xcp_factors: str = "override"
    map_labels: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class FactorRange:
    """A factor as the store records it."""

    name: str
    low: float | None = None
    high: float | None = None
    unit: str | None = None


@dataclass(frozen=True)
class CampaignRecord:
    """What a store keeps of the campaign it was made for.

    Attributes
    ----------
    name : str
        Campaign name.
    sha256 : str
        Hash of the campaign file (a store refuses another one).
    factors : tuple of FactorRange
        The factors in campaign order.
    text : str
        The campaign file's text.
    """

    name: str
    sha256: str
    factors: tuple[FactorRange, ...]
    text: str = ""

    @property
    def factor_names(self) -> list[str]:
        """Factor names in campaign order."""
        return [f.name for f in self.factors]


@dataclass(frozen=True)
class BenchSpec:
    """A bench run's inputs: the campaign record, the executor settings and the plant.

    Attributes
    ----------
    campaign : CampaignRecord
    settings : BenchSettings
    plant : PlantSpec
    workers : int, optional
        Distribute the points over this many workers (None: one plant, in this process).
    """

    campaign: CampaignRecord
    settings: BenchSettings
    plant: PlantSpec = field(default_factory=PlantSpec)
    workers: int | None = None
