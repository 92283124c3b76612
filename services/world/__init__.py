"""The `world` service."""
