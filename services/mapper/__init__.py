"""The `mapper` service."""
