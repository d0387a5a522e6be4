"""Drives a robot through cells with pure pursuit, cell reservations and the cell-path follower."""
