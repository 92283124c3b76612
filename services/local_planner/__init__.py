"""The `local_planner` service."""
