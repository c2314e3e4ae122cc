"""cbr.model."""
