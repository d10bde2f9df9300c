"""The model: parameters, plant, control laws, trajectories, metrics, scenarios, the offline simulation."""
