"""Several daemons sharing the plants of one prefix (`edge-observer run --cluster`).

Membership: every member declares a zenoh liveliness token `<prefix>/@cluster/<id>` and
watches the others' (zenoh drops a token when its session closes or its process dies).
Ownership: rendezvous (highest-random-weight) hashing of the plant id over the live
members; the second-ranked member is the plant's standby.  Every member computes the same
ranking from the same member set, so nothing is negotiated.

Warm takeover (chosen over zenoh's advanced publisher cache, which would need the sensors
to publish through it): the standby of a plant keeps what a new owner needs, from the
plain puts it already receives: the plant's latest published estimate (raw bytes) and the
measurement frames since (raw bytes, at most `frames` of them).  When it becomes the owner
it starts the plant's observer from that estimate and replays the frames the old owner
did not answer.  Cost per standby plant: one estimate payload (28 + 4 nx S bytes) and the
frames buffered since it; per frame: a deque append, an 8-byte header read, no decoding.
A member that knows nothing of a plant starts it cold, from the model's initial estimate.

`Membership` and `StandbyRecord` are the decisions and the data; `ClusterSeat` routes frames
and computes the moves; `ClusterMember` wires them into a daemon (its subscriptions, its
channels, its token).
"""
from __future__ import annotations

import collections
import hashlib
import logging
import threading
import time

import numpy as np

from edge_runtime.protocol import decode_frame, encode_frame, frame_seq

log = logging.getLogger("edge-observer")


def hrw_score(member: str, plant: str) -> int:
    """The rendezvous weight of (member, plant): stable across processes and hosts."""
    return int.from_bytes(hashlib.blake2b(f"{member}\0{plant}".encode(), digest_size=8).digest(), "big")


class Membership:
    """The live members and each plant's (owner, standby) under them."""

    def __init__(self, self_id: str):
        self.self_id = self_id
        self.others: set[str] = set()
        self.lock = threading.Lock()
        self._ranks: dict[str, tuple[str, str | None]] = {}

    def members(self) -> list[str]:
        with self.lock:
            return sorted(self.others | {self.self_id})

    def update(self, member: str, alive: bool) -> bool:
        """True when the member set changed."""
        if member == self.self_id:
            return False
        with self.lock:
            before = len(self.others)
            (self.others.add if alive else self.others.discard)(member)
            changed = len(self.others) != before
            if changed:
                self._ranks = {}
            return changed

    def roles(self, plant: str) -> tuple[str, str | None]:
        """(owner, standby) of a plant; standby None with one member."""
        ranks = self._ranks.get(plant)
        if ranks is None:
            with self.lock:  # the member set and the cache that belongs to it, together
                members, cache = self.others | {self.self_id}, self._ranks
            ordered = sorted(members, key=lambda m: hrw_score(m, plant), reverse=True)
            ranks = cache[plant] = (ordered[0], ordered[1] if len(ordered) > 1 else None)
        return ranks

    def role(self, plant: str) -> str:
        """'owner', 'standby' or 'none' for this member."""
        owner, standby = self.roles(plant)
        return "owner" if owner == self.self_id else "standby" if standby == self.self_id else "none"


class StandbyRecord:
    """What a standby keeps of one plant: the latest estimate and the frames after it."""

    def __init__(self, frames: int):
        self.estimate: bytes | None = None
        self.frames: collections.deque = collections.deque(maxlen=frames)  # (seq, payload, arrival, index)
        self.seen = 0  # measurement frames seen since the record began or the plant's last reset
        self.estimate_index: int | None = None  # the plant's frame count at the estimate
        self.lock = threading.Lock()

    def frame(self, payload: bytes, arrival: float) -> None:
        with self.lock:
            self.seen += 1
            self.frames.append((frame_seq(payload), payload, arrival, self.seen))

    def published(self, payload: bytes) -> None:
        seq = frame_seq(payload)
        with self.lock:
            self.estimate = payload
            self.estimate_index = self.seen
            while self.frames and self.frames[0][0] <= seq:
                self.estimate_index = self.frames.popleft()[3]

    def reset(self) -> None:
        with self.lock:
            self.estimate, self.estimate_index, self.seen = None, None, 0
            self.frames.clear()

    def take(self) -> tuple[bytes | None, int | None, list]:
        """(estimate payload or None, the frame count at it, [(payload, arrival)] after it)."""
        with self.lock:
            return self.estimate, self.estimate_index, [(p, a) for _, p, a, _ in self.frames]


class ClusterSeat:
    """One daemon's seat in the cluster: routes each incoming frame (serve, keep as standby,
    ignore) and moves plants when the member set changes.  `serving` turns on when the
    daemon has declared its token (after a warm-up in which it only keeps standby records,
    so that a joining member takes its plants over warm)."""

    def __init__(self, self_id: str, frames: int):
        self.membership = Membership(self_id)
        self.frames = frames
        self.records: dict[str, StandbyRecord] = {}
        self.serving = False

    def route(self, plant: str) -> str:
        """'serve' (this daemon owns the plant), 'keep' (its standby, or its owner-to-be while
        warming up) or 'ignore'."""
        role = self.membership.role(plant)
        if role == "owner" and self.serving:
            return "serve"
        return "keep" if role != "none" else "ignore"

    def record(self, plant: str) -> StandbyRecord:
        rec = self.records.get(plant)
        if rec is None:
            rec = self.records.setdefault(plant, StandbyRecord(self.frames))
        return rec

    def moves(self, owned: list[str]) -> tuple[list[str], list[tuple[str, StandbyRecord]]]:
        """After a membership change: (owned plants this daemon gives up, [(plant, record)]
        it takes over).  Records of plants it no longer keeps are dropped."""
        give_up = [p for p in owned if self.route(p) != "serve"]
        take = []
        for plant, rec in list(self.records.items()):
            r = self.route(plant)
            if r == "serve":
                take.append((plant, self.records.pop(plant)))
            elif r == "ignore":
                self.records.pop(plant, None)
        return give_up, take

    def status(self, owned: int) -> dict:
        return {"members": self.membership.members(), "owned": owned, "standby": len(self.records),
                "serving": self.serving}


class ClusterMember:
    """The daemon's side of `--cluster`: its subscriptions to the estimates and the members'
    tokens, the routing of its incoming frames, and the moves of plants between members."""

    def __init__(self, daemon):
        self.daemon = daemon
        self.seat = ClusterSeat(daemon.id, daemon.config.queue_limit)
        self.token = None

    def owns(self, plant: str) -> bool:
        return self.seat.route(plant) == "serve"

    def admit(self, plant: str, payload: bytes, arrival: float) -> bool:
        """A measurement frame: True when this daemon serves the plant; a standby keeps it."""
        route = self.seat.route(plant)
        if route == "keep":
            self.seat.record(plant).frame(payload, arrival)
        elif route == "ignore":
            self.daemon.counters["not_owned"] += 1
        return route == "serve"

    def admit_reset(self, plant: str) -> bool:
        route = self.seat.route(plant)
        if route == "keep":
            self.seat.record(plant).reset()
        return route == "serve"

    def _on_estimate(self, sample):
        """A standby keeps the latest estimate of the plants it may take over."""
        try:
            plant, _ = self.daemon.keys.plant_of(str(sample.key_expr), "estimate")
            if plant is not None and self.seat.route(plant) == "keep":
                self.seat.record(plant).published(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - zenoh only logs what a callback raises
            log.exception("estimate handler failed")

    def _on_member(self, sample):
        import zenoh

        try:
            member = str(sample.key_expr).rsplit("/", 1)[-1]
            alive = sample.kind == zenoh.SampleKind.PUT
            if self.seat.membership.update(member, alive):
                log.info("cluster: member %s %s; members %s", member, "joined" if alive else "left",
                         self.seat.membership.members())
                self.rebalance()
        except Exception:  # noqa: BLE001
            log.exception("membership handler failed")

    def rebalance(self) -> None:
        """Give up the plants another member owns now (keeping a standby record where this
        daemon is their standby) and take over, warm, the plants this daemon owns now."""
        d = self.daemon
        with d.lock:
            give_up, take = self.seat.moves(list(d.channels))
            for plant in give_up:
                ch = d.channels.pop(plant)
                ch.closed = True
                if self.seat.route(plant) == "keep" and ch.last_estimate is not None:
                    seq, t, est = ch.last_estimate
                    rec = self.seat.record(plant)
                    rec.published(encode_frame(seq, t, est))
                    rec.estimate_index = ch.observer.frame
        for plant, rec in take:
            self._take_over(plant, rec)
        if give_up or take:
            log.info("cluster: gave up %d plants, took over %d; own %d", len(give_up), len(take), len(d.channels))

    def _take_over(self, plant: str, rec: StandbyRecord) -> None:
        d = self.daemon
        estimate, index, frames = rec.take()
        ch = d.channel(plant)
        if ch is None:
            return
        if estimate is not None:
            f = decode_frame(estimate)
            if f.values.size == ch.observer.state.size and np.all(np.isfinite(f.values)):
                ch.warm_start(f.values, f.seq, f.t, index or 0)
        else:
            d.counters["takeovers_cold"] += 1
        queued = False
        for payload, arrival in frames:
            queued = ch.offer(payload, arrival) or queued
        if queued:
            d.schedule(ch)

    def join(self) -> None:
        """Watch the members and the estimates first (standby records only), then declare the
        membership token and start serving: a joining member takes its plants over warm."""
        d = self.daemon
        d._subs.append(d.session.declare_subscriber(d.keys.subscription(None, "estimate"), self._on_estimate))
        d._subs.append(d.session.liveliness().declare_subscriber(d.keys.member(None), self._on_member, history=True))
        warmup = d.config.cluster_warmup
        time.sleep(1.5 * d.info.h if warmup is None else warmup)
        self.token = d.session.liveliness().declare_token(d.keys.member(d.id))
        self.seat.serving = True
        self.rebalance()
        log.info("cluster: serving as %s; members %s", d.id, self.seat.membership.members())

    def leave(self) -> None:
        if self.token is not None:
            self.token.undeclare()

    def status(self, owned: int) -> dict:
        return {"cluster": self.seat.status(owned), "not_owned_frames": self.daemon.counters["not_owned"],
                "takeovers_cold": self.daemon.counters["takeovers_cold"]}
