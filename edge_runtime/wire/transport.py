"""The transport seam: what the runtime needs of a pub/sub network, in one small protocol.

    subscribe(key_expr, handler(key, payload))      samples on keys that intersect key_expr
    watch(key_expr, handler(key, alive))            liveliness tokens, the present ones first
    put(key, payload)
    serve(key, reply() -> bytes)                    a queryable that answers on `key` itself
    declare_token(key)                              a liveliness token
    token_exists(key, timeout) -> bool
    get(key_expr, timeout) -> [(key, payload)]      query the queryables
    wait_matched(key, timeout) -> bool              a subscriber for `key` exists
    close()

Every declaration returns an object with `undeclare()`.  Handlers may be called on any
thread the implementation chooses (zenoh: its own, more than one); an exception a handler
raises is logged, never propagated.  `edge_runtime.wire.zenoh_transport` is the zenoh one (the
only runtime module besides the router that imports zenoh); `edge_runtime.testing.memory_bus`
is a network inside one process, for tests and benchmarks.
"""
from __future__ import annotations

import logging
from typing import Callable, Protocol

log = logging.getLogger("edge-observer")

Handler = Callable[[str, bytes], None]
Watcher = Callable[[str, bool], None]


class Declared(Protocol):
    def undeclare(self) -> None: ...


class Transport(Protocol):
    def subscribe(self, key_expr: str, handler: Handler) -> Declared: ...
    def watch(self, key_expr: str, handler: Watcher) -> Declared: ...
    # `encoding`: the payload's media type (frames: sim.frames.ENCODING; None: zenoh's bytes)
    def put(self, key: str, payload: bytes, encoding: str | None = None) -> None: ...
    # `encoding`: the reply's media type (e.g. "application/json"; None: zenoh's bytes)
    def serve(self, key: str, reply: Callable[[], bytes], encoding: str | None = None) -> Declared: ...
    def declare_token(self, key: str) -> Declared: ...
    def token_exists(self, key: str, timeout: float = 1.0) -> bool: ...
    def get(self, key_expr: str, timeout: float = 2.0) -> list[tuple[str, bytes]]: ...
    def wait_matched(self, key: str, timeout: float) -> bool: ...
    def close(self) -> None: ...


def call_safely(fn, *args) -> None:
    """A transport callback: what it raises is logged (zenoh would only log it too)."""
    try:
        fn(*args)
    except Exception:
        log.exception("transport callback failed")
