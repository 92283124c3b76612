"""Pure core of the `explorer` service: numpy in, numpy out; no I/O libraries."""
