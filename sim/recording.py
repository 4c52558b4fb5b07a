"""Recording files (`edge-observer-recording/1`), their one owner: what `edge-observer
record` writes, what `observer-sim info` shows and `observer-sim label` turns into a dataset.

Format: MCAP (the robotics log standard; the `mcap` library), chosen over Parquet because a
recorder appends one small message at a time and MCAP is built for that (chunked, indexed,
each chunk compressed and CRC-checked, a crash loses at most the open chunk), keeps each
key as a channel, and opens in the tools roboticists have (Foxglove, the `mcap` CLI).  One
channel per zenoh key (`<prefix>/<plant>/<suffix>`, channel metadata `plant`, `suffix`); a
message is the frame exactly as it came off the wire (`sim.frames`, encoding
`edge-observer-frame/1`): a recording round-trips bit for bit.  log_time: arrival, ns since
the epoch; sequence: the frame's seq (mod 2^32).  The metadata record `edge-observer` holds
the prefix, the plants, and the serving model's identity when a daemon answered at start.

Rotation by size: `run.mcap`, then `run.0001.mcap`, `run.0002.mcap`, ... each a complete
MCAP file with its own metadata; `parts(path)` lists them in order and every reader here
reads them as one recording.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

PROFILE = "edge-observer-recording/1"
FRAME_ENCODING = "edge-observer-frame/1"
MAGIC = b"\x89MCAP0\r\n"
META_NAME = "edge-observer"


class RecordingError(ValueError):
    """A file that is not a readable recording; the message says why, on one line."""


def part_path(path: Path, index: int) -> Path:
    return path if index == 0 else path.with_name(f"{path.stem}.{index:04d}{path.suffix}")


def parts(path) -> list[Path]:
    """The recording's files, in order: `path`, then its rotated parts."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    pattern = re.compile(re.escape(path.stem) + r"\.(\d{4})" + re.escape(path.suffix) + "$")
    rotated = sorted((int(m.group(1)), p) for p in path.parent.iterdir() if (m := pattern.match(p.name)))
    return [path] + [p for _, p in rotated]


def is_recording(path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


class RecordingWriter:
    """Appends frames to a recording, rotating to a new part past `max_bytes` (None: never).
    One thread writes (the recorder's writer thread)."""

    def __init__(self, path, meta: dict, max_bytes: int | None = None, chunk_bytes: int = 256 * 1024):
        self.path, self.meta, self.max_bytes = Path(path), dict(meta), max_bytes
        self.chunk_bytes = min(chunk_bytes, max(4096, (max_bytes or chunk_bytes) // 8))
        self.files: list[Path] = []
        self.messages = 0
        self._open(0)

    def _open(self, index: int) -> None:
        from mcap.writer import CompressionType, Writer

        path = part_path(self.path, index)
        self._stream = open(path, "wb")
        self._writer = Writer(self._stream, chunk_size=self.chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="edge-observer")
        self._writer.add_metadata(META_NAME, {k: v if isinstance(v, str) else json.dumps(v)
                                              for k, v in {**self.meta, "part": index}.items()})
        self._schema = self._writer.register_schema(FRAME_ENCODING, "", b"")
        self._channels: dict[str, int] = {}
        self.files.append(path)
        self._index = index

    def write(self, key: str, plant: str, suffix: str, payload: bytes, log_time_ns: int, seq: int = 0) -> None:
        ch = self._channels.get(key)
        if ch is None:
            ch = self._channels[key] = self._writer.register_channel(key, FRAME_ENCODING, self._schema,
                                                                     {"plant": plant, "suffix": suffix})
        self._writer.add_message(ch, log_time_ns, bytes(payload), log_time_ns, seq & 0xFFFFFFFF)
        self.messages += 1
        if self.max_bytes is not None and self._stream.tell() >= self.max_bytes:
            self._finish()
            self._open(self._index + 1)

    def _finish(self) -> None:
        self._writer.finish()
        self._stream.close()

    def close(self) -> list[Path]:
        self._finish()
        return self.files


@dataclass
class Recording:
    meta: dict
    # (log_time_ns, key, plant, suffix, payload) in the order written
    messages: list = field(default_factory=list)
    # parts cut short: {"part", "messages_recovered", "problem"} (their messages are in `messages`)
    damaged: list = field(default_factory=list)

    def frames(self, suffix: str) -> dict[str, list]:
        """plant -> [(log_time_ns, Frame)] of one suffix, as recorded (malformed frames skipped)."""
        from sim.frames import FrameError, decode_frame

        out: dict[str, list] = {}
        for log_time, _, plant, sfx, payload in self.messages:
            if sfx != suffix:
                continue
            try:
                out.setdefault(plant, []).append((log_time, decode_frame(payload)))
            except FrameError:
                continue
        return out


def _read_part(p: Path, rec: Recording) -> tuple[int, str | None]:
    """Append one part's messages to `rec`, streaming, to the last whole message: (messages
    read, why the part ended early or None).  A part's chunks are CRC-checked; a crash or a cut
    loses the chunk it was writing, not the chunks before it."""
    from mcap.records import Channel, Header, Message, Metadata
    from mcap.stream_reader import StreamReader

    channels: dict[int, Channel] = {}
    n = 0
    try:
        with open(p, "rb") as f:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Header) and record.profile != PROFILE:
                    raise RecordingError(f"{p}: MCAP profile {record.profile!r}, expected {PROFILE!r}")
                if isinstance(record, Metadata) and record.name == META_NAME and not rec.meta:
                    rec.meta = dict(record.metadata)
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    ch = channels.get(record.channel_id)
                    if ch is None:
                        continue
                    md = ch.metadata
                    rec.messages.append((record.log_time, ch.topic, md.get("plant", ""), md.get("suffix", ""),
                                         record.data))
                    n += 1
    except RecordingError:
        raise
    except Exception as e:  # noqa: BLE001 - a damaged file raises whatever its bytes make the parser raise
        why = f"{type(e).__name__}: {e}" if str(e) else f"{type(e).__name__} (the file ends inside a record)"
        return n, why.splitlines()[0][:200]
    return n, None


def read(path) -> Recording:
    """Every part of the recording at `path`, as one.  Each part is read on its own: a part
    that is cut short (a recorder killed, a disk full) gives its messages up to the last whole
    chunk and is listed in `Recording.damaged`; a part that is not a recording of ours at all
    (no MCAP magic, another profile) is refused, with RecordingError."""
    rec = Recording(meta={})
    for p in parts(path):
        if not is_recording(p):
            raise RecordingError(f"{p}: not an MCAP recording (no MCAP magic)")
        n, problem = _read_part(p, rec)
        if problem is not None:
            rec.damaged.append({"part": str(p), "messages_recovered": n, "problem": problem})
    return rec


def info_text(path) -> str:
    rec = read(path)
    files = parts(path)
    counts: dict[tuple[str, str], int] = {}
    for _, _, plant, suffix, _ in rec.messages:
        counts[(plant, suffix)] = counts.get((plant, suffix), 0) + 1
    times = [m[0] for m in rec.messages]
    model = json.loads(rec.meta["model"]) if rec.meta.get("model") else None
    lines = [f"format       {PROFILE} (MCAP), {len(files)} file(s), "
             f"{sum(p.stat().st_size for p in files) / 1e6:.2f} MB",
             f"prefix       {rec.meta.get('prefix', '?')}   plants {rec.meta.get('plants', '?')}",
             "model        " + (f"{model['name']} ({model['benchmark']}, {model['kind']}, sha256 {model['sha256'][:16]}...)"
                                 if model else "none answered at start"),
             f"messages     {len(rec.messages)}" + (f" over {(max(times) - min(times)) / 1e9:.3f} s" if times else "")]
    for d in rec.damaged:
        lines.append(f"damaged      {Path(d['part']).name}: {d['messages_recovered']} messages recovered, then "
                     f"{d['problem']}")
    plants = sorted({p for p, _ in counts})
    for plant in plants[:50]:
        lines.append(f"  {plant:<20} " + "  ".join(f"{s} {counts[(plant, s)]}" for s in
                                                   ("y", "estimate", "monitor", "reset", "truth")
                                                   if (plant, s) in counts))
    if len(plants) > 50:
        lines.append(f"  ... {len(plants) - 50} more plants")
    return "\n".join(lines)


def segments(rec: Recording, width: int | None = None, bounds=None, skipped: dict | None = None) -> list[tuple[str, list]]:
    """(plant, frames) for every run of consecutive seqs of a plant's measurements, in the
    plant's order of seq.  Each frame is judged as the daemon's intake judges it
    (`sim.frames.measurement_problem`: its width, when given, flags, finite values, `bounds`);
    of a seq recorded more than once the first usable frame is kept (as the daemon keeps the
    first: a later duplicate is refused there).  What is left out is counted in `skipped` by
    reason (`duplicate`, `conflicting_duplicate` for one whose values differ, the
    intake's reasons); a gap in the seqs starts a new segment."""
    from sim.frames import FrameError, decode_frame, measurement_problem

    skipped = {} if skipped is None else skipped
    by_plant: dict[str, dict] = {}
    for _, _, plant, sfx, payload in rec.messages:
        if sfx != "y":
            continue
        try:
            f = decode_frame(payload)
        except FrameError as e:
            skipped[e.reason] = skipped.get(e.reason, 0) + 1
            continue
        problem = measurement_problem(f, width, bounds)
        if problem is not None:
            skipped[problem] = skipped.get(problem, 0) + 1
            continue
        kept = by_plant.setdefault(plant, {})
        first = kept.get(f.seq)
        if first is None:
            kept[f.seq] = f
        else:
            why = "duplicate" if np.array_equal(first.values, f.values) and first.t == f.t else "conflicting_duplicate"
            skipped[why] = skipped.get(why, 0) + 1
    out = []
    for plant, kept in sorted(by_plant.items()):
        frames = [kept[q] for q in sorted(kept)]
        run = [frames[0]]
        for f in frames[1:]:
            if f.seq != run[-1].seq + 1:
                out.append((plant, run))
                run = []
            run.append(f)
        out.append((plant, run))
    return out


def label(rec: Recording, benchmark: str, variant: str = "design", frames: int | None = None, overrides=None):
    """A dataset whose labels are the certified PDE observer run over the recorded
    measurements: each segment is cut into instances of `frames` + 1 consecutive frames
    (default: the benchmark's horizon, or the shortest segment's length - 1 when that is
    shorter); an instance's frame 0 is its first measurement (held over the first interval,
    as a streaming observer does) and its estimate the benchmark's initial estimate.  The
    plant state `u` is the recorded truth where every frame of the instance has one, NaN
    otherwise (meta `truth`).  Frames are judged as the daemon judges them (`segments`);
    segments too short for one instance are left out; both are counted in meta `skipped`
    (frames by reason, `short_segments`)."""
    from sim import __version__, make_benchmark
    from sim.dataset import FORMAT, TRUTH_ABSENT, Dataset
    from sim.simulate import observe

    bench = make_benchmark(benchmark, variant, **(overrides or {}))
    skipped: dict[str, int] = {}
    width = len(bench.measurement_names)
    segs = segments(rec, width, list(zip(*bench.measurement_bounds())), skipped)
    if not segs:
        damaged = "; ".join(f"{d['part']}: {d['problem']}" for d in rec.damaged[:2])
        raise RecordingError("the recording has no measurement frames that pass the checks"
                             + (f" (left out: {skipped})" if skipped else "") + (f" (damaged: {damaged})" if damaged else ""))
    # default: the benchmark's horizon, or the longest segment when none is that long (a stray
    # frame on a new plant id is a segment of one: left out, not the measure of every instance)
    k = frames if frames is not None else min(bench.n_frames, max(len(f) for _, f in segs) - 1)
    if k < 1:
        raise RecordingError(f"segments too short for an instance of {k} + 1 frames")
    short = [s for s in segs if len(s[1]) < k + 1]
    segs = [s for s in segs if len(s[1]) >= k + 1]
    if short:
        skipped["short_segments"] = len(short)
    truth = {p: {f.seq: f.values for _, f in items} for p, items in rec.frames("truth").items()}
    ys, us, sources = [], [], []
    for plant, run in segs:
        for start in range(0, len(run) - k, k + 1):
            chunk = run[start:start + k + 1]
            ys.append(np.stack([f.values for f in chunk]))
            t = truth.get(plant, {})
            us.append(np.stack([t[f.seq] for f in chunk]) if all(f.seq in t for f in chunk) else None)
            sources.append((plant, chunk[0].seq))
    if not ys:
        raise RecordingError(f"no segment holds {k} + 1 consecutive frames")
    y = np.stack(ys).astype(np.float32).reshape(len(ys), k + 1, len(bench.measurement_names))
    u_hat = observe(bench, y).astype(np.float32)
    nx, s = len(bench.x), len(bench.state_names)
    u = np.stack([np.full((k + 1, nx, s), np.nan, np.float32) if a is None else a.reshape(k + 1, nx, s)
                  for a in us]).astype(np.float32)
    meta = {"format": FORMAT, "benchmark": benchmark, "variant": variant, "params": bench.params_dict(),
            "h": bench.h, "state_names": list(bench.state_names), "measurement_names": list(bench.measurement_names),
            "seed": None, "ic": "recorded", "random_initial_estimate": False, "n": len(ys),
            "solver": {"scheme": bench.scheme, "internal_dt": bench.dt, "steps_per_frame": bench.steps_per_frame,
                       "cfl_max_observed": None},
            "package_version": __version__, "source": "label",
            "truth": "recorded" if all(a is not None for a in us) else TRUTH_ABSENT,
            "n_segments": len(segs), "segments": [{"plant": p, "first_seq": q} for p, q in sources],
            "skipped": skipped, "damaged_parts": rec.damaged}
    return Dataset(bench.x.astype(np.float64), np.arange(k + 1) * bench.h, u, u_hat, y, meta)
