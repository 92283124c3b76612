"""The `explorer` service."""
