"""Pure core of the `labsim` service: numpy in, numpy out; no I/O libraries."""
