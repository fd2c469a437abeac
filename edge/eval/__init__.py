"""Evaluation in the virtual camera: episodes through the daemon's own look, scored against the truth."""
