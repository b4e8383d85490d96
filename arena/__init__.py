"""The ground station (offboard estimator, high-level controller, missions), the lockstep
simulator, campaigns, the `arena` CLI and the launcher."""
