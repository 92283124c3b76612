"""The `global_planner` service."""
