"""The daemon's key space, its one owner: which keys exist (`KEY_TABLE`; the docs' key
table is checked against it) and what a plant id may be.

A plant id (and a daemon id) is ONE literal key chunk: non-empty, at most `MAX_ID_BYTES`
bytes of UTF-8, none of `/ * $ # ?` and no leading `@` (zenoh's verbatim chunks).  Why:
the id becomes part of the keys the daemon publishes on, and a wildcard there
(`edge-observer/*/estimate`) would reach the consumers of every plant.  A prefix is one or
more such chunks joined by `/`.
"""
from __future__ import annotations

MAX_ID_BYTES = 128
# (key, direction, payload): every key the runtime knows, in the order the docs list them
KEY_TABLE = (
    ("<prefix>/<plant>/y", "sensor -> daemon", "measurement frame (M values)"),
    ("<prefix>/<plant>/reset", "anyone -> daemon", "a state frame (nx*S values), or empty for the model default"),
    ("<prefix>/<plant>/truth", "simulator -> anyone", "true state frame (nx*S values), shown in Rerun"),
    ("<prefix>/<plant>/estimate", "daemon -> consumers", "estimate frame (nx*S values, node-major then state)"),
    ("<prefix>/<plant>/monitor", "daemon -> consumers", "with --shadow: [d_k, source] per estimate, its seq and t"),
    ("<prefix>/<plant>/u", "daemon -> plant", "with --control: the boundary input U (P values), the estimate's seq and t"),
    ("<prefix>/<plant>/coeffs", "sensor -> daemon", "a parameter-varying plant's coefficients (nx*P values, node-major)"),
    ("<prefix>/@status/<daemon>", "queryable", "JSON status; each daemon replies on its own key"),
    ("<prefix>/@alive/<daemon>", "liveliness token", "present while the daemon runs"),
    ("<prefix>/@cluster/<daemon>", "liveliness token", "with --cluster: present while the daemon is a serving member"),
    ("<prefix>/@admin/<daemon>/model", "operator -> daemon", "a model swap: a file name in --model-dir (admin role)"),
)
_FORBIDDEN = set("/*$#?")
SUFFIXES = ("y", "reset", "truth", "estimate", "monitor", "u", "coeffs")


def id_problem(chunk: str) -> str | None:
    """Why `chunk` is not a usable plant or daemon id, or None when it is one."""
    if not chunk:
        return "is empty"
    if len(chunk.encode("utf-8", "surrogatepass")) > MAX_ID_BYTES:
        return f"is longer than {MAX_ID_BYTES} bytes"
    bad = sorted(set(chunk) & _FORBIDDEN)
    if bad:
        return f"contains {' '.join(repr(c) for c in bad)} (wildcards and separators are not allowed)"
    if chunk.startswith("@"):
        return "starts with '@' (reserved for verbatim chunks such as @status)"
    if any(ord(c) < 0x20 or ord(c) == 0x7F for c in chunk):
        return "contains a control character"
    return None


def check_id(chunk: str, what: str = "plant id") -> str:
    problem = id_problem(chunk)
    if problem:
        raise ValueError(f"{what} {chunk[:40]!r} {problem}")
    return chunk


def check_prefix(prefix: str) -> str:
    prefix = prefix.rstrip("/")
    for chunk in prefix.split("/"):
        problem = id_problem(chunk)
        if problem:
            raise ValueError(f"--prefix {prefix[:60]!r}: chunk {chunk[:40]!r} {problem}")
    return prefix


class KeySpace:
    """The keys under one prefix."""

    VALID_IDS_KEPT = 65536  # plant ids known valid (cleared when full: unseen ids cost a check, never memory)

    def __init__(self, prefix: str = "edge-observer"):
        self.prefix = check_prefix(prefix)
        self._valid: set[str] = set()  # on the path of every sample: an id is checked once

    def key(self, plant: str, suffix: str) -> str:
        return f"{self.prefix}/{plant}/{suffix}"

    def subscription(self, plant: str | None, suffix: str) -> str:
        """The key expression a daemon subscribes to: one plant, or every plant (`*`)."""
        return f"{self.prefix}/{plant or '*'}/{suffix}"

    def status(self, daemon_id: str) -> str:
        return f"{self.prefix}/@status/{daemon_id}"

    def all_status(self) -> str:
        """Every daemon's status queryable (one reply per daemon)."""
        return f"{self.prefix}/@status/**"

    def admin(self, daemon_id: str, what: str) -> str:
        """`<prefix>/@admin/<id>/<what>` (e.g. `model`): an operator's command to one daemon."""
        return f"{self.prefix}/@admin/{daemon_id}/{what}"

    def alive(self, daemon_id: str) -> str:
        return f"{self.prefix}/@alive/{daemon_id}"

    def member(self, daemon_id: str | None) -> str:
        """A cluster member's liveliness token (None: every member's)."""
        return f"{self.prefix}/@cluster/{daemon_id or '*'}"

    def member_of(self, key: str) -> str | None:
        """The daemon id of a cluster member's token key, or None for any other key."""
        head = f"{self.prefix}/@cluster/"
        member = key[len(head):] if key.startswith(head) else ""
        return None if id_problem(member) else member

    def plant_of(self, key: str, suffix: str) -> tuple[str | None, str | None]:
        """(plant, None) for `<prefix>/<plant>/<suffix>` with a valid id; (None, reason) otherwise:
        `unknown_key` for a key outside this layout, `bad_plant_id` for a chunk that is no id."""
        head, tail = self.prefix + "/", "/" + suffix
        if not (key.startswith(head) and key.endswith(tail)) or len(key) < len(head) + len(tail):
            return None, "unknown_key"
        plant = key[len(head):-len(tail)]
        if plant in self._valid:
            return plant, None
        if id_problem(plant):
            return None, "bad_plant_id"
        if len(self._valid) >= self.VALID_IDS_KEPT:
            self._valid.clear()
        self._valid.add(plant)
        return plant, None
