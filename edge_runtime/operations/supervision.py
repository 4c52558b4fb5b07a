"""systemd supervision: the `sd_notify` datagrams of a `Type=notify` service.

The protocol is one datagram of `KEY=VALUE` lines on the AF_UNIX socket named by
`$NOTIFY_SOCKET` (a leading `@` names an abstract socket); `$WATCHDOG_USEC` is the unit's
`WatchdogSec`, and `$WATCHDOG_PID`, when set, names the process the watchdog is for.  It is
written here by hand (a dozen lines) rather than taken from a library: `sdnotify` has not
been released since 2017 and `systemd-python` compiles against libsystemd, which an edge
image may lack.

Who sends what (edge_runtime.serve.daemon): READY=1 once the daemon is subscribed and its model
has run one warm-up step; WATCHDOG=1 from the worker loop itself, at half the watchdog
interval, so a stuck worker stops the pings and systemd restarts the daemon; STOPPING=1 on
SIGTERM.  Without `$NOTIFY_SOCKET` every call is a no-op.
"""
from __future__ import annotations

import os
import socket
import time


class Notifier:
    """`Notifier.from_environment()`; `ready()`, `watchdog(now)`, `stopping()`, `status(text)`.
    `watchdog` is cheap to call often: it sends only once half the interval has passed."""

    def __init__(self, address: str | None, watchdog_usec: int | None = None):
        self.address = address
        self.interval = watchdog_usec / 2e6 if watchdog_usec else None  # seconds between pings
        self.next_ping = 0.0
        self.sent: list[str] = []  # what went out, for the status and the logs
        self._sock = None

    @classmethod
    def from_environment(cls, environ=os.environ) -> "Notifier":
        address = environ.get("NOTIFY_SOCKET") or None
        usec = environ.get("WATCHDOG_USEC")
        pid = environ.get("WATCHDOG_PID")
        watchdog = None
        if usec and (not pid or pid == str(os.getpid())):
            try:
                watchdog = int(usec) if int(usec) > 0 else None
            except ValueError:
                raise ValueError(f"$WATCHDOG_USEC must be a whole number of microseconds, got {usec!r}") from None
        return cls(address, watchdog)

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, message: str) -> None:
        if self.address is None:
            return
        if self._sock is None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        target = "\0" + self.address[1:] if self.address.startswith("@") else self.address
        try:
            self._sock.sendto(message.encode(), target)
        except OSError:
            return  # systemd gone (shutdown) or the socket removed: supervision is best effort
        self.sent.append(message.split("\n", 1)[0])
        del self.sent[:-8]

    def ready(self) -> None:
        self.notify("READY=1")

    def watchdog(self, now: float | None = None) -> None:
        if self.interval is None or self.address is None:
            return
        now = time.monotonic() if now is None else now
        if now >= self.next_ping:
            self.next_ping = now + self.interval
            self.notify("WATCHDOG=1")

    def stopping(self) -> None:
        self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


WORKER_STUCK_S = 5.0  # one worker round longer than this: the daemon is degraded (a call that never returns)
WORKER_FAILING_S = 2.0  # worker rounds failing for this long: degraded, and the watchdog pings stop


class WorkerHealth:
    """The daemon's worker as systemd and an operator see it (issue 34): `round()` at the start
    of each round (True: send the watchdog ping), `failed()` when a round raised past every
    per-plant guard, `ok()` when one completed; `state(thread, stopping)` from any thread:
    `ok`, or `degraded` with the reason (dead, stuck in one round past WORKER_STUCK_S, failing
    for WORKER_FAILING_S).  Its times are the worker's to write; a reader sees plain floats."""

    def __init__(self):
        self.round_at: float | None = None  # monotonic start of the current round
        self.failing_since: float | None = None  # first failure of an unbroken run of failing rounds
        self.errors = 0

    def round(self) -> bool:
        self.round_at = time.monotonic()
        return self.failing_since is None

    def ok(self) -> None:
        self.failing_since = None

    def failed(self) -> int:
        """Counts the failure; returns the count (the caller logs the first and every 1000th)."""
        self.errors += 1
        if self.failing_since is None:
            self.failing_since = time.monotonic()
        return self.errors

    def state(self, thread, stopping: bool, now: float | None = None) -> dict:
        from edge_runtime.operations import supervision  # the limits as they are now (a test may lower them)

        now = time.monotonic() if now is None else now
        age = None if self.round_at is None else now - self.round_at
        out = {"alive": thread is not None and thread.is_alive(), "round_age_s": None if age is None else round(age, 3),
               "errors": self.errors}
        reason = None
        if thread is not None and not thread.is_alive() and not stopping:
            reason = "the worker thread has died"
        elif age is not None and age > supervision.WORKER_STUCK_S and not stopping:
            reason = f"the worker has been in one round for {age:.1f} s"
        elif self.failing_since is not None and now - self.failing_since > supervision.WORKER_FAILING_S:
            reason = f"worker rounds have failed for {now - self.failing_since:.1f} s"
        return {**out, "health": "ok" if reason is None else "degraded", **({"reason": reason} if reason else {})}
