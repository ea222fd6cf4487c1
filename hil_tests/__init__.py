"""End-to-end HIL suites and the pytest plugin that picks the target (emulator or a real bus)."""
