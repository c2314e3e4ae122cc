"""teleop.nodes."""
