"""Runtimes that drive sans-IO endpoints: lockstep (simulated clock and bus) and realtime (python-can)."""
