"""The commands beyond `run`: the demos, replay, and launching daemons as child processes."""
