"""The daemon: its wiring, configuration (flags and the TOML file), worker, emission, status and the cluster it may share plants with."""
