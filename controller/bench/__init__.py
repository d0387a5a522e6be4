"""Provides the benchmarks `cleanfleet bench NAME` runs, printing JSON with the figure and its
same-run baseline."""
