"""Runs the fleet's robot units, their links and pose tracking, and the shared map in one
asyncio process."""
