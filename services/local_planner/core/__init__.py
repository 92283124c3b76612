"""Pure core of the `local_planner` service: numpy in, numpy out; no I/O libraries."""
