"""The service and its control socket: what systemd runs and operators steer."""
