"""Pure core of the `global_planner` service: numpy in, numpy out; no I/O libraries."""
