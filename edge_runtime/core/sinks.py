"""Where a daemon's output goes: a list of `Sink`s, each called in order, none with a
positional meaning.  The zenoh publisher is the first in the list the CLI builds (the
estimate goes out before visualisation sees it); Rerun is another; a test adds its own.

Every call comes from the worker thread.  A sink must not block it: `RerunSink` queues
and logs on its own thread.  A sink that needs the daemon's read face (the coefficients a
plant has in force) gets it once, at construction (`attached(daemon)`); a sink whose
`estimate` commands the plant (`--control`'s) returns the inputs it sent, and the daemon
hands them to the sinks after it (`command`).
"""
from __future__ import annotations

from typing import Protocol

from edge_runtime.wire.keys import KeySpace
from edge_runtime.wire.protocol import ENCODING as FRAME_ENCODING, encode_frame


class Sink(Protocol):
    wants_truth: bool  # give it the `truth` frames (the daemon subscribes to them only if some sink wants them)

    def attached(self, daemon) -> None: ...
    def measurement(self, plant: str, seq: int, t: float, values) -> None: ...
    # -> None, or the inputs this sink commanded the plant for this estimate (told to the sinks after it)
    def estimate(self, plant: str, seq: int, t: float, estimate, latency_s: float, flags: int = 0): ...
    def monitor(self, plant: str, seq: int, t: float, d: float, source: int, u_nn, u_pde) -> None: ...
    def truth_frame(self, plant: str, seq: int, t: float, state) -> None: ...
    def command(self, plant: str, seq: int, t: float, values) -> None: ...
    def forget(self, plant: str) -> None: ...
    def close(self) -> None: ...


class SinkBase:
    """A sink that ignores everything: subclasses override what they use."""

    wants_truth = False

    def attached(self, daemon):
        """Once, by the daemon this sink serves (it may keep `daemon.coeffs_of`)."""

    def measurement(self, plant, seq, t, values):
        pass

    def estimate(self, plant, seq, t, estimate, latency_s, flags=0):
        pass

    def monitor(self, plant, seq, t, d, source, u_nn, u_pde):
        pass

    def truth_frame(self, plant, seq, t, state):
        pass

    def command(self, plant, seq, t, values):
        """The inputs a sink before this one (`--control`'s) sent this plant for this estimate."""

    def forget(self, plant):
        """The daemon no longer serves `plant` (evicted, given up): drop what is kept for it."""

    def close(self):
        pass


class EstimatePublisher(SinkBase):
    """Puts on `<prefix>/<plant>/estimate` (and `/monitor`) through the transport.

    Puts, not one declared publisher per plant: a fleet of thousands of declarations costs
    seconds of CPU on every session of the network (measured: 5,000 declarations took ~2
    CPU-s on the sensor side and ~1 on the daemon), while a put costs the same either way
    (~10 us)."""

    def __init__(self, transport, keys: KeySpace):
        self.transport, self.keys = transport, keys

    def estimate(self, plant, seq, t, estimate, latency_s, flags=0):
        self.transport.put(self.keys.key(plant, "estimate"), encode_frame(seq, t, estimate, flags), FRAME_ENCODING)

    def monitor(self, plant, seq, t, d, source, u_nn, u_pde):
        self.transport.put(self.keys.key(plant, "monitor"), encode_frame(seq, t, [d, source]), FRAME_ENCODING)
