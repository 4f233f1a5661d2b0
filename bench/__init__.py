"""Bench automation: run DoE plans on the plant with steady-state gating, online limit search
and a crash-safe store.

Modules (no import-time side effects; import what you need):

- :mod:`bench.session` - :class:`~bench.session.BenchSession` on a ``PlantClient``: arms,
  heartbeat and set-point sender threads it owns, samples in order, stops everything on exit.
- :mod:`bench.control` - operating-point control: ramps, torque trim / fuel hold, overrides.
- :mod:`bench.steady` - :class:`~bench.steady.SteadyStateDetector` (settle, moving window,
  measuring window, timeout).
- :mod:`bench.limits` - :class:`~bench.limits.LimitMonitor` (warn/soft/hard, persistence,
  hysteresis, latching) and :class:`~bench.limits.ApproachSearch` (step back, smaller steps,
  boundary).
- :mod:`bench.runner` - :class:`~bench.runner.PointExecutor`,
  :class:`~bench.runner.CampaignRunner` and :func:`~bench.runner.run_campaign` (what the
  ``bench run`` command calls).
- :mod:`bench.settings` - the bench's own settings: :class:`~bench.settings.BenchSettings`,
  :class:`~bench.settings.LimitSpec`, :class:`~bench.settings.PlantSpec`,
  :class:`~bench.settings.CampaignRecord` (a campaign file is adapted into them outside
  bench).
- :mod:`bench.store` - :class:`~bench.store.Store` (SQLite WAL, one transaction per point).
- :mod:`bench.mdf` - MDF4 export of the traces.
- :mod:`bench.embedded` - the ``embedded`` plant server subprocess.
"""
