"""The `slam` service."""
