"""One mission over a fleet: survey, plan, clean and dock."""
