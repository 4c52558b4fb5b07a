"""What `edge-observer run` decides, checked in one place: `DaemonConfig` (a bad value raises
ValueError naming the field and its flag, so the API and the CLI refuse the same things) and
`LIMITS`, every numeric setting's range, which the CLI's flag types are built from."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from edge_runtime.core.assurance import AssuranceConfig
from edge_runtime.wire.keys import check_id, check_prefix
from edge_runtime.core.model import ModelInfo
from edge_runtime.core.observers import anchor_problem, benchmark_problem
from edge_runtime.core.slot import ModelSlot

BACKENDS = ("onnx", "classical", "neural-gains")

STALE_MIN_S = 2.0  # the default `stale` time is 10 frame intervals, never less than this
DAY_S = 86400.0
# every numeric setting's range, its one home (issue 34): DaemonConfig checks these, the CLI's
# flag types are built from them.  Upper bounds where a larger value makes no sense (a frame
# interval of 1e305 s overflowed the batch cap; a 1e30 queue is no limit); (low, high, kind)
LIMITS = {
    "hop": (1, 100_000, int), "threads": (1, 256, int), "max_plants": (1, 1_000_000, int),
    "queue_limit": (1, 100_000, int), "max_batch": (1, 100_000, int), "canary_frames": (1, 1_000_000, int),
    "canary_plants": (1, 100_000, int),
    "log_every": (0, DAY_S, float), "stale_after": (0, 30 * DAY_S, float), "frame_interval": (0, 3600.0, float),
    "evict_after": (0, 30 * DAY_S, float), "cluster_warmup": (0, 3600.0, float), "lease_s": (0, 3600.0, float),
    "canary_margin": (0, 100.0, float), "deadline": (0, 3600.0, float), "late_threshold": (0, 1.0, float),
}
ASSURANCE_FRAMES_MAX = 1_000_000  # --fallback-frames, --fallback-dwell, --monitor-warmup, --gate-hold
RATIO_MAX = 1e9  # --fallback-threshold, --innovation-gate (relative divergences)


@dataclass
class DaemonConfig:
    """What `edge-observer run` decides.  Checked here (`__post_init__`), so the API and the
    CLI refuse the same things: a bad value raises ValueError naming the field and its flag."""

    prefix: str = "edge-observer"
    plants: list[str] = field(default_factory=list)  # serve only these (default: any valid id)
    backend: str = "onnx"  # or "classical", "neural-gains" (parameter-varying plants)
    gains: str | None = None  # neural-gains: the gains model (default: <benchmark>-gains)
    anchor: bool = False  # onnx: a road model's steps anchored at each road's equilibrium (--anchor)
    hop: int | None = None  # feed-forward release step (default: the window)
    threads: int = 1  # onnxruntime intra-op threads
    max_plants: int = 64
    queue_limit: int = 64  # items that may wait per plant
    max_batch: int = 256  # plants per onnxruntime call: bounds how long one call holds the worker
    # seconds between a plant's frames on the wire (default: the model's h, real time); a plant
    # whose dimensionless dynamics run slower (a fleet on a 10 Hz field bus) sends less often,
    # and the worker may then batch more plants into one call (it keeps a call under half of it)
    frame_interval: float | None = None
    daemon_id: str | None = None
    log_every: float = 5.0  # seconds between counter log lines
    shadow: bool = False  # run the PDE observer beside the neural one (run-time assurance)
    assurance: AssuranceConfig = field(default_factory=AssuranceConfig)
    # seconds without an accepted frame: `stale` (default: 10 frame intervals, at least
    # STALE_MIN_S: rd-exp's 10 intervals are 12.5 ms, shorter than a GC pause or a reconnect)
    stale_after: float | None = None
    evict_after: float | None = None  # seconds stale before a plant is dropped (default: only when its slot is needed)
    cluster: bool = False  # share the prefix's plants with the other --cluster daemons on the network
    cluster_warmup: float | None = None  # seconds of standby-only watching before joining (default 1.5 frame intervals)
    # zenoh's transport lease (-c key transport/link/tx/lease, in ms there): how long the others
    # wait before they take a hung member's plants over; a member whose clock jumps past it rejoins
    lease_s: float = 10.0
    # the canary of a model swap (edge_runtime.lifecycle.gate): frames per sampled plant before the
    # decision, the margin a candidate's divergence may exceed the serving model's by, the sample
    canary_frames: int = 200
    canary_margin: float = 0.1
    canary_plants: int = 64
    # timing assurance (issue 36): seconds from a measurement's arrival within which its estimate
    # is due (default: the frame interval), and the share of late estimates over a second above
    # which a plant's health is `late`
    deadline: float | None = None
    late_threshold: float = 0.1
    # step a frame on the transport's thread when the worker is idle and no other plant waits
    # (Daemon.schedule); off (--no-inline): every frame goes through the worker thread
    inline: bool = True

    def __post_init__(self):
        def bad(name, flag, why):
            raise ValueError(f"{name} ({flag}) {why}")

        def whole(name, flag, low=None, high=None, optional=False):
            v = getattr(self, name)
            if v is None and optional:
                return
            low, high = low if low is not None else LIMITS[name][0], high if high is not None else LIMITS[name][1]
            if isinstance(v, bool) or not isinstance(v, int) or v < low or v > high:
                bad(name, flag, f"must be a whole number in [{low}, {high}], got {v!r}")

        def positive(name, flag, optional=True, zero=False):
            v = getattr(self, name)
            if v is None and optional:
                return
            high = LIMITS[name][1]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or \
                    (v == 0 and not zero) or v > high:
                bad(name, flag, f"must be a finite number {'>= 0' if zero else '> 0'} and <= {high:g}, got {v!r}")

        check_prefix(self.prefix)
        self.plants = [check_id(p, "plant id (--plant)") for p in self.plants]
        if self.daemon_id is not None:
            check_id(self.daemon_id, "daemon id (--id)")
        if self.backend not in BACKENDS:
            bad("backend", "--backend", f"must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        whole("hop", "--hop", optional=True)
        whole("threads", "--threads")
        whole("max_plants", "--max-plants")
        whole("queue_limit", "--queue")
        whole("max_batch", "--max-batch")
        positive("log_every", "--log-every", optional=False)
        positive("stale_after", "--stale-after")
        positive("frame_interval", "--frame-interval")
        positive("evict_after", "--evict-after")
        positive("cluster_warmup", "--cluster-warmup", zero=True)
        positive("lease_s", "-c transport/link/tx/lease", optional=False)
        whole("canary_frames", "--canary-frames")
        whole("canary_plants", "--canary-plants")
        positive("canary_margin", "--canary-margin", optional=False, zero=True)
        positive("deadline", "--deadline")
        positive("late_threshold", "--late-threshold", optional=False, zero=True)
        a = self.assurance
        if a.threshold is not None and not (math.isfinite(a.threshold) and 0 < a.threshold <= RATIO_MAX):
            bad("assurance.threshold", "--fallback-threshold", f"must be a finite number > 0, got {a.threshold!r}")
        if a.gate is not None and not (math.isfinite(a.gate) and 0 < a.gate <= RATIO_MAX):
            bad("assurance.gate", "--innovation-gate", f"must be a finite number > 0, got {a.gate!r}")
        for name, flag, low in (("frames", "--fallback-frames", 1), ("dwell", "--fallback-dwell", 1),
                                ("warmup", "--monitor-warmup", 0), ("gate_hold", "--gate-hold", 1)):
            v = getattr(a, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low or v > ASSURANCE_FRAMES_MAX:
                bad(f"assurance.{name}", flag, f"must be a whole number in [{low}, {ASSURANCE_FRAMES_MAX}], got {v!r}")
        if a.threshold is not None and not self.shadow:
            raise ValueError("--fallback-threshold needs --shadow")
        if a.gate is not None and not self.shadow:
            raise ValueError("--innovation-gate compares each measurement with the PDE observer's prediction: it needs --shadow")
        if self.cluster_warmup is not None and not self.cluster:
            raise ValueError("--cluster-warmup needs --cluster")
        if self.cluster and self.plants:
            raise ValueError("--cluster shares every plant of the prefix: not with --plant")
        if self.gains is not None and self.backend != "neural-gains":
            raise ValueError("--gains names the gains model of --backend neural-gains")
        if self.shadow and self.backend == "classical":
            raise ValueError("--shadow runs the classical observer beside a neural one: not with --backend classical")

    # the run flags whose DaemonConfig field is spelled otherwise (every other field is its flag's dest)
    RENAMED = {"plants": "plant", "queue_limit": "queue", "daemon_id": "id"}
    # the run flags of AssuranceConfig's fields
    ASSURANCE_FLAGS = {"threshold": "fallback_threshold", "frames": "fallback_frames", "dwell": "fallback_dwell",
                       "warmup": "monitor_warmup", "gate": "innovation_gate", "gate_hold": "gate_hold"}

    @classmethod
    def from_args(cls, args, lease_s: float = 10.0) -> "DaemonConfig":
        """The configuration of `edge-observer run`'s parsed flags (the command line and the
        --config file alike): each field from its flag, checked here (`__post_init__`)."""

        values = {}
        for f in dataclasses.fields(cls):
            if f.name == "assurance":
                values["assurance"] = AssuranceConfig(**{k: getattr(args, v) for k, v in cls.ASSURANCE_FLAGS.items()})
            elif f.name == "lease_s":
                values["lease_s"] = lease_s  # zenoh's own setting (-c transport/link/tx/lease)
            else:
                values[f.name] = getattr(args, cls.RENAMED.get(f.name, f.name))
        return cls(**values)

    def check_model(self, info: ModelInfo) -> None:
        """What this configuration cannot do with this model (ValueError, one line): checked by
        the daemon and by `run --print-config`, before any socket."""
        if self.backend in ("classical", "neural-gains") or self.shadow:
            problem = benchmark_problem(info)
            if problem:
                raise ValueError(f"{'--backend classical' if self.backend == 'classical' else '--shadow'} needs "
                                 f"the PDE observer, and {problem}")
        if info.kind == "recurrent" and self.hop is not None:
            raise ValueError("--hop applies to feed-forward models only")
        if info.window is not None and self.hop is not None and self.hop > info.window:
            raise ValueError(f"--hop must be in 1..{info.window} for this model, got {self.hop}")
        if self.backend == "neural-gains":
            ModelSlot.check_gains(info, self.gains)
        if self.anchor:
            problem = anchor_problem(info, self.backend)
            if problem:
                raise ValueError(f"--anchor: {problem}")


