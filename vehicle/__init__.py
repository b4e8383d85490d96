"""The vehicle: plant (eqs 1-10), firmware (estimator 17-22, emergency controller 23-30, supervisor
of Fig. 4, calibration 31) and the vehicle process. Knows nothing of Zenoh or the dashboard."""
