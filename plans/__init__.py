"""DoE test plans: factors, constraints, operating points, designs, augmentation, ordering.

Modules (nothing is imported here; import the module you need):

* :mod:`plans.factors` -- :class:`~plans.factors.Factor`, the coded <-> physical scaling step;
* :mod:`plans.constraints` -- linear, table (1-D curves) and pluggable feasibility constraints;
* :mod:`plans.operating` -- explicit, grid and drive-cycle (dwell-weighted) operating points;
* :mod:`plans.designs` -- classical, space-filling and optimal designs inside a region;
* :mod:`plans.optimal` -- polynomial model matrices, Fedorov D/I exchange, maximin selection;
* :mod:`plans.metrics` -- design quality metrics;
* :mod:`plans.ordering` -- run order (operating point by operating point, short tours);
* :mod:`plans.generate` -- :func:`~plans.generate.make_plan` (local or global);
* :mod:`plans.augment` -- staged DoE;
* :mod:`plans.plan` / :mod:`plans.io` -- the :class:`~plans.plan.Plan` and its files.

Only numpy, scipy, pandas, pyDOE3 and :mod:`plant.errors` are imported by this package.
"""
