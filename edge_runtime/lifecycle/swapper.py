"""The model swaps of one daemon: a candidate that passed the gate (edge_runtime.lifecycle.gate)
becomes the worker's canary at its next round; the canary's decision promotes it (every plant
continues from its last estimate in the new slot) or rolls it back; each outcome, and every
refusal, is counted, logged and kept as `last_swap`.

Threads: `propose`, `refused`, `swap_model` and `on_admin_model` from any thread (each replaces
one reference or counts); `round` and what it calls on the worker only, between its rounds.
"""
from __future__ import annotations

import collections
import logging
import time

from edge_runtime.core import heap
from edge_runtime.lifecycle.gate import Canary
from edge_runtime.core.logs import fields

log = logging.getLogger("edge-observer")
OUTCOMES = ("promoted", "rolled_back", "refused")


class Swapper:
    """`Swapper(daemon)`: the daemon gives its config, its serving `slot` (read and, at a
    promotion, replaced), its channels (under its lock) and its `wake` event."""

    def __init__(self, daemon):
        self.daemon = daemon
        self.models = None  # a lifecycle.ModelDir, when attached (--model-dir)
        self.proposed = None  # (slot, source, probe error) waiting for the worker
        self.next_slot = None  # a plain swap (swap_model), applied at the worker's next round
        self.canary: Canary | None = None  # the worker's
        self.deadline = 0.0  # monotonic time by which the canary must have decided
        self.last: dict | None = None  # replaced whole, never mutated: any thread reads it
        self.generation = 1
        self.by_generation = collections.Counter()  # estimates published per generation (the worker's)
        self.counters = collections.Counter()  # swaps_<outcome>, admin_requests

    # --- any thread ------------------------------------------------------------------------
    def attach(self, models) -> None:
        """A `lifecycle.ModelDir` to take swaps from (before `start`: it adds the admin key)."""
        self.models = models

    def propose(self, slot, source: str, probe_error: float | None = None) -> None:
        """A candidate that passed the gate: the worker runs its canary from its next round on."""
        cfg = self.daemon.config
        self.proposed = (slot, source, probe_error)
        log.info("candidate %s (from %s, probe error %s): canary on up to %d plants for %d frames each",
                 slot.info.path.name, source, "n/a" if probe_error is None else f"{probe_error:.3g}",
                 cfg.canary_plants, cfg.canary_frames, extra=fields("candidate"))
        self.daemon.wake.set()

    def swap_model(self, slot) -> None:
        """Serve `slot` from the worker's next round on, without a canary."""
        self.next_slot = slot
        self.daemon.wake.set()

    def busy(self) -> bool:
        return self.proposed is not None or self.canary is not None

    def refused(self, name: str, source: str, reason: str) -> None:
        """A candidate the gate refused: counted, logged, in the status."""
        self._outcome("refused", name, source, reason)

    def on_admin_model(self, key: str, payload: bytes) -> None:
        """`<prefix>/@admin/<id>/model`: a file name in --model-dir (who may put here is the
        access-control config's to say: the `admin` role)."""
        self.counters["admin_requests"] += 1
        if self.models is not None:
            self.models.request(bytes(payload[:256]).decode("utf-8", "replace").strip())

    def status(self) -> dict:
        canary, by_gen = self.canary, dict(self.by_generation)
        return {"generation": self.generation, "candidate": self._candidate_status(canary), "last_swap": self.last,
                "estimates_by_generation": {str(g): n for g, n in by_gen.items()},
                "swaps": {k: self.counters[f"swaps_{k}"] for k in OUTCOMES},
                "admin_requests": self.counters["admin_requests"]}

    def _candidate_status(self, canary) -> dict | None:
        if canary is not None:
            return {"state": "canary", **canary.status()}
        proposed = self.proposed
        if proposed is not None:
            info = proposed[0].info
            return {"state": "proposed", "name": info.path.stem, "sha256": info.sha256, "source": proposed[1],
                    "probe_error": proposed[2]}
        return None

    def _outcome(self, outcome: str, name: str, source: str, reason: str) -> None:
        self.counters[f"swaps_{outcome}"] += 1
        self.last = {"outcome": outcome, "candidate": name, "source": source, "reason": reason,
                     "at": round(time.time(), 3), "generation": self.generation}
        (log.info if outcome == "promoted" else log.warning)("model swap %s: %s (%s): %s", outcome.replace("_", " "),
                                                             name, source, reason, extra=fields(f"swap_{outcome}"))

    # --- the worker --------------------------------------------------------------------------
    def round(self) -> None:
        """At a round's start: a plain swap, then a proposed canary started, a decided or stale
        one ended.  A canary that raises is rolled back, never a dead worker."""
        if self.next_slot is not None:
            slot, self.next_slot = self.next_slot, None
            self._apply(slot)
        if self.canary is None and self.proposed is None:
            return
        try:
            self._canary_round()
        except Exception as e:  # (logged) a failing canary is a rolled-back candidate
            canary, self.canary, self.proposed = self.canary, None, None
            if canary is not None:
                log.exception("the canary failed", extra=fields("canary_failed"))
                self._outcome("rolled_back", canary.slot.info.path.name, canary.source,
                              f"the canary failed: {type(e).__name__}: {str(e)[:160]}")

    def _canary_round(self) -> None:
        d, cfg = self.daemon, self.daemon.config
        if self.proposed is not None:
            slot, source, _ = self.proposed
            self.proposed = None
            self.canary = Canary(slot, d.slot, cfg.canary_frames, cfg.canary_margin, cfg.canary_plants, source)
            self.deadline = time.monotonic() + max(30.0, 20 * cfg.canary_frames * d.info.h)
        canary = self.canary
        decided = canary.decision()
        if decided is None and time.monotonic() > self.deadline:
            decided = (False, f"timed out: {canary.judged} frames judged on {len(canary.plants)} plants")
        if decided is None:
            return
        self.canary = None
        promote, reason = decided
        if promote:
            self._apply(canary.slot)
        elif self.models is not None:  # a restart must not serve what the canary rolled back
            self.models.rolled_back(canary.slot.info, reason)
        self._outcome("promoted" if promote else "rolled_back", canary.slot.info.path.name, canary.source, reason)

    def _apply(self, slot) -> None:
        """Between rounds: every plant continues from its last estimate in `slot`."""
        d = self.daemon
        with d.lock:
            channels = d.table.values()
            d.slot = slot
        for ch in channels:
            ch.observer = slot.continue_from(ch.observer)
        self.generation += 1
        log.info("serving %s from now on (generation %d)", slot.info.path.name, self.generation,
                 extra=fields("model_swapped"))
        heap.return_freed()  # the old session's pages back to the OS (edge_runtime.core.heap)
