"""Driving a robot through cells: pure pursuit, cell reservations and the cell-path follower."""
