"""The runtimes that drive the sans-IO cores: lockstep (simulated clock and bus, with CAN bit
timing) and real time (python-can buses, one registry of bus openers, the python-can-remote
server, the kernel's broadcast manager on SocketCAN). The plant and the bridge both stand on it."""
