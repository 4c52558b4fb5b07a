"""A zenoh network on loopback, as processes: one `edge-observer router` and any number of
`edge-observer run --cluster` daemons, every one a client of the router, plus one client
session here for the sensors' puts and the consumer's subscription.  Used by the cluster
tests and `benchmarks/cluster.py`; every process started is stopped by its PID."""
from __future__ import annotations

import json
import signal
import subprocess
import threading
import time

from edge_runtime.wire.keys import KeySpace
from edge_runtime.commands.launch import Daemon, Process, daemon, loopback_endpoint
from edge_runtime.wire.protocol import frame_seq


class LocalNet:
    def __init__(self, model: str, daemon_args=(), prefix: str = "edge-observer"):
        self.model, self.daemon_args, self.prefix = model, list(daemon_args), prefix
        self.keys = KeySpace(prefix)
        self.endpoint = loopback_endpoint()
        self.router = Process("router", "-l", self.endpoint)
        self.daemons: dict[str, Daemon] = {}
        try:
            self.session = self.router.client(self.endpoint)
        except ConnectionError:
            self.close()
            raise RuntimeError("the router did not come up") from None
        self.lock = threading.Lock()
        self.received: list[tuple[str, int, float, bytes]] = []  # (plant, seq, arrival, payload)
        self.sub = self.session.subscribe(self.keys.subscription(None, "estimate"), self._on)

    def _on(self, key: str, payload: bytes):
        now = time.perf_counter()
        plant, _ = self.keys.plant_of(key, "estimate")
        with self.lock:
            self.received.append((plant, frame_seq(payload), now, payload))

    def start(self, daemon_id: str, *extra: str, stderr=subprocess.DEVNULL) -> Daemon:
        # no -m: the mode a user gets with --cluster by default (client); not waited for: a member
        # settles through `wait_members`, and a refused one (a duplicate id) exits by itself
        proc = daemon(self.model, "--cluster", "--prefix", self.prefix, "--log-every", "3600", *self.daemon_args,
                      *extra, daemon_id=daemon_id, endpoint=self.endpoint, connect=True, prefix=self.prefix,
                      wait=False, stderr=stderr)
        self.daemons[daemon_id] = proc
        return proc

    def statuses(self, timeout: float = 2.0) -> list[dict]:
        """Every member's status from one wildcard query with zenoh's default options."""
        return [json.loads(payload) for _, payload in self.session.get(self.keys.all_status(), timeout=timeout)]

    def kill(self, daemon_id: str, sig=signal.SIGKILL) -> None:
        self.daemons.pop(daemon_id).stop(sig)

    def status(self, daemon_id: str, timeout: float = 2.0) -> dict | None:
        for _, payload in self.session.get(self.keys.status(daemon_id), timeout=timeout):
            return json.loads(payload)
        return None

    def wait_members(self, members: list[str], timeout: float = 20.0) -> dict[str, dict]:
        """Every daemon in `members` serving with exactly that member set; their statuses."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            statuses = {d: self.status(d, 1.0) for d in members}
            if all(s and s.get("cluster", {}).get("serving") and s["cluster"]["members"] == sorted(members)
                   for s in statuses.values()):
                return statuses
            time.sleep(0.1)
        raise TimeoutError(f"members {sorted(members)} did not settle")

    def put(self, plant: str, suffix: str, payload: bytes) -> None:
        self.session.put(self.keys.key(plant, suffix), payload)

    def estimates(self, since: float = 0.0) -> list[tuple[str, int, float, bytes]]:
        with self.lock:
            return [r for r in self.received if r[2] >= since]

    def duplicates(self, since: float = 0.0) -> int:
        seen = [(p, s) for p, s, _, _ in self.estimates(since)]
        return len(seen) - len(set(seen))

    def close(self) -> None:
        for d in list(self.daemons):
            self.kill(d, signal.SIGTERM)
        if hasattr(self, "session"):
            self.session.close()
        self.router.stop()


def owners(statuses: dict[str, dict]) -> dict[str, list[str]]:
    """plant -> the daemons whose status lists it."""
    out: dict[str, list[str]] = {}
    for d, s in statuses.items():
        for plant in s["plants"]:
            out.setdefault(plant, []).append(d)
    return out

