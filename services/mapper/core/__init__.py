"""Pure core of the `mapper` service: numpy in, numpy out; no I/O libraries."""
