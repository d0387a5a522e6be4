"""Holds the service that systemd runs and the control socket operators steer it through."""
