"""Offline tools of the plant (not imported by the plant at run time): the baseline
calibration generator (:mod:`plant.tools.baseline_gen`)."""
