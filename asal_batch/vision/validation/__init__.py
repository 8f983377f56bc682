"""Rendered images against the statistical camera model, and its calibration with optax."""
