"""Pure core of the `world` service: numpy in, numpy out; no I/O libraries."""
