"""Simulates a world of bodies, docks, cliffs and dirt, and serves its virtual devices."""
