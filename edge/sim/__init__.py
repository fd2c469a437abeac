"""Simulation: generated scenes with labelled objects and the virtual PTZ camera that renders them."""
