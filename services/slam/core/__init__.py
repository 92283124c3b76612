"""Pure core of the `slam` service: numpy in, numpy out; no I/O libraries."""
