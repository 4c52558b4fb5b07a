"""Model lifecycle in the field: the gate a candidate model passes before anything serves
from it, the model folder a daemon watches, and the canary that judges a valid candidate
against the serving model with the certified PDE observer as the referee.

Gate (`gate`, on the watcher's thread, never the worker's): the file loads as an ONNX model
with onnxruntime; its contract matches the serving model's (benchmark, kind, grid, h, state
and measurement names, input names, time input); a probe rollout on the benchmark's probe
set (a fixed simulated set, `PROBE_INSTANCES` instances of seed `PROBE_SEED`, the PDE
observer's estimates as labels, made once per benchmark) stays within `PROBE_FACTOR` times
the test error its metadata records (at least `PROBE_FLOOR`): a file whose weights do not
match what its metadata claims is refused.

Canary (`Canary`, owned by the daemon's worker): the candidate runs beside the serving model
on a sample of the plants (`--canary-plants`, the first served), each started at a window
boundary from the plant's current estimate, together with a PDE observer started there too
(the judge: both neural observers start where it starts, so each one's divergence from it
is its own error).  Divergence per frame as the monitor measures it
(`assurance.divergence`).  After `--canary-frames` frames per sampled plant in all, the
candidate is promoted when its mean divergence is at most the serving model's times (1 +
`--canary-margin`), else rolled back.
"""
from __future__ import annotations

import collections
import functools
import json
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge_runtime.core.assurance import divergence
from edge_runtime.core.errors import rel_l2_whole_state
from edge_runtime.core.logs import fields
from edge_runtime.core.model import ModelError, ModelInfo, contract_io, read_model
from edge_runtime.core.observers import push_many
from edge_runtime.core.runner import OnnxRunner
from edge_runtime.core.slot import ModelSlot
from sim import BENCHMARKS
from sim.dataset import file_hash
from sim.generate import generate, generate_closed_loop
from sim.sensors import SensorSpec

PROBE_SEED, PROBE_INSTANCES = 424242, 2
log = logging.getLogger("edge-observer")
PROBE_FACTOR, PROBE_FLOOR = 5.0, 5e-3


class CandidateRefused(ValueError):
    """A candidate that must not serve; the message is the reason (one line)."""


def _contract(info: ModelInfo) -> dict:
    return {"benchmark": info.benchmark, "kind": info.kind, "nx": info.nx, "h": info.h,
            "state_names": list(info.state_names), "measurement_names": list(info.measurement_names),
            "inputs": list(contract_io(info.kind, time_varying=info.time_varying, n_inputs=len(info.input_names),
                                       n_coeffs=len(info.coeff_names))[0]),
            "input names": list(info.input_names), "time input": info.time_varying,
            "coefficients": list(info.coeff_names)}


@functools.lru_cache(maxsize=8)
def probe_set(benchmark: str, variant: str, closed_loop: bool = False, sensor: str | None = None):
    """(u_hat [N, K+1, nx, S], frames [N, K+1, M (+ P)], coeffs [N, K, nx, P] or None) of the
    benchmark's probe instances (closed-loop ones, with the inputs after the measurements, for a
    closed-loop model; a parameter-varying benchmark's coefficients at frames 1..K), or None
    when the benchmark is not installed here.  `sensor`: a noise-trained model's spec (issue 39):
    the probe instances through that sensor, and u_hat replaced by the TRUE state, its label."""

    if benchmark not in BENCHMARKS:
        return None
    if sensor is not None:
        ds = generate(benchmark, PROBE_INSTANCES, seed=PROBE_SEED, variant=variant, progress=False,
                      sensor=SensorSpec.parse(sensor))
        return ds.u.astype(np.float32), ds.y.astype(np.float32), None
    if closed_loop:
        ds = generate_closed_loop(benchmark, PROBE_INSTANCES, seed=PROBE_SEED, variant=variant)
        return ds.u_hat.astype(np.float32), np.concatenate([ds.y, ds.inputs], axis=-1).astype(np.float32), None
    ds = generate(benchmark, PROBE_INSTANCES, seed=PROBE_SEED, variant=variant, progress=False)
    coeffs = None
    if ds.coeffs is not None:
        c = ds.coeffs.astype(np.float32)
        coeffs = np.repeat(c[:, None], ds.u.shape[1] - 1, axis=1) if c.ndim == 3 else c[:, 1:]
    return ds.u_hat.astype(np.float32), ds.y.astype(np.float32), coeffs


def probe_error(info: ModelInfo, runner) -> float | None:
    """Relative L2 of the model's rollout on the probe set against the PDE observer."""
    sensor = info.sensor
    truth = sensor is not None and sensor.get("label") == "truth"
    probe = probe_set(info.benchmark, info.meta["variant"], bool(info.input_names), sensor["spec"] if truth else None)
    if probe is None:
        return None
    u_hat, y, coeffs = probe
    if truth:  # against the truth, frames 1..K, from the observer's own start (as its recorded error)
        pred = runner.rollout(np.repeat(info.initial_estimate()[None], len(y), axis=0), y[:, 1:])
        return rel_l2_whole_state(pred, u_hat[:, 1:pred.shape[1] + 1])
    pred = runner.rollout(u_hat[:, 0], y[:, 1:], coeffs if info.coeff_names else None)
    k = pred.shape[1]
    return rel_l2_whole_state(np.concatenate([u_hat[:, :1], pred], 1), u_hat[:, :k + 1])


def gate(path: str | Path, serving: ModelInfo, threads: int = 1):
    """The candidate's (ModelInfo, OnnxRunner, probe error) once it passed; CandidateRefused
    with the reason otherwise."""

    try:
        info = read_model(str(path))
    except ModelError as e:
        raise CandidateRefused(f"not a valid model: {str(e).splitlines()[0][:200]}") from None
    want, got = _contract(serving), _contract(info)
    wrong = [k for k in want if want[k] != got[k]]
    if wrong:
        k = wrong[0]
        raise CandidateRefused(f"contract mismatch: {k} is {got[k]!r}, the serving model's is {want[k]!r}")
    try:
        runner = OnnxRunner(info, threads=threads)
    except Exception as e:  # noqa: BLE001 - onnxruntime raises its own types for a broken graph
        raise CandidateRefused(f"onnxruntime cannot load it: {str(e).splitlines()[0][:200]}") from None
    try:
        err = probe_error(info, runner)
    except Exception as e:  # noqa: BLE001
        raise CandidateRefused(f"the probe rollout failed: {str(e).splitlines()[0][:200]}") from None
    if err is not None:
        bound = max(PROBE_FACTOR * info.test_rel_l2, PROBE_FLOOR)
        if not np.isfinite(err) or err > bound:
            label = "the truth, through its sensor" if (info.sensor or {}).get("label") == "truth" else "the PDE observer"
            raise CandidateRefused(f"probe rollout error {err:.3g} against {label} exceeds {bound:.3g} "
                                   f"({PROBE_FACTOR:g} x the recorded test error {info.test_rel_l2:.3g})")
    return info, runner, err


@dataclass
class _Judged:
    """One sampled plant in the canary: the candidate's observer, a copy of the serving one and
    the judge (a PDE observer), all three started at the same frame from the serving estimate.
    The serving model is judged on its copy, not on the plant's own observer: under --shadow
    a fallback re-synchronises that one to the PDE estimate every few frames, which would
    make it look better than the free-running candidate (benchmarks/field_loop.py, rd-exp at
    x3-x10: the serving model 0.011 re-synchronised, 0.047 on its free copy)."""

    candidate: object
    serving: object
    judge: object
    pde: dict = field(default_factory=dict)  # frame -> the judge's estimate, until both neural ones are judged
    serving_d: list = field(default_factory=list)
    candidate_d: list = field(default_factory=list)


class Canary:
    """The candidate beside the serving model (worker-owned).  `step(entries)` after the
    serving step of the sampled plants' frames; `decision()` once enough frames were judged:
    (promote, reason).  `slot`: the candidate's; `serving_slot`: the serving model's."""

    def __init__(self, slot, serving_slot, frames: int, margin: float, plants: int, source: str):
        self.slot, self.frames, self.margin, self.max_plants, self.source = slot, frames, margin, plants, source
        self.serving_slot = serving_slot
        self.judge_slot = ModelSlot(slot.info, None, "classical")
        self.plants: dict = {}  # PlantChannel -> _Judged
        self.started = time.time()
        self.judged = 0

    def before_step(self, ch) -> None:
        """(the worker, before the serving observer takes this round's frame) Join a plant at
        a window boundary, from its current estimate."""
        if ch in self.plants or len(self.plants) >= self.max_plants or getattr(ch.observer, "pending", None):
            return
        if ch.observer.from_stream:  # no estimate of its own yet
            return
        self.plants[ch] = _Judged(self.slot.continue_from(ch.observer), self.serving_slot.continue_from(ch.observer),
                                  self.judge_slot.continue_from(ch.observer))

    def step(self, entries: list) -> None:
        """entries: (ch, y) of the plants stepped this round (the sampled ones are judged)."""
        for ch in [c for c in self.plants if c.closed]:  # evicted or given up meanwhile: out of the sample
            del self.plants[ch]
        entries = [e for e in entries if e[0] in self.plants]
        if not entries:
            return
        judged = [self.plants[ch] for ch, _ in entries]
        ys = [y for _, y in entries]
        cand_out = push_many([j.candidate for j in judged], ys)
        serv_out = push_many([j.serving for j in judged], ys)
        pde_out = push_many([j.judge for j in judged], ys)
        for (ch, _), j, c_rel, released, p_rel in zip(entries, judged, cand_out, serv_out, pde_out):
            if any(isinstance(r, Exception) for r in (c_rel, released, p_rel)):
                self.plants.pop(ch, None)  # a failing observer leaves the sample (it restarts elsewhere)
                continue
            for f, est in zip(range(j.judge.frame - len(p_rel) + 1, j.judge.frame + 1), p_rel):
                j.pde[f] = est
            serving = j.serving
            s_frames = range(serving.frame - len(released) + 1, serving.frame + 1)
            c_frames = range(j.candidate.frame - len(c_rel) + 1, j.candidate.frame + 1)
            s_by, c_by = dict(zip(s_frames, released)), dict(zip(c_frames, c_rel))
            for f in sorted(set(s_by) & set(c_by) & set(j.pde)):
                ref = np.asarray(j.pde.pop(f), np.float32)
                j.serving_d.append(divergence(s_by[f], ref))
                j.candidate_d.append(divergence(c_by[f], ref))
                self.judged += 1
            for f in [f for f in j.pde if f < min(s_frames.start, c_frames.start) - 256]:
                del j.pde[f]  # never judged (a restart): bounded

    def means(self) -> tuple[float | None, float | None]:
        s = [d for j in self.plants.values() for d in j.serving_d]
        c = [d for j in self.plants.values() for d in j.candidate_d]
        return (float(np.mean(s)) if s else None), (float(np.mean(c)) if c else None)

    def decision(self) -> tuple[bool, str] | None:
        if not self.plants or self.judged < self.frames * len(self.plants):
            return None
        d_s, d_c = self.means()
        if d_s is None or d_c is None:  # the judged plants left the sample (evicted): wait for others
            return None
        limit = d_s * (1 + self.margin)
        promote = bool(np.isfinite(d_c) and d_c <= limit + 1e-9)
        return promote, (f"divergence from the PDE observer over {self.judged} frames on {len(self.plants)} plants: "
                         f"candidate {d_c:.4g}, serving {d_s:.4g} (limit {limit:.4g} = serving x {1 + self.margin:g})")

    def status(self) -> dict:
        d_s, d_c = self.means()
        return {"name": self.slot.info.path.stem, "sha256": self.slot.info.sha256, "source": self.source,
                "plants": len(self.plants), "frames_judged": self.judged,
                "frames_needed": self.frames * max(1, len(self.plants)), "divergence_candidate": d_c,
                "divergence_serving": d_s, "since_s": round(time.time() - self.started, 3)}


class RefusedModels:
    """The model files refused here, by the gate or by a canary, named by their sha256: a
    refused file is not tried again (at a poll, an admin's put or a restart) until its bytes
    change.  Kept across restarts in `<state dir>/refused-models.json` when the daemon has a
    state directory (`--state-dir`, default systemd's $STATE_DIRECTORY), else for this process
    only (start-up still runs the gate, so a file the probe refuses never serves)."""

    FILE = "refused-models.json"
    KEPT = 256  # the newest refusals kept: the file stays small whatever is dropped in the folder

    def __init__(self, state_dir: str | Path | None = None):
        self.path = Path(state_dir) / self.FILE if state_dir is not None else None
        self.entries: dict[str, dict] = {}
        if self.path is not None and self.path.is_file():
            try:
                loaded = json.loads(self.path.read_text())
                self.entries = {k: v for k, v in loaded.items() if isinstance(v, dict)} if isinstance(loaded, dict) else {}
            except (OSError, ValueError):
                self.entries = {}  # an unreadable state file forgets; the gate still runs on every file

    def reason(self, sha256: str) -> str | None:
        e = self.entries.get(sha256)
        return None if e is None else str(e.get("reason", "refused"))

    def add(self, sha256: str, name: str, reason: str) -> None:
        self.entries.pop(sha256, None)
        self.entries[sha256] = {"name": name, "reason": reason[:300], "at": round(time.time(), 3)}
        while len(self.entries) > self.KEPT:
            self.entries.pop(next(iter(self.entries)))
        if self.path is not None:
            try:
                tmp = self.path.with_suffix(".tmp")
                tmp.write_text(json.dumps(self.entries, indent=1))
                os.replace(tmp, self.path)
            except OSError as e:  # the decision holds in memory; the next restart gates the file again
                log.warning("cannot write %s (%s): refusals last until restart", self.path, e.strerror)


def file_sha256(path: Path) -> str | None:
    """The file's sha256 (sim's one hashing of files, read in blocks), or None when it is gone."""
    try:
        return file_hash(path)
    except OSError:
        return None


def start_model(folder, given: ModelInfo | None, refused: RefusedModels, threads: int = 1) -> ModelInfo | None:
    """The model to serve at start from `--model-dir`: the newest file (of `given`'s benchmark
    and kind, when given) that passes the same gate as a swap (against `given`'s contract, or
    its own with no serving model to compare: the probe) and was not refused before; `given`
    when none does.  Each refusal is logged and remembered."""
    paths = []
    for p in Path(folder).glob("*.onnx"):
        try:
            paths.append((p.stat().st_mtime_ns, p))
        except OSError:
            continue
    for _, p in sorted(paths, reverse=True):
        sha = file_sha256(p)
        if sha is None:
            continue
        if given is not None and sha == given.sha256:
            return given
        why = refused.reason(sha)
        if why is not None:
            log.warning("start: %s was refused before (%s): not served", p.name, why, extra=fields("start_refused"))
            continue
        try:
            info = read_model(str(p))
        except ModelError as e:
            refused.add(sha, p.name, f"not a valid model: {str(e).splitlines()[0][:200]}")
            continue
        if given is not None and (info.benchmark, info.kind) != (given.benchmark, given.kind):
            continue  # another benchmark's or kind's file: not a candidate for this daemon
        try:
            gate(p, given or info, threads)
        except CandidateRefused as e:
            refused.add(sha, p.name, str(e))
            log.warning("start: %s refused by the gate: %s", p.name, e, extra=fields("start_refused"))
            continue
        return info
    return given


class ModelDir:
    """`--model-dir DIR`: the newest valid model of the serving model's benchmark and kind
    in DIR, polled every `poll_s` seconds on its own thread; `request(name)` (an admin's put)
    asks for one file by name.  A candidate passes `gate` here, then goes to the daemon
    (`Daemon.swaps.propose`), whose worker runs the canary.  A file is a candidate when its bytes differ from
    the serving model's (a new file, or the served file overwritten in place); a refused or
    rolled-back file (`refused`, by sha256) is not tried again until its bytes change.  Of the
    new files of one poll, the newest that passes the gate is proposed: newer junk does not
    hide a valid file."""

    REQUESTS_KEPT = 16

    def __init__(self, daemon, folder: str | Path, poll_s: float = 5.0, threads: int = 1,
                 refused: RefusedModels | None = None):
        self.daemon, self.folder, self.poll_s, self.threads = daemon, Path(folder), poll_s, threads
        self.refused = refused if refused is not None else RefusedModels()
        self.requests: collections.deque = collections.deque()
        self.seen: dict[str, tuple] = {}  # file name -> (size, mtime) when last looked at
        self.wake, self.stopping = threading.Event(), threading.Event()
        self.thread = threading.Thread(target=self._run, name="model-dir", daemon=True)

    @staticmethod
    def check_folder(folder) -> Path:
        p = Path(folder)
        if not p.is_dir():
            raise ValueError(f"--model-dir {folder}: not a folder")
        return p

    def start(self) -> None:
        for p in self.folder.glob("*.onnx"):  # what is there at start was judged by start_model
            try:
                self.seen[p.name] = self._stamp(p)
            except OSError:
                continue
        self.thread.start()

    def stop(self) -> None:
        self.stopping.set()
        self.wake.set()
        if self.thread.is_alive():
            self.thread.join(10)

    def request(self, name: str) -> None:
        """(any thread, never blocks) An admin's swap to `name`, a file in the folder; beyond
        REQUESTS_KEPT waiting, a request is refused (counted and logged by the daemon)."""
        if len(self.requests) >= self.REQUESTS_KEPT:
            self.daemon.swaps.refused(name[:80], "admin", f"{self.REQUESTS_KEPT} requests are already waiting")
            return
        self.requests.append(name)
        self.wake.set()

    def rolled_back(self, info: ModelInfo, reason: str) -> None:
        """(the worker) A candidate the canary rolled back: remembered like a gate refusal."""
        self.refused.add(info.sha256, info.path.name, f"rolled back by the canary: {reason}")

    @staticmethod
    def _stamp(p: Path) -> tuple:
        st = p.stat()
        return st.st_size, st.st_mtime_ns

    def _run(self) -> None:
        while not self.stopping.is_set():
            self.wake.wait(self.poll_s)
            self.wake.clear()
            if self.stopping.is_set():
                return
            try:
                while self.requests:
                    self._requested(self.requests.popleft())
                self._poll()
            except Exception:
                log.exception("model-dir: a look at %s failed; watching on", self.folder, extra=fields("model_dir_failed"))
                self.daemon.swaps.counters["model_dir_failures"] += 1

    def _requested(self, name: str) -> None:
        if not name or "/" in name or name.startswith(".") or not name.endswith(".onnx") or os.sep in name:
            self.daemon.swaps.refused(name[:80], "admin", "the name must be a .onnx file name in --model-dir")
            return
        path = self.folder / name
        if not path.is_file():
            self.daemon.swaps.refused(name, "admin", f"no such file in {self.folder}")
            return
        self.seen[name] = self._stamp(path)
        self._try(path, "admin")

    def _poll(self) -> None:
        fresh = []
        for p in self.folder.glob("*.onnx"):
            try:
                stamp = self._stamp(p)
            except OSError:
                continue
            if self.seen.get(p.name) != stamp:
                fresh.append((stamp[1], p.name, stamp))
        for _, name, stamp in sorted(fresh, reverse=True):  # newest first, until one is proposed
            self.seen[name] = stamp
            if self._try(self.folder / name, "model-dir"):
                return

    def _try(self, path: Path, source: str) -> bool:
        """Gate `path`; True when it went to the daemon as a candidate (or a canary is busy)."""

        sha = file_sha256(path)
        serving = self.daemon.info
        if sha is None or (sha == serving.sha256 and path.resolve() == serving.path.resolve()):
            return False  # gone, or the served file touched with its bytes unchanged
        why = self.refused.reason(sha)
        if why is not None:
            self.daemon.swaps.refused(path.name, source, f"refused before: {why}")
            return False
        if self.daemon.swaps.busy():
            self.daemon.swaps.refused(path.name, source, "a canary is running; try again after its decision")
            self.seen.pop(path.name, None)  # tried again at the next poll
            return True
        serving = self.daemon.slot
        try:
            info, runner, err = gate(path, serving.info, self.threads)
        except CandidateRefused as e:
            self.refused.add(sha, path.name, str(e))
            self.daemon.swaps.refused(path.name, source, str(e))
            return False
        slot = ModelSlot.build(info, serving.backend, serving.hop, self.threads, serving.assurance, runner,
                               anchor=serving.anchor)
        self.daemon.swaps.propose(slot, source, err)
        return True
