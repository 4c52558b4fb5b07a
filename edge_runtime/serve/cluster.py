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
import math
import threading
import time
from typing import Protocol


from edge_runtime.core.channel import WarmStart
from edge_runtime.wire.protocol import FrameError, decode_frame, encode_frame, frame_seq, frame_values_unchecked

log = logging.getLogger("edge-observer")


def hrw_score(member: str, plant: str) -> int:
    """The rendezvous weight of (member, plant): stable across processes and hosts."""
    return int.from_bytes(hashlib.blake2b(f"{member}\0{plant}".encode(), digest_size=8).digest(), "big")


class Membership:
    """The live members and each plant's (owner, standby) under them.  The ranking cache
    holds at most `cache_limit` plants (cleared when full: a flood of unseen ids costs
    recomputation, never memory)."""

    def __init__(self, self_id: str, cache_limit: int = 65536):
        self.self_id, self.cache_limit = self_id, cache_limit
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
            ranks = (ordered[0], ordered[1] if len(ordered) > 1 else None)
            if len(cache) >= self.cache_limit:
                cache.clear()
            cache[plant] = ranks
        return ranks

    def role(self, plant: str) -> str:
        """'owner', 'standby' or 'none' for this member."""
        owner, standby = self.roles(plant)
        return "owner" if owner == self.self_id else "standby" if standby == self.self_id else "none"


STANDBY_MAX_FRAMES = 16384  # a record's frame buffer, at most (memory: ~200 bytes a frame, during an outage only)


class StandbyRecord:
    """What a standby keeps of one plant: the latest estimate and the frames after it.

    The frame buffer is sized to cover `cover_s` seconds at the plant's measured frame rate
    (the lease of a hung owner plus margin; at least `min_frames`, at most
    STANDBY_MAX_FRAMES).  A frame after the latest estimate that the buffer had to drop makes
    the record `overflowed`: a takeover from it would skip frames, so it is cold, and a gap.

    An estimate is taken only when it is plausible (`plausible(values)`: finite, within the
    benchmark's state bounds) and its seq is one of the measurement frames this record saw:
    anyone may put on an estimate key unless access control says otherwise."""

    def __init__(self, min_frames: int, cover_s: float = 15.0, plausible=None):
        self.estimate: bytes | None = None
        self.frames: collections.deque = collections.deque()  # (seq, payload, arrival, index)
        self.min_frames, self.cover_s, self.plausible = min_frames, cover_s, plausible
        self.seen = 0  # measurement frames seen since the record began or the plant's last reset
        self.seen_seqs: collections.deque = collections.deque()  # the latest seqs seen (bounded like frames)
        self.seen_set: set[int] = set()
        self.interval: float | None = None  # smoothed seconds between frames
        self.last_arrival: float | None = None
        self.estimate_index: int | None = None  # the plant's frame count at the estimate
        self.evicted_seq: int | None = None  # the newest seq after the estimate that the buffer dropped
        self.refused: collections.Counter = collections.Counter()  # estimates not taken, by reason
        self.lock = threading.Lock()

    def capacity(self) -> int:
        if self.interval is None or self.interval <= 0:
            return max(self.min_frames, 1)
        return int(min(STANDBY_MAX_FRAMES, max(self.min_frames, math.ceil(self.cover_s / self.interval))))

    def frame(self, payload: bytes, arrival: float) -> None:
        seq = frame_seq(payload)
        with self.lock:
            if self.last_arrival is not None:
                dt = max(arrival - self.last_arrival, 0.0)
                self.interval = dt if self.interval is None else 0.9 * self.interval + 0.1 * dt
            self.last_arrival = arrival
            self.seen += 1
            self.frames.append((seq, payload, arrival, self.seen))
            self.seen_seqs.append(seq)
            self.seen_set.add(seq)
            cap = self.capacity()
            while len(self.frames) > cap:
                self.evicted_seq = self.frames.popleft()[0]
            while len(self.seen_seqs) > cap:
                self.seen_set.discard(self.seen_seqs.popleft())

    def published(self, payload: bytes) -> bool:
        """An estimate put by the plant's owner (or by anyone): taken when plausible.  On the
        path of every estimate a standby sees, so it reads the header and the values only
        (the takeover decodes and checks the whole frame, checksum included)."""
        values = frame_values_unchecked(payload)
        if values is None:
            self.refused["malformed"] += 1
            return False
        seq = frame_seq(payload)
        with self.lock:
            if seq not in self.seen_set:
                self.refused["unseen_seq"] += 1
                return False
        if self.plausible is not None and not self.plausible(values):
            self.refused["implausible"] += 1
            return False
        self.own_estimate(payload, seq)
        return True

    def own_estimate(self, payload: bytes, seq: int, index: int | None = None) -> None:
        """This daemon's own last estimate (trusted), when it gives a plant up to a member
        whose standby it stays."""
        with self.lock:
            if self.estimate is not None and frame_seq(self.estimate) > seq:
                return  # an older estimate arriving late changes nothing
            self.estimate = payload
            self.estimate_index = self.seen if index is None else index
            while self.frames and self.frames[0][0] <= seq:
                self.estimate_index = self.frames.popleft()[3] if index is None else index
            if self.evicted_seq is not None and self.evicted_seq <= seq:
                self.evicted_seq = None

    def reset(self) -> None:
        with self.lock:
            self.estimate, self.estimate_index, self.seen, self.evicted_seq = None, None, 0, None
            self.frames.clear()

    @property
    def overflowed(self) -> bool:
        return self.evicted_seq is not None

    def take(self) -> tuple[bytes | None, int | None, list, bool]:
        """(estimate payload or None, the frame count at it, [(payload, arrival)] after it,
        whether frames after it were lost)."""
        with self.lock:
            return self.estimate, self.estimate_index, [(p, a) for _, p, a, _ in self.frames], self.overflowed


class ClusterSeat:
    """One daemon's seat in the cluster: routes each incoming frame (serve, keep as standby,
    ignore) and moves plants when the member set changes.  `serving` turns on when the
    daemon has declared its token (after a warm-up in which it only keeps standby records,
    so that a joining member takes its plants over warm).  At most `max_records` standby
    records (the daemon's plant limit): a record for a plant it could not serve is no use,
    and unseen ids must not grow memory (refusals counted)."""

    def __init__(self, self_id: str, frames: int, max_records: int = 64, cover_s: float = 15.0, plausible=None):
        self.membership = Membership(self_id, cache_limit=max(4 * max_records, 4096))
        self.frames, self.max_records, self.cover_s, self.plausible = frames, max_records, cover_s, plausible
        self.records: dict[str, StandbyRecord] = {}
        # the latest coefficient frame (raw) of every parameter-varying plant seen, whatever this
        # member's role: any member may own a plant after the next change, and a sensor sends
        # its coefficients once; bounded like the rank cache (the oldest plants drop first)
        self.coeffs: collections.OrderedDict[str, bytes] = collections.OrderedDict()
        self.coeffs_limit = max(4 * max_records, 4096)
        self.records_lock = threading.Lock()
        self.refused_records = 0
        self.serving = False

    def route(self, plant: str) -> str:
        """'serve' (this daemon owns the plant), 'keep' (its standby, or its owner-to-be while
        warming up) or 'ignore'."""
        role = self.membership.role(plant)
        if role == "owner" and self.serving:
            return "serve"
        return "keep" if role != "none" else "ignore"

    def record(self, plant: str, create: bool = True) -> StandbyRecord | None:
        """The plant's record (created when there is room); None when there is none."""
        rec = self.records.get(plant)
        if rec is None and create:
            with self.records_lock:
                rec = self.records.get(plant)
                if rec is None:
                    if len(self.records) >= self.max_records:
                        self.refused_records += 1
                        return None
                    rec = self.records[plant] = StandbyRecord(self.frames, self.cover_s, self.plausible)
        return rec

    def moves(self, owned: list[str]) -> tuple[list[str], list[tuple[str, StandbyRecord]]]:
        """After a membership change: (owned plants this daemon gives up, [(plant, record)]
        it takes over).  Records of plants it no longer keeps are dropped."""
        give_up = [p for p in owned if self.route(p) != "serve"]
        take = []
        with self.records_lock:
            for plant, rec in list(self.records.items()):
                r = self.route(plant)
                if r == "serve":
                    take.append((plant, self.records.pop(plant)))
                elif r == "ignore":
                    self.records.pop(plant, None)
        return give_up, take

    def status(self, owned: int) -> dict:
        refused = collections.Counter()
        for rec in list(self.records.values()):
            refused.update(rec.refused)
        return {"members": self.membership.members(), "owned": owned, "standby": len(self.records),
                "standby_refused": self.refused_records, "estimates_refused": dict(refused),
                "rank_cache": len(self.membership._ranks), "coeffs_kept": len(self.coeffs), "serving": self.serving}


class ClusterHost(Protocol):
    """What a `ClusterMember` needs of its daemon, and nothing more."""

    lock: threading.RLock  # frames are routed, and members change, under it

    def owned(self) -> list[str]: ...
    def give_up(self, plant: str): ...  # -> (seq, t, estimate, frame) of its last estimate, or None
    def take_over(self, plant: str, item: WarmStart) -> bool: ...
    def plausible(self, values) -> bool: ...


class ClusterMember:
    """The daemon's side of `--cluster`: its subscriptions to the estimates and the members'
    tokens, the routing of its incoming frames, and the moves of plants between members.

    It talks to its daemon only through `ClusterHost` (the plants it owns, giving one up,
    taking one over with a `WarmStart` that the daemon's worker applies: only the worker
    touches observers) and to the network through the transport.

    A hung host: a member whose clock jumped by more than the zenoh lease (SIGSTOP, a
    frozen VM) has been dropped by the others, who took its plants over.  It drops every
    plant and record it had (all stale), withdraws its token and joins again after a
    warm-up, taking its plants back warm from fresh records."""

    def __init__(self, host: ClusterHost, transport, keys, member_id: str, h: float, queue_limit: int = 64,
                 max_plants: int = 64, warmup: float | None = None, lease_s: float = 10.0):
        self.host, self.transport, self.keys, self.id = host, transport, keys, member_id
        self.warmup = 1.5 * h if warmup is None else warmup
        self.lease_s = lease_s
        self.seat = ClusterSeat(member_id, queue_limit, max_plants, cover_s=1.5 * lease_s + 1.0,
                                plausible=host.plausible)
        self.counters = collections.Counter()
        self.token = None
        self.declared: list = []
        self.stopping = threading.Event()
        self.last_tick = time.monotonic()
        self.hang_lock = threading.Lock()
        self.joining: threading.Thread | None = None

    def owns(self, plant: str) -> bool:
        return self.seat.route(plant) == "serve"

    def admit(self, plant: str, payload: bytes, arrival: float) -> bool:
        """A measurement frame: True when this daemon serves the plant; a standby keeps it.
        (Under the host's lock: a frame is routed either before a membership change, into
        the record a takeover then carries, or after it, behind the takeover.)"""
        route = self.seat.route(plant)
        if route == "keep":
            rec = self.seat.record(plant)
            if rec is not None:
                rec.frame(payload, arrival)
        elif route == "ignore":
            self.counters["not_owned"] += 1
        return route == "serve"

    def admit_coeffs(self, plant: str, payload: bytes) -> bool:
        """A coefficient frame: kept by every member (a takeover applies it first); True when
        this daemon serves the plant, whose channel takes it now."""
        with self.seat.records_lock:
            self.seat.coeffs.pop(plant, None)
            self.seat.coeffs[plant] = payload
            while len(self.seat.coeffs) > self.seat.coeffs_limit:
                self.seat.coeffs.popitem(last=False)
        return self.seat.route(plant) == "serve"

    def admit_reset(self, plant: str) -> bool:
        route = self.seat.route(plant)
        if route == "keep":
            rec = self.seat.record(plant, create=False)
            if rec is not None:
                rec.reset()
        return route == "serve"

    def _on_estimate(self, key: str, payload: bytes) -> None:
        """A standby keeps the latest estimate of the plants it may take over."""
        plant, _ = self.keys.plant_of(key, "estimate")
        if plant is not None and self.seat.route(plant) == "keep":
            rec = self.seat.record(plant, create=False)  # a record begins with a measurement frame
            if rec is not None:
                rec.published(payload)

    def _on_member(self, key: str, alive: bool) -> None:
        self.check_hang(time.monotonic())
        member = self.keys.member_of(key)
        if member is None:
            return
        with self.host.lock:  # the member set and the moves it causes, as one step for the frames' routing
            if self.seat.membership.update(member, alive):
                log.info("cluster: member %s %s; members %s", member, "joined" if alive else "left",
                         self.seat.membership.members())
                self.rebalance()

    def rebalance(self) -> None:
        """Give up the plants another member owns now (keeping a standby record where this
        daemon is their standby) and take over, warm, the plants this daemon owns now.
        (Under the host's lock, with the membership change that caused it.)"""
        host = self.host
        give_up, take = self.seat.moves(host.owned())
        for plant in give_up:
            last = host.give_up(plant)
            if last is not None and self.seat.route(plant) == "keep":
                seq, t, est, frame = last
                rec = self.seat.record(plant)
                if rec is not None:
                    rec.own_estimate(encode_frame(seq, t, est), seq, frame)
        for plant, rec in take:
            self._take_over(plant, rec)
        if give_up or take:
            log.info("cluster: gave up %d plants, took over %d; own %d", len(give_up), len(take), len(host.owned()))

    def _take_over(self, plant: str, rec: StandbyRecord) -> None:
        estimate, index, frames, overflowed = rec.take()
        state = seq = t = None
        if estimate is not None:
            try:
                f = decode_frame(estimate)  # the whole frame, checksum included, once
            except FrameError:
                f = None
            if f is not None and self.host.plausible(f.values):
                state, seq, t = f.values, f.seq, f.t
        if state is None or overflowed:
            self.counters["takeovers_cold"] += 1
            if overflowed:
                log.warning("cluster: plant %r taken over cold: its standby buffer overflowed (%d frames kept)",
                            plant, len(frames))
        with self.seat.records_lock:
            coeffs = self.seat.coeffs.get(plant)
        self.host.take_over(plant, WarmStart(state, seq, t, index or 0, frames, overflowed, coeffs))

    def join(self) -> None:
        """Watch the members and the estimates first (standby records only), then declare the
        membership token and start serving: a joining member takes its plants over warm."""
        if not self.declared:
            self.declared.append(self.transport.subscribe(self.keys.subscription(None, "estimate"), self._on_estimate))
            self.declared.append(self.transport.watch(self.keys.member(None), self._on_member))
        if self.stopping.wait(self.warmup):
            return
        self.token = self.transport.declare_token(self.keys.member(self.id))
        with self.hang_lock, self.host.lock:
            self.last_tick = time.monotonic()  # the warm-up is no hang
            self.seat.serving = True
            self.rebalance()
        log.info("cluster: serving as %s; members %s", self.id, self.seat.membership.members())

    def tick(self, now: float) -> None:
        """The worker's clock: a jump past the lease is a hang this host just woke from."""
        self.check_hang(now)

    def check_hang(self, now: float) -> None:
        with self.hang_lock:
            gap, self.last_tick = now - self.last_tick, now
            if gap <= self.lease_s or not self.seat.serving:
                return
            self.counters["hangs"] += 1
            log.warning("cluster: this member was stopped for %.1f s (past the %.1f s lease): the others have "
                        "taken its plants over; dropping them and joining again", gap, self.lease_s)
            self.seat.serving = False
            if self.token is not None:
                self.token.undeclare()
                self.token = None
            dropped = 0
            with self.host.lock:
                for plant in self.host.owned():
                    self.host.give_up(plant)
                    dropped += 1
                with self.seat.records_lock:
                    self.seat.records.clear()
            self.counters["dropped_after_hang"] += dropped
            self.joining = threading.Thread(target=self.join, name="cluster-rejoin", daemon=True)
            self.joining.start()

    def leave(self) -> None:
        self.stopping.set()
        if self.token is not None:
            self.token.undeclare()
            self.token = None
        for d in self.declared:
            d.undeclare()
        self.declared = []

    def status(self, owned: int) -> dict:
        c = self.counters
        return {"cluster": {**self.seat.status(owned), "lease_s": self.lease_s, "hangs": c["hangs"],
                            "dropped_after_hang": c["dropped_after_hang"]},
                "not_owned_frames": c["not_owned"], "takeovers_cold": c["takeovers_cold"]}
