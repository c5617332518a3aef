"""Plots of recorded episodes (wrench streams, trajectories, events)."""
