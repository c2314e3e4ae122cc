"""teleop.recording."""
