"""The `labsim` service."""
