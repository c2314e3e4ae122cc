"""cbr.kinematics."""
