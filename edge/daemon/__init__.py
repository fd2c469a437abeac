"""The daemon: the service loop, its local HTTP API, settings, systemd notify, logs and metrics."""
