"""`MemoryBus`: a network inside one process, the `edge_runtime.wire.transport.Transport` protocol
in memory.  Every `session()` of a bus sees the others' puts, synchronously, on the caller's
thread, which makes the daemon's tests deterministic and socket-free.  Key expressions
intersect as zenoh's do (`intersects`, the subset of zenoh's chunk rules this project uses).
"""
from __future__ import annotations

import functools
import logging
import re
import threading
import time
from typing import Callable

from edge_runtime.wire.transport import Handler, Watcher, call_safely

log = logging.getLogger("edge-observer")


# --- key expressions (zenoh's chunk rules, the subset this project uses) ---------------------
def _chunk_regex(chunk: str) -> str:
    return "".join(".*" if part == "$*" else re.escape(part) for part in re.split(r"(\$\*)", chunk))


def _chunks_intersect(a: str, b: str) -> bool:
    if a == b:
        return True
    if a.startswith("@") or b.startswith("@"):  # verbatim chunks match only themselves
        return False
    if a == "*" or b == "*":
        return True
    if "$*" in a and re.fullmatch(_chunk_regex(a), b.replace("$*", "")) is not None:
        return True
    return "$*" in b and re.fullmatch(_chunk_regex(b), a.replace("$*", "")) is not None


@functools.lru_cache(maxsize=65536)  # the bus asks the same pairs for every put
def intersects(a: str, b: str) -> bool:
    """Whether key expressions a and b share a key (`*` one chunk, `**` any number, `$*`
    within a chunk; `@` chunks are verbatim)."""
    def go(x: list[str], y: list[str]) -> bool:
        if not x or not y:
            rest = x or y
            return all(c == "**" for c in rest)
        if x[0] == "**":
            return go(x[1:], y) or (not y[0].startswith("@") and go(x, y[1:]))
        if y[0] == "**":
            return go(y, x)
        return _chunks_intersect(x[0], y[0]) and go(x[1:], y[1:])

    return go(a.split("/"), b.split("/"))


class _Handle:
    def __init__(self, table: list, entry):
        self.table, self.entry = table, entry

    def undeclare(self) -> None:
        try:
            self.table.remove(self.entry)
        except ValueError:
            pass


class MemoryBus:
    """A network in one process: subscriptions, queryables and tokens of all its sessions."""

    def __init__(self):
        self.lock = threading.RLock()
        self.subscribers: list[tuple[str, Handler]] = []
        self.watchers: list[tuple[str, Watcher]] = []
        self.queryables: list[tuple[str, Callable[[], bytes]]] = []
        self.tokens: list[str] = []

    def session(self) -> "MemoryTransport":
        return MemoryTransport(self)


class _Token:
    def __init__(self, bus: MemoryBus, key: str):
        self.bus, self.key = bus, key

    def undeclare(self) -> None:
        with self.bus.lock:
            if self.key not in self.bus.tokens:
                return
            self.bus.tokens.remove(self.key)
            watchers = [h for e, h in self.bus.watchers if intersects(e, self.key)]
        for h in watchers:
            call_safely(h, self.key, False)


class MemoryTransport:
    """One session on a `MemoryBus` (see the module's docstring)."""

    def __init__(self, bus: MemoryBus):
        self.bus = bus
        self.declared: list = []

    def _keep(self, handle):
        self.declared.append(handle)
        return handle

    def subscribe(self, key_expr: str, handler: Handler):
        with self.bus.lock:
            entry = (key_expr, handler)
            self.bus.subscribers.append(entry)
        return self._keep(_Handle(self.bus.subscribers, entry))

    def watch(self, key_expr: str, handler: Watcher):
        with self.bus.lock:
            entry = (key_expr, handler)
            self.bus.watchers.append(entry)
            present = [k for k in self.bus.tokens if intersects(key_expr, k)]
        for key in present:
            call_safely(handler, key, True)
        return self._keep(_Handle(self.bus.watchers, entry))

    def put(self, key: str, payload: bytes, encoding: str | None = None) -> None:
        with self.bus.lock:
            handlers = [h for e, h in self.bus.subscribers if intersects(e, key)]
        for h in handlers:
            call_safely(h, key, bytes(payload))

    def serve(self, key: str, reply: Callable[[], bytes], encoding: str | None = None):  # (bytes only here)
        with self.bus.lock:
            entry = (key, reply)
            self.bus.queryables.append(entry)
        return self._keep(_Handle(self.bus.queryables, entry))

    def declare_token(self, key: str):
        with self.bus.lock:
            self.bus.tokens.append(key)
            watchers = [h for e, h in self.bus.watchers if intersects(e, key)]
        for h in watchers:
            call_safely(h, key, True)
        return self._keep(_Token(self.bus, key))

    def token_exists(self, key: str, timeout: float = 1.0) -> bool:
        with self.bus.lock:
            return any(intersects(key, k) for k in self.bus.tokens)

    def get(self, key_expr: str, timeout: float = 2.0) -> list[tuple[str, bytes]]:
        with self.bus.lock:
            targets = [(k, r) for k, r in self.bus.queryables if intersects(key_expr, k)]
        out = []
        for key, reply in targets:
            try:
                out.append((key, reply()))
            except Exception:
                log.exception("queryable failed")
        return out

    def wait_matched(self, key: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while True:
            with self.bus.lock:
                if any(intersects(e, key) for e, _ in self.bus.subscribers):
                    return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.01)

    def close(self) -> None:
        for handle in reversed(self.declared):
            handle.undeclare()
        self.declared = []
