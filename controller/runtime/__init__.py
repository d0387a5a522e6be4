"""What every part of the fleet process stands on: clocks, logs, the store, the config, the plan worker, systemd."""
