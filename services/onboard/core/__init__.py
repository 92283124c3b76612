"""Pure core of the `onboard` service: numpy in, numpy out; no I/O libraries."""
