"""Provides what every part of the fleet process stands on, namely clocks, logs, the store,
the config, the plan worker and systemd."""
