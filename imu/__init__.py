"""Autopilot side of navfilter (MAVLink). Never imports ``navfilter`` or ``sonar``."""
