"""`edge-observer watch`: the daemons of a prefix and their plants in the terminal, from their
status queryables and the estimates on the wire, without writing zenoh code (issue 37).

    edge-observer watch -e tcp/127.0.0.1:7447 [--plant ID] [--every 1] [--once]

Every `--every` seconds: one status get on `<prefix>/@status/**` (one reply per daemon), and the
estimates counted per plant since the last screen (subscribed to `<prefix>/*/estimate`; the seq
from the frame's header).  `--once`: one screen after a second of listening, then exit (0 when
at least one daemon answered, 1 when none did).  Read-only: it puts nothing.

Threads: zenoh's callback only counts estimates (under a lock); the caller's thread draws.
"""
from __future__ import annotations

import collections
import json
import threading
import time

from edge_runtime.wire.keys import KeySpace
from edge_runtime.wire.protocol import frame_seq


def render(statuses: list[dict], estimates: dict[str, tuple[int, int]], seconds: float,
           plant: str | None = None) -> str:
    """The screen: a line per daemon, then a line per plant (`plant`: that one only).
    `estimates`: plant -> (estimates seen in the last `seconds`, last seq)."""
    if not statuses:
        return "no daemon answered on its status key"
    lines = []
    for s in sorted(statuses, key=lambda s: s.get("daemon", "")):
        m = s.get("model", {})
        lines.append(f"daemon {s.get('daemon')}: {s.get('health')}, {m.get('name')} ({s.get('backend')}), "
                     f"{len(s.get('plants', {}))} plants, up {s.get('uptime_s', 0):.0f} s, "
                     f"generation {s.get('generation')}")
        lines.append(f"  {'plant':<20} {'health':<10} {'published':>10} {'/s':>7} {'late':>6} {'rejected':>9} "
                     f"{'p50 ms':>8} {'p99 ms':>8}  last seq")
        for name, p in sorted(s.get("plants", {}).items()):
            if plant is not None and name != plant:
                continue
            n, last = estimates.get(name, (0, None))
            lat = p.get("latency_us") or {}
            lines.append(f"  {name:<20} {p['health']:<10} {p['published']:>10} {n / max(seconds, 1e-9):>7.1f} "
                         f"{p['late']:>6} {p['rejected_total']:>9} {lat.get('p50', float('nan')) / 1e3:>8.3f} "
                         f"{lat.get('p99', float('nan')) / 1e3:>8.3f}  {'-' if last is None else last}")
    return "\n".join(lines)


class Watcher:
    """Counts the estimates on the wire per plant; `screen()` draws and resets the counts."""

    def __init__(self, transport, prefix: str = "edge-observer", plant: str | None = None):
        self.transport, self.keys, self.plant = transport, KeySpace(prefix), plant
        self.lock = threading.Lock()
        self.counts: collections.Counter = collections.Counter()
        self.last: dict[str, int] = {}
        self.since = time.monotonic()
        self.sub = transport.subscribe(self.keys.subscription(plant, "estimate"), self._on)

    def _on(self, key: str, payload: bytes) -> None:
        name, problem = self.keys.plant_of(key, "estimate")
        if problem is None and len(payload) >= 16:
            with self.lock:
                self.counts[name] += 1
                self.last[name] = frame_seq(payload)

    def statuses(self, timeout: float = 2.0) -> list[dict]:
        out = []
        for _, payload in self.transport.get(self.keys.all_status(), timeout=timeout):
            try:
                out.append(json.loads(payload))
            except ValueError:
                continue  # not a daemon's status: not shown
        return out

    def screen(self) -> tuple[str, int]:
        """(the screen, how many daemons answered)."""
        statuses = self.statuses()
        with self.lock:
            now = time.monotonic()
            seconds, self.since = now - self.since, now
            estimates = {p: (n, self.last.get(p)) for p, n in self.counts.items()}
            estimates.update({p: (0, s) for p, s in self.last.items() if p not in estimates})
            self.counts.clear()
        return render(statuses, estimates, seconds, self.plant), len(statuses)


def watch(transport, prefix: str, plant: str | None, every: float, once: bool, out=print) -> int:
    w = Watcher(transport, prefix, plant)
    try:
        if once:
            time.sleep(min(every, 1.0))
            text, answered = w.screen()
            out(text)
            return 0 if answered else 1
        while True:
            time.sleep(every)
            text, _ = w.screen()
            out("\033[2J\033[H" + text)  # clear the terminal, then the screen
    except KeyboardInterrupt:
        return 0
    finally:
        w.sub.undeclare()
