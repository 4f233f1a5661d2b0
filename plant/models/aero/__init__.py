"""The aviation diesel plant: a turbocharged 6-cylinder boxer diesel driving a constant-speed
propeller directly, with its test ECU (``shared/reference/aero_diesel_000.md``).

Modules: :mod:`~plant.models.aero.atmosphere` (ISA), :mod:`~plant.models.aero.tables`
(packed lookup tables), :mod:`~plant.models.aero.params` (parameters and default tables),
:mod:`~plant.models.aero.kernel` (the physics step), :mod:`~plant.models.aero.loop` (the
1 kHz loop with the 100 Hz ECU task of :mod:`plant.ecu.aero`),
:mod:`~plant.models.aero.plant` (:class:`AeroDieselPlant`, the family member
``aero-diesel``) and :mod:`~plant.models.aero.steady` (equilibria over altitude).
"""
