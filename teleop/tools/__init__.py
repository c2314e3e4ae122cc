"""teleop.tools."""
