"""The `onboard` service."""
