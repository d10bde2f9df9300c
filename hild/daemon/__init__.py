"""The daemon: loop, supervisor, timing, its config and the metrics of a run."""
