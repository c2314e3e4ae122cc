"""cbr.statics."""
