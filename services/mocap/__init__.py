"""The `mocap` service."""
