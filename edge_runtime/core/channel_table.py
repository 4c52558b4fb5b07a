"""The daemon's plants: which ones it serves, and what happens at the edges of that set.

Admission: a frame of a new plant creates its `PlantChannel` (with the serving slot's observer
and shadow), or, at `--max-plants`, evicts the plant silent longest if it is stale, or is
refused: counted and listed as unserved (the last UNSERVED_IDS_KEPT ids).  Eviction: by
`--evict-after`, or to make room.  The counters of plants no longer served (evicted, given up)
are kept as `retired`, so the daemon-wide sums never go down; the plants closed are queued for
the worker to tell its sinks (`closed`).  The table is also the cluster's `ClusterHost`
(`owned`, `give_up`, `take_over`, `plausible`, `lock`).

Threads: any; everything under `lock` (re-entrant: a cluster rebalance creates and closes
channels under it).  Observers are never touched here (a takeover's warm start is queued for
the worker).
"""
from __future__ import annotations

import collections
import logging
import threading
import time

from edge_runtime.core.logs import fields
from edge_runtime.core.channel import CoeffRange, PlantChannel, WarmStart, counter_totals

UNSERVED_IDS_KEPT = 1024  # plant ids refused at the plant limit that the status lists (the count is exact)
log = logging.getLogger("edge-observer")


class ChannelTable:
    """`ChannelTable(config, slot, stale_after, bounds, schedule)`: `slot()` is the serving
    ModelSlot at the moment a channel is made; `schedule(ch)` queues a channel for the worker;
    `member` (set by the daemon with --cluster) decides which plants are this daemon's."""

    def __init__(self, config, slot, stale_after: float, bounds, schedule, deadline: float | None = None):
        self.config, self.slot, self.stale_after, self.bounds, self.schedule = config, slot, stale_after, bounds, schedule
        self.deadline = deadline
        self.channels: dict[str, PlantChannel] = {}
        self.lock = threading.RLock()
        self.member = None
        self.counters = collections.Counter()  # plants_refused_frames, unserved_ids_forgotten, evicted
        self.unserved: collections.OrderedDict[str, None] = collections.OrderedDict()  # ids refused at the limit
        self.evictable: list[PlantChannel] = []  # stale plants at the last tick, longest silent last
        self.retired = collections.Counter()
        self.closed: collections.deque[str] = collections.deque()  # plants no longer served, for the sinks

    def values(self) -> list[PlantChannel]:
        with self.lock:
            return list(self.channels.values())

    def items(self) -> list[tuple[str, PlantChannel]]:
        with self.lock:
            return list(self.channels.items())

    def get(self, plant: str) -> PlantChannel | None:
        return self.channels.get(plant)

    def channel(self, plant: str) -> PlantChannel | None:
        """The plant's channel, made if it is new and there is room; None when refused."""
        with self.lock:
            ch = self.channels.get(plant)
            if ch is None:
                if self.member is not None and not self.member.owns(plant):
                    return None  # the member set changed since the frame was routed: not ours now
                if len(self.channels) >= self.config.max_plants and not self._evict_for(plant):
                    self._refuse(plant)
                    return None
                ch = self._new_channel(plant)
            return ch

    def _new_channel(self, plant: str) -> PlantChannel:
        """(under self.lock)"""
        slot = self.slot()
        coeffs = CoeffRange(slot.info.nx, slot.info.coeff_names, slot.coeff_ranges()) if slot.info.coeff_names else None
        ch = self.channels[plant] = PlantChannel(plant, slot.observer(), slot.info.frame_width,
                                                 self.config.queue_limit, slot.shadow(), self.stale_after, self.bounds,
                                                 coeffs, self.deadline, self.config.late_threshold)
        self.unserved.pop(plant, None)
        log.info("new plant %r", plant, extra=fields("plant_new", plant))
        return ch

    def _refuse(self, plant: str) -> None:
        """(under self.lock) A plant over the limit: counted, listed in the status (unserved)."""
        self.counters["plants_refused_frames"] += 1
        self.unserved[plant] = None
        self.unserved.move_to_end(plant)
        if len(self.unserved) > UNSERVED_IDS_KEPT:
            self.unserved.popitem(last=False)
            self.counters["unserved_ids_forgotten"] += 1
        n = self.counters["plants_refused_frames"]
        if n == 1 or n % 1000 == 0:
            log.warning("plant limit %d reached: refusing plant %r (%d frames refused so far)",
                        self.config.max_plants, plant, n,
                        extra=fields("plant_refused", plant, {"plants_refused_frames": n}))

    def _evict_for(self, plant: str) -> bool:
        """(under self.lock) At the plant limit: drop the plant silent longest, if it is stale
        (silent for the stale time; a plant that never sent a valid frame counts from its
        first), to make room for `plant`."""
        now = time.monotonic()
        while self.evictable:  # stale plants, longest silent last, as the last tick found them (no scan per frame)
            victim = self.evictable.pop()
            if self.channels.get(victim.plant) is victim and victim.silent_for(now) > self.stale_after:
                self._evict(victim, f"to make room for plant {plant!r}")
                return True
        return False

    def _evict(self, ch: PlantChannel, why: str) -> None:
        """(under self.lock)"""
        del self.channels[ch.plant]
        ch.closed = True
        self.closed.append(ch.plant)
        self.retired.update(counter_totals(ch.status()))
        self.counters["evicted"] += 1
        log.info("plant %r evicted after %.1f s of silence (%s); %d evicted so far", ch.plant,
                 ch.silent_for(time.monotonic()), why, self.counters["evicted"],
                 extra=fields("plant_evicted", ch.plant, {"evicted": self.counters["evicted"]}))

    def drop(self, ch: PlantChannel, why: str) -> None:
        """Evict `ch` now if it is still the plant's channel (a channel that cannot restart)."""
        with self.lock:
            if self.channels.get(ch.plant) is ch:
                self._evict(ch, why)

    def tick(self, now: float, channels: list[PlantChannel]) -> None:
        """(the worker's clock) Which plants are stale, in order of silence; --evict-after."""
        stale = sorted((c for c in channels if c.silent_for(now) > self.stale_after), key=lambda c: c.silent_for(now))
        with self.lock:
            self.evictable = stale
        evict_after = self.config.evict_after
        if evict_after is not None:
            with self.lock:
                for ch in [c for c in self.channels.values() if c.silent_for(now) > self.stale_after + evict_after]:
                    self._evict(ch, f"--evict-after {evict_after:g}")

    def status(self) -> dict:
        with self.lock:
            return {"retired": dict(self.retired), "plants_refused_frames": self.counters["plants_refused_frames"],
                    "plants_unserved": len(self.unserved), "unserved": list(self.unserved)[-20:],
                    "evicted": self.counters["evicted"], "stale_after_s": self.stale_after, "deadline_s": self.deadline,
                    "late_threshold": self.config.late_threshold}

    # --- the narrow face a ClusterMember uses (cluster.ClusterHost) ---------------------------
    def owned(self) -> list[str]:
        with self.lock:
            return list(self.channels)

    def give_up(self, plant: str):
        """Stop serving `plant` (another member owns it now): (seq, t, estimate, frame) of its
        last published estimate, or None."""
        with self.lock:
            ch = self.channels.pop(plant, None)
            if ch is None:
                return None
            ch.closed = True
            self.closed.append(plant)
            self.retired.update(counter_totals(ch.status()))
            if ch.last_estimate is None:
                return None
            seq, t, est = ch.last_estimate
            return seq, t, est, ch.published_frame

    def take_over(self, plant: str, item: WarmStart) -> bool:
        """Serve `plant` from a takeover.  The channel is created (or found) and the WarmStart
        queued ahead of its frames in one step under the lock, so no frame can start the
        plant cold in between; the worker applies it (it alone touches observers)."""
        with self.lock:
            ch = self.channels.get(plant)
            if ch is None:
                if len(self.channels) >= self.config.max_plants and not self._evict_for(plant):
                    self._refuse(plant)
                    return False
                ch = self._new_channel(plant)
            ready = ch.offer_warm_start(item)
        if ready:
            self.schedule(ch)
        return True

    def plausible(self, values) -> bool:
        """A state frame's values: finite and within the benchmark's bounds."""
        info = self.slot().info
        return values.size == info.nx * info.states and self.bounds.state_ok(values.reshape(info.nx, info.states))
