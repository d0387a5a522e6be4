"""Measures the fleet with the paper's experiment, run reports, plots, dirt bounds and SLAM
metrics."""
