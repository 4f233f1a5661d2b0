"""The engine control unit as it is calibrated: maps, controllers and calibration data."""
