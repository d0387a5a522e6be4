"""Runs one robot with its link supervisor, device time sync, behaviour state table, safety and
agent."""
