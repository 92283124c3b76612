"""Pure core of the `mocap` service: numpy in, numpy out; no I/O libraries."""
