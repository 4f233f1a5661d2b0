"""Physics models of the plant: engine (mean-value diesel), driveline, vehicle, driver."""
