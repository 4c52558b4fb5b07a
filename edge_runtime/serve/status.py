"""The daemon's status, its one builder: the dict the `<prefix>/@status/<id>` queryable answers
(as JSON) and `--metrics` reads (edge_runtime.operations.prometheus), so the two agree by construction.

Built from any thread: the channel table is copied under its lock, each plant's status
(percentiles) is built outside it, so a status read never holds up a frame.
"""
from __future__ import annotations

import time

from sim import __version__

# the status schema's version (docs/daemon.md, "Status"): raised when a field changes meaning or
# goes; a new field alone does not raise it.  1: the schema of 0.4 and before (unversioned).
STATUS_VERSION = 2


def daemon_status(d) -> dict:
    channels = d.table.items()
    plants = {p: ch.status() for p, ch in channels}
    cfg, info, a = d.config, d.info, d.config.assurance
    worker = d.health.state(d.thread, d.stopping.is_set())
    return {"status_version": STATUS_VERSION, "package_version": __version__,
            "daemon": d.id, "uptime_s": round(time.time() - d.started, 3), "backend": cfg.backend,
            "health": worker["health"], "worker": worker, "sink_errors": dict(d.emitter.sink_errors),
            "model": {**info.identity(), "path": str(info.path), "window": info.window, "hop": cfg.hop,
                      "test_rel_l2": info.test_rel_l2},
            **d.swaps.status(),
            "frame_interval_s": d.frame_interval,
            "observer_step_s_total": round(d.step_seconds, 6), "observer_step_us_per_plant": d.step_us_per_plant,
            "histograms": {"latency_s": d.latency.snapshot(), "batch_size": d.batch_sizes.snapshot()},
            **d.table.status(), "plants": plants, "batch_cap": d.batch_cap(),
            "unknown_keys": d.counters["unknown_key"], "bad_plant_id": d.counters["bad_plant_id"],
            **(d.member.status(len(plants)) if d.member else {}),
            "shadow": cfg.shadow, "assurance": {"threshold": a.threshold, "frames": a.frames, "dwell": a.dwell,
                                                "warmup": a.warmup, "gate": a.gate, "gate_hold": a.gate_hold},
            # a sink with a status of its own (--control's) shows it under its name
            **{s.status_key: s.status() for s in d.emitter.sinks if getattr(s, "status_key", None)}}
