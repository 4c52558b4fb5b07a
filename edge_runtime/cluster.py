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
"""
from __future__ import annotations

import collections
import hashlib
import threading


def hrw_score(member: str, plant: str) -> int:
    """The rendezvous weight of (member, plant): stable across processes and hosts."""
    return int.from_bytes(hashlib.blake2b(f"{member}\0{plant}".encode(), digest_size=8).digest(), "big")


def frame_seq(payload: bytes) -> int:
    """The sequence number of an encoded frame (edge_runtime.protocol: bytes 8..16)."""
    return int.from_bytes(payload[8:16], "little")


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
            with self.lock:
                members = self.others | {self.self_id}
            ordered = sorted(members, key=lambda m: hrw_score(m, plant), reverse=True)
            ranks = self._ranks[plant] = (ordered[0], ordered[1] if len(ordered) > 1 else None)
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
