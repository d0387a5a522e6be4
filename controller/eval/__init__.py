"""Measuring the fleet: the paper's experiment, run reports, plots, dirt bounds, SLAM metrics."""
