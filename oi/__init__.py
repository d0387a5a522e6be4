"""The Create 2 Open Interface without I/O: commands, packets, stream parser, odometry, virtual robot."""
