"""`edge-observer run --metrics HOST:PORT`: the daemon's status as Prometheus metrics.

A collector, not a second set of counters: every scrape reads `Daemon.status()` (the same
dict the `@status` queryable answers), so a scrape and a status read agree by construction.
Served by `prometheus_client`'s own HTTP server on its own thread, on loopback unless the
operator names another address; the registry is the daemon's own (with the standard
`process_*` metrics), never the library's global one.

A scrape never holds up the estimates: the status is built outside the lock frames take, at
most once per `STATUS_MAX_AGE_S` (scrapes in between, or while one builds, share it), by at
most `MAX_CONNECTIONS` request threads at a time (more are closed at once, counted), each
request read within `HTTP_TIMEOUT_S` (a slow or partial request is dropped, not held).

Cardinality: the per-plant families (`edge_observer_plant_*`) are exported while the daemon
serves at most `plant_limit` plants (`--metrics-plants`, default 100); above it only the
daemon-wide sums are, so a 5,000-plant daemon costs a Prometheus 64 series, not 300,000 (a scrape
reads the status: 102 ms at 5,000 plants, results/scrape.md).
Daemon-wide counters include the plants no longer served (evicted, given up to another
cluster member: the status's `retired`), so they never go down.
"""
from __future__ import annotations

import collections
import ipaddress
import logging
import socket
import threading
import time
from socketserver import ThreadingMixIn
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client import CollectorRegistry, ProcessCollector, make_wsgi_app
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

from edge_runtime.core.channel import COUNTER_KEYS, HEALTH_STATES, MONITOR_COUNTER_KEYS, REJECT_REASONS, counter_totals

NS = "edge_observer"
DEFAULT_HOST = "127.0.0.1"
PLANT_LIMIT = 100
STATUS_MAX_AGE_S = 0.5  # scrapes closer together than this share one status build
MAX_CONNECTIONS = 8  # request threads at a time; more connections are closed at once
HTTP_TIMEOUT_S = 5.0  # a request not read in full within this is dropped
log = logging.getLogger("edge-observer")

# plant.COUNTER_KEYS (the one list of a plant's counters) -> (metric name without namespace and _total, help)
PLANT_COUNTERS = {
    "received": ("frames_received", "measurement frames received"),
    "accepted": ("frames_accepted", "measurement frames that passed validation"),
    "published": ("estimates_published", "estimates published"),
    "gaps": ("gaps", "missing sequence numbers seen"),
    "dropped_overload": ("frames_dropped_overload", "frames dropped because a plant's queue was full"),
    "resets": ("resets", "observer restarts"),
    "resets_requested": ("resets_requested", "resets requested on <prefix>/<plant>/reset"),
    "non_finite_estimate": ("estimates_non_finite", "non-finite estimates withheld"),
    "out_of_range_estimate": ("estimates_out_of_range", "estimates outside the benchmark's state bounds, withheld"),
    "internal": ("internal_errors", "observer steps that failed"),
    "withheld_degraded": ("estimates_withheld_degraded", "estimates withheld while the PDE observer failed"),
    "stale": ("stale_episodes", "times a plant went stale"),
    "takeovers_warm": ("takeovers_warm", "plants taken over warm from another cluster member"),
    "takeovers_cold": ("takeovers_cold", "plants taken over cold"),
    "contested": ("contested_episodes", "times a plant's frames came from two sources (out of seq order)"),
    "late": ("estimates_late", "estimates published after their deadline (--deadline)"),
}
MONITOR_COUNTERS = {
    "alarms": ("assurance_alarms", "divergence alarms (switches to the PDE observer)"),
    "returns": ("assurance_returns", "switches back to the neural observer"),
    "fallback_frames": ("assurance_fallback_frames", "frames published from the PDE observer"),
    "shadow_failed": ("assurance_shadow_failed", "PDE observer steps that failed"),
    "gated": ("assurance_gated", "measurements the innovation gate did not take"),
    "gate_released": ("assurance_gate_released", "gated runs that reached the gate's hold"),
}
DAEMON_COUNTERS = {
    "plants_refused_frames": ("max_plants_refused_frames", "frames of plants refused at --max-plants"),
    "evicted": ("plants_evicted", "plants dropped after their silence"),
    "unknown_keys": ("unknown_key_frames", "frames on keys the daemon does not serve"),
    "bad_plant_id": ("bad_plant_id_frames", "frames whose plant id is not valid"),
}




def parse_address(text: str) -> tuple[str, int]:
    """`HOST:PORT`, `[v6]:PORT`, `:PORT` or `PORT` (host: loopback)."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "", text
    host = host.strip("[]") or DEFAULT_HOST
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if host != "localhost":
            raise ValueError(f"--metrics {text!r}: the host must be an IP address or localhost") from None
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--metrics {text!r}: the port must be a number in 1..65535")
    return host, int(port)


class DaemonCollector:
    def __init__(self, daemon, plant_limit: int = PLANT_LIMIT, max_age_s: float = STATUS_MAX_AGE_S):
        self.daemon = daemon
        self.plant_limit = plant_limit
        self.max_age_s = max_age_s
        self._build = threading.Lock()  # one status build at a time; the others wait and share it
        self._cached: tuple[float, dict] | None = None

    def describe(self):
        return []  # no describe-time scrape of the status (the registry would call collect)

    def status(self) -> dict:
        with self._build:
            cached = self._cached
            if cached is None or time.monotonic() - cached[0] > self.max_age_s:
                self._cached = cached = (time.monotonic(), self.daemon.status())
            return cached[1]

    def collect(self):
        s = self.status()
        plants, retired = s["plants"], s.get("retired", {})
        per_plant = len(plants) <= self.plant_limit
        yield from self._counters(plants, retired, per_plant)
        yield from self._health(plants, per_plant)
        yield from self._histograms(s)
        yield from self._daemon(s)
        if "cluster" in s:
            yield from self._cluster(s)

    @staticmethod
    def _counter(name, doc, labels=()):
        return CounterMetricFamily(f"{NS}_{name}", doc, labels=list(labels))

    def _counters(self, plants, retired, per_plant):
        flat = {plant: counter_totals(p) for plant, p in plants.items()}  # plant.counter_totals: one flattening
        totals = collections.Counter(retired)
        for f in flat.values():
            totals.update(f)
        for key in COUNTER_KEYS:
            name, doc = PLANT_COUNTERS[key]
            total = self._counter(name, f"{doc}, all plants")
            total.add_metric([], totals[key])
            yield total
            if per_plant:
                one = self._counter(f"plant_{name}", f"{doc}, per plant", ["plant"])
                for plant, f in flat.items():
                    one.add_metric([plant], f[key])
                yield one
        # every reason from the start, at 0: a rate() over it works before the first rejection
        rejected = self._counter("frames_rejected", "measurement frames rejected, per reason, all plants", ["reason"])
        for reason in sorted(set(REJECT_REASONS) | {k.split(":", 1)[1] for k in totals if k.startswith("rejected:")}):
            rejected.add_metric([reason], totals[f"rejected:{reason}"])
        yield rejected
        if per_plant:
            one = self._counter("plant_frames_rejected", "measurement frames rejected, per plant and reason",
                                ["plant", "reason"])
            for plant, p in plants.items():
                for reason, n in p["rejected"].items():
                    one.add_metric([plant, reason], n)
            yield one
        if any(k.startswith("monitor:") for k in totals):
            for key in MONITOR_COUNTER_KEYS:
                name, doc = MONITOR_COUNTERS[key]
                total = self._counter(name, f"{doc}, all plants")
                total.add_metric([], totals[f"monitor:{key}"])
                yield total

    def _health(self, plants, per_plant):
        count = GaugeMetricFamily(f"{NS}_plants", "plants served, per health state", labels=["health"])
        states = [p["health"] for p in plants.values()]
        for state in HEALTH_STATES:
            count.add_metric([state], states.count(state))
        yield count
        divergences = [p["monitor"]["divergence_last"] for p in plants.values()
                       if p.get("monitor", {}).get("divergence_last") is not None]
        if divergences:
            g = GaugeMetricFamily(f"{NS}_divergence_max", "largest last divergence (neural vs PDE observer) of "
                                  "any plant")
            g.add_metric([], max(divergences))
            yield g
        if per_plant:
            health = GaugeMetricFamily(f"{NS}_plant_health", "1 for a plant's health state", labels=["plant", "health"])
            div = GaugeMetricFamily(f"{NS}_plant_divergence", "last divergence, neural vs PDE observer", labels=["plant"])
            for plant, p in plants.items():
                for state in HEALTH_STATES:
                    health.add_metric([plant, state], 1.0 if p["health"] == state else 0.0)
                d = p.get("monitor", {}).get("divergence_last")
                if d is not None:
                    div.add_metric([plant], d)
            yield health
            yield div

    def _histograms(self, s):
        for key, name, doc in (("latency_s", "latency_seconds", "arrival of a measurement to publication of its "
                                "estimate"),
                               ("batch_size", "batch_size", "plants per observer call")):
            h = s["histograms"][key]
            fam = HistogramMetricFamily(f"{NS}_{name}", doc)
            buckets = [(("+Inf" if le == "+Inf" else repr(float(le))), c) for le, c in zip(h["le"], h["cumulative"])]
            fam.add_metric([], buckets, sum_value=h["sum"])
            yield fam
        # edge_observer_step_*: 0.4's names stuttered (edge_observer_observer_step_*); those are still
        # exported, deprecated, until 0.6 (CHANGELOG), so that existing queries keep working
        for name, why in (("step_seconds", ""), ("observer_step_seconds", "deprecated, use edge_observer_step_seconds: ")):
            step = self._counter(name, f"{why}seconds spent in observer calls")
            step.add_metric([], s["observer_step_s_total"])
            yield step
            if s.get("observer_step_us_per_plant") is not None:
                g = GaugeMetricFamily(f"{NS}_{name}_per_plant", f"{why}running mean of an observer call's cost per plant")
                g.add_metric([], s["observer_step_us_per_plant"] * 1e-6)
                yield g

    def _daemon(self, s):
        for key, (name, doc) in DAEMON_COUNTERS.items():
            c = self._counter(name, doc)
            c.add_metric([], s[key])
            yield c
        g = GaugeMetricFamily(f"{NS}_plants_unserved", "plant ids refused at --max-plants")
        g.add_metric([], s["plants_unserved"])
        yield g
        m = s["model"]
        info = GaugeMetricFamily(f"{NS}_model_info", "the model served (1)",
                                 labels=["model", "sha256", "benchmark", "kind", "backend", "generation"])
        info.add_metric([m["name"], m["sha256"], m["benchmark"], m["kind"], s["backend"], str(s["generation"])], 1.0)
        yield info
        gen = GaugeMetricFamily(f"{NS}_model_generation", "model generation (1 at start, +1 per swap)")
        gen.add_metric([], s["generation"])
        yield gen
        up = GaugeMetricFamily(f"{NS}_uptime_seconds", "seconds since the daemon started")
        up.add_metric([], s["uptime_s"])
        yield up
        build = GaugeMetricFamily(f"{NS}_build_info", "the daemon's release (1)", labels=["version", "status_version"])
        build.add_metric([s["package_version"], str(s["status_version"])], 1.0)
        yield build
        for key, name, doc in (("frame_interval_s", "frame_interval_seconds", "seconds between a plant's frames "
                                "(the model's h, or --frame-interval)"),
                               ("deadline_s", "deadline_seconds", "seconds from a measurement's arrival within which "
                                "its estimate is due (--deadline)")):
            g = GaugeMetricFamily(f"{NS}_{name}", doc)
            g.add_metric([], s[key])
            yield g

    def _cluster(self, s):
        c = s["cluster"]
        for key, name, doc in (("members", "cluster_members", "live members of the cluster"),
                               ("owned", "cluster_owned_plants", "plants this member serves"),
                               ("standby", "cluster_standby_plants", "plants this member keeps a standby record of")):
            g = GaugeMetricFamily(f"{NS}_{name}", doc)
            g.add_metric([], len(c[key]) if isinstance(c[key], list) else c[key])
            yield g
        hangs = self._counter("cluster_hangs", "times this member found itself stopped past the lease")
        hangs.add_metric([], c["hangs"])
        yield hangs
        cold = self._counter("cluster_takeovers_cold_member", "takeovers without a standby record (the member's)")
        cold.add_metric([], s["takeovers_cold"])
        yield cold


def beyond_loopback(host: str) -> bool:
    """An address other machines may reach (0.0.0.0 among them): the daemon warns at start."""
    return host != "localhost" and not ipaddress.ip_address(host).is_loopback


class _Handler(WSGIRequestHandler):
    timeout = HTTP_TIMEOUT_S  # the socket's: a request that trickles in is dropped, its thread freed

    def log_message(self, *args):  # no line per scrape on stderr
        pass


class _Server(ThreadingMixIn, WSGIServer):
    """prometheus_client's threading WSGI server, with a bound on the request threads."""

    daemon_threads = True

    def __init__(self, *args, **kwargs):
        self.slots = threading.BoundedSemaphore(MAX_CONNECTIONS)
        self.refused = self.errors = 0
        super().__init__(*args, **kwargs)

    def process_request(self, request, client_address):
        if not self.slots.acquire(blocking=False):
            self.refused += 1
            self.shutdown_request(request)
            return
        super().process_request(request, client_address)

    def handle_error(self, request, client_address):
        self.errors += 1  # a timed-out or broken request: dropped, no traceback on stderr

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.slots.release()


class MetricsServer:
    """The scrape endpoint of one daemon: `MetricsServer(daemon, "127.0.0.1:9464").close()`."""

    def __init__(self, daemon, address: str, plant_limit: int = PLANT_LIMIT):
        self.host, self.port = parse_address(address)
        if beyond_loopback(self.host):
            log.warning("--metrics %s: the metrics listen beyond this machine (%s is not a loopback address); "
                        "every host that reaches it can read the fleet's status", address, self.host)
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(DaemonCollector(daemon, plant_limit))
        ProcessCollector(registry=self.registry)

        class Server(_Server):
            address_family = socket.AF_INET6 if ":" in self.host else socket.AF_INET

        try:
            self.server = make_server(self.host, self.port, make_wsgi_app(self.registry), Server, handler_class=_Handler)
        except OSError as e:
            raise ValueError(f"--metrics {address}: cannot listen there ({e.strerror or e})") from None
        self.thread = threading.Thread(target=self.server.serve_forever, name="metrics", daemon=True)
        self.thread.start()
        self.port = self.server.server_port
        self._closed = threading.Event()

    def close(self) -> None:
        if not self._closed.is_set():
            self._closed.set()
            self.server.shutdown()
            self.server.server_close()
