"""Plans synchronously in pure numpy, with grid, dirt model, partition, tours, dwell and plan."""
