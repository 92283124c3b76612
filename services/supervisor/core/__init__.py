"""Pure parts of the supervisor: restart backoff, message rates, mission outcome, coverage."""
