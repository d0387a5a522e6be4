"""Implements the Create 2 Open Interface's commands, packets, stream parser, odometry and
virtual robot without I/O."""
