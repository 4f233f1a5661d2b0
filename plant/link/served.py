"""A plant of the family (:class:`plant.family.PlantModel`) as the server steps it.

:class:`plant.link.server.PlantServer` drives the car diesel's :class:`plant.executive.Plant`
through ``step(n)`` / ``measured()`` / ``set_inputs(**kw)`` / ``enter_safe_state()`` /
``reset(state)``. :class:`ServedPlant` gives any other plant that face: its outputs become the
stream (its own layout, announced in the HELLO reply), set-points arrive by input name (the
``overrides`` pairs of a SetPoint, :meth:`plant.link.client.PlantClient.set_values`), and the
watchdog's safe state is the plant's :meth:`~plant.family.PlantModel.safe_state`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from typing import Any

from plant.errors import ConfigError
from plant.family import PlantModel

log = logging.getLogger(__name__)


class ServedPlant:
    """Server face of a :class:`~plant.family.PlantModel` (one base step = ``1 /
    model_rate_hz``)."""

    def __init__(self, model: PlantModel) -> None:
        self.model = model
        self.dt_s = 1.0 / float(model.model_rate_hz)
        #: Wire order of the stream: the plant's outputs.
        self.stream_signals: tuple[str, ...] = tuple(s.name for s in model.outputs())
        #: Names a SetPoint may set: the plant's inputs.
        self.setpoint_names: tuple[str, ...] = tuple(s.name for s in model.inputs())
        self.signal_ranges = {s.name: (s.min, s.max) for s in model.signals()}

    # -- what the server calls --------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self.model.time_s

    @property
    def safe(self) -> bool:
        return self.model.safe

    def measured(self) -> dict[str, float]:
        out = self.model.get(self.stream_signals)
        out["time_s"] = self.model.time_s
        return out

    def step(self, n: int = 1) -> dict[str, float]:
        if n:
            self.model.step(n * self.dt_s)
        return self.measured()

    def set_inputs(
        self,
        *,
        overrides: Mapping[str, float] | None = None,
        clear_overrides: Iterable[str] | bool = False,
        **others: Any,
    ) -> dict[str, list[str]]:
        """Apply ``overrides`` (input name -> value); the car diesel's keywords (dyno mode,
        torque demand ...) are not inputs of this plant and are reported as ignored."""
        ignored = sorted(k for k, v in others.items() if v is not None)
        if clear_overrides:
            ignored.append("clear_overrides")
        report = self.model.set(dict(overrides or {})) if overrides else None
        out = report.as_dict() if report is not None else {"clamped": []}
        if ignored:
            out["ignored"] = [*out.get("ignored", []), *ignored]
        return out

    def enter_safe_state(self, fuel_ramp_s: float = 0.5) -> None:
        """The plant's safe state (``fuel_ramp_s`` is the car diesel's; a family plant
        defines its own reaction)."""
        self.model.safe_state()

    def clear_safe_state(self) -> None:
        self.model.clear_safe_state()

    def snapshot(self) -> Any:
        try:
            return self.model.snapshot()
        except NotImplementedError:
            return None

    def reset(self, state: Any = None) -> None:
        """``None``: the plant's reset; otherwise a :meth:`snapshot` to restore."""
        if state is None:
            self.model.reset()
            return
        try:
            self.model.restore(state)
        except NotImplementedError:
            raise ConfigError(
                f"plant {self.model.name!r} cannot restore snapshots", key="state"
            ) from None
