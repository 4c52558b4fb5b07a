"""`edge-observer run --shadow --fallback-threshold D --record-fallbacks DIR`: a sink that
writes the frames around each fallback episode to a recording, as training material: where
the shadow found the neural observer out of its range, the measurements are what a
fine-tune needs (`observer-sim label` makes a dataset of them, labelled by the PDE observer).

One recording (`sim.recording`, MCAP) per episode, `DIR/<plant>-<hash>-<seq>.mcap` (the plant id
made file-safe, the first 12 hex digits of its sha256, so that ids which sanitise alike never
share a file; seq: the first frame published from the PDE observer; an existing file is never
overwritten, a restart's episodes get `.1`, `.2`, ... before `.mcap`): the plant's last `FRAMES_AROUND` measurements before
the switch, every frame (measurement, estimate, monitor) during the fallback, and
`FRAMES_AROUND` more after the switch back (or until the daemon stops).  Frames are written
as the wire carries them (`encode_frame` of the same seq, t, values and flags).  At most
`MAX_OPEN` episodes are open at once (more are counted in `skipped`, not written): a fleet
that falls back all together must not open thousands of files.  Like every sink it runs on
the worker; it writes only while an episode is open.  A file that cannot be written (the
folder removed, a full disk) ends its episode, counted in `write_errors`; the daemon serves on.
A plant the daemon stops serving (evicted, given up) is forgotten here too (`forget`).
"""
from __future__ import annotations

import collections
import hashlib
import json
import logging
import re
import time
from pathlib import Path

from edge_runtime.core.assurance import SOURCE_CLASSICAL
from edge_runtime.wire.keys import KeySpace
from edge_runtime.wire.protocol import encode_frame
from edge_runtime.core.sinks import SinkBase
from sim.recording import RecordingWriter

FRAMES_AROUND = 100
MAX_OPEN = 64
log = logging.getLogger("edge-observer")


class _Episode:
    def __init__(self, writer: RecordingWriter):
        self.writer = writer
        self.after: int | None = None  # frames still to write after the switch back (None: in fallback)


class FallbackRecorder(SinkBase):
    def __init__(self, folder, keys: KeySpace, model_identity: dict | None = None, frames_around: int = FRAMES_AROUND):
        self.folder, self.keys, self.model, self.around = Path(folder), keys, model_identity, frames_around
        if not self.folder.is_dir():
            raise ValueError(f"--record-fallbacks {folder}: not a folder")
        self.recent: dict[str, collections.deque] = {}  # plant -> its last measurements (seq, t, values)
        self.open: dict[str, _Episode] = {}
        self.counters = collections.Counter()
        self.files: list[Path] = []

    def _write(self, ep: _Episode, plant: str, suffix: str, seq: int, t: float, values, flags: int = 0) -> None:
        try:
            ep.writer.write(self.keys.key(plant, suffix), plant, suffix, encode_frame(seq, t, values, flags),
                            time.time_ns(), seq)
        except (OSError, ValueError) as e:
            self._failed(plant, e)

    def _failed(self, plant: str, error: Exception) -> None:
        """The episode's file cannot be written: the episode ends here (what was written stays)."""
        self.counters["write_errors"] += 1
        if self.counters["write_errors"] == 1 or self.counters["write_errors"] % 1000 == 0:
            log.error("--record-fallbacks: cannot write plant %r's episode (%s); %d write errors so far", plant,
                      error, self.counters["write_errors"])
        ep = self.open.pop(plant, None)
        if ep is not None:
            try:
                ep.writer.close()
            except Exception:  # noqa: BLE001 - the file is already broken; the episode is over either way
                pass

    def forget(self, plant: str) -> None:
        """The daemon no longer serves `plant`: its buffer goes, an open episode is closed."""
        self.recent.pop(plant, None)
        if plant in self.open:
            self._close(plant)

    def _path(self, plant: str, seq: int) -> Path:
        name = re.sub(r"[^A-Za-z0-9._-]", "_", plant)[:80]
        digest = hashlib.sha256(plant.encode()).hexdigest()[:12]
        path = self.folder / f"{name}-{digest}-{seq}.mcap"
        n = 0
        while path.exists():  # a restart meets its earlier episodes: they are kept
            n += 1
            path = self.folder / f"{name}-{digest}-{seq}.{n}.mcap"
        return path

    def measurement(self, plant, seq, t, values):
        ep = self.open.get(plant)
        if ep is not None:
            self._write(ep, plant, "y", seq, t, values)
            if ep.after is not None:
                ep.after -= 1
                if ep.after <= 0:
                    self._close(plant)
            return
        buf = self.recent.get(plant)
        if buf is None:
            buf = self.recent[plant] = collections.deque(maxlen=self.around)
        buf.append((seq, t, values.copy()))

    def estimate(self, plant, seq, t, estimate, latency_s, flags=0):
        ep = self.open.get(plant)
        if ep is not None:
            self._write(ep, plant, "estimate", seq, t, estimate, flags)

    def monitor(self, plant, seq, t, d, source, u_nn, u_pde):
        ep = self.open.get(plant)
        if ep is None and source == SOURCE_CLASSICAL:
            ep = self._start(plant, seq)
        if ep is None:
            return
        self._write(ep, plant, "monitor", seq, t, [d, source])
        if source == SOURCE_CLASSICAL:
            ep.after = None  # (back) in fallback
        elif ep.after is None:
            ep.after = self.around  # switched back: the tail

    def _start(self, plant: str, seq: int) -> _Episode | None:
        if len(self.open) >= MAX_OPEN:
            self.counters["skipped"] += 1
            return None
        path = self._path(plant, seq)
        try:
            writer = RecordingWriter(path, {
                "prefix": self.keys.prefix, "plants": [plant], "episode": "fallback", "first_fallback_seq": seq,
                "model": json.dumps(self.model) if self.model else ""})
        except (OSError, ValueError) as e:
            self._failed(plant, e)
            return None
        ep = self.open[plant] = _Episode(writer)
        self.files.append(path)
        self.counters["episodes"] += 1
        # the sinks saw this frame's measurement before its monitor frame: it is the buffer's last
        for s, t, values in self.recent.pop(plant, ()):
            self._write(ep, plant, "y", s, t, values)
        return ep

    def _close(self, plant: str) -> None:
        ep = self.open.pop(plant)
        try:
            ep.writer.close()
        except (OSError, ValueError) as e:
            self.open[plant] = ep
            self._failed(plant, e)

    def close(self):
        for plant in list(self.open):
            self._close(plant)
