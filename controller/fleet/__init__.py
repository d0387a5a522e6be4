"""The fleet: robot units, their links and pose tracking, the shared map, in one asyncio process."""
