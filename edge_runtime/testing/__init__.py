"""Harnesses for tests and benchmarks, never used by the daemon itself: the in-memory network
(`memory_bus.MemoryBus`), the daemon on it (`inprocess.InProcessDaemon`), and a router with
daemons on loopback as processes (`localnet.LocalNet`)."""
