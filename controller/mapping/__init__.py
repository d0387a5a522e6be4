"""Handles map files, the mapping survey and the cleaning grid, and where in a cell to drive."""
