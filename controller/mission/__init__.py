"""Runs one mission over a fleet through survey, plan, clean and dock."""
