"""Run-time assurance in the Simplex sense, for one plant: the certified PDE observer runs
beside the neural one as the recovery function, a monitor compares the two, and a state
machine with hysteresis decides which estimate goes out.

    d_k = ||u_nn - u_pde|| / max(||u_pde||, floor)      (RMS norms; for several fields,
                                                        the mean over the fields)

- Monitor only (threshold None): d_k is measured and published, the neural estimate always
  goes out.
- Alarm: d_k > threshold for `frames` consecutive judged frames -> fallback: the PDE
  observer's estimate goes out (flag bit 0), and the neural observer is re-synchronised
  to the PDE estimate and runs on in the shadow.
- Return, by probation windows: in fallback the neural observer is re-synchronised to the
  PDE estimate every `dwell` frames; a window of `dwell` frames in which d_k stayed below
  threshold / 2 throughout ends the fallback (hysteresis: half the threshold, for a whole
  window).  Why windows and not "d_k small again": a neural observer pushed outside its
  training range does not converge back by itself (measured: after a 10x fault ends, the
  free-running rd-exp model stays 0.3 away), so each window asks afresh whether, from the
  certified estimate, it tracks the PDE observer now.  A persistent fault fails every
  window (10x: d reaches 0.026 within 20 frames of a re-sync), so it stays in fallback.
- The certified observer can fail too (arz: its CFL check on a hostile stream).  It then
  restarts, and while its latest step failed the plant's health is `degraded` (with the
  reason).  In fallback nothing certified exists for such a frame: it is withheld
  (counted `withheld`), never sent as neural.
- One rule for the two signals: a monitor frame's `source` is the source of the estimate
  with the same seq (the switch applies from the frame it is decided on where the frame is
  judged before it goes out; a recurrent estimate outside fallback goes out first and is
  neural, whatever its judgement decides for the next frames).
- Warm-up: for the first `warmup` frames after a (re)start both observers are in their own
  transient from the initial estimate, where the clean divergence is largest (measured:
  0.2 at frame 1, 0.01 from frame 20 on rd-exp); no alarm is raised there.
- Innovation gate (`gate` G, off by default): a fault in the sensor misleads the PDE observer
  as much as the neural one (both take the measurement), so switching observers cannot help
  while it lasts.  Before the observers step, each measurement is compared with what the
  certified observer predicts it to be (`Classical.predicted`: the estimate's own
  measurement, with the frame's inputs):

      r_k = max_i |y_i - y_pred_i| / max(|y_pred_i|, max |y_i| over the last 5 frames taken / 4)

  (relative, since the observers are linear and a loop's signals decay by decades; a quarter
  of the recent maximum keeps a zero crossing of y_pred from looking like a fault without
  inflating the scale of a fast decay: rd-pt's y falls 20 % a frame at t = 0.3 s).  r_k > G after
  the warm-up: the frame is not taken (counted `gated`).  The PDE observer carries its
  estimate over it by its model alone (no output injection: `Classical.predict`), and the
  neural observer is given the measurement that model predicts instead of the sensor's.
  (Feeding the PDE observer a predicted measurement instead is not the same: rd-pt's gain,
  large near its prescribed time, turns the frame-old prediction's error into a kick.)  A sensor that stays
  off for `gate_hold` frames in a row is taken again (counted `gate_released`), and the gate
  re-arms after `warmup` frames taken: a real change of the plant must not be ignored for
  longer, and a permanent fault is then a sensor problem that no observer can hide (the
  status shows it).
"""
from __future__ import annotations

import collections
import time
from dataclasses import dataclass

import numpy as np

SOURCE_NEURAL, SOURCE_CLASSICAL = 0, 1
FLAG_CLASSICAL = 0x01  # frame flags bit 0: the estimate comes from the classical observer


@dataclass(frozen=True)
class AssuranceConfig:
    threshold: float | None = None  # None: monitor only
    frames: int = 3  # K: consecutive frames over the threshold before the switch
    dwell: int = 20  # probation window: frames under threshold / 2 (from a re-sync) before the switch back
    warmup: int = 20  # frames after a (re)start in which no alarm is raised
    floor: float = 1e-3  # RMS floor of the reference norm
    gate: float | None = None  # innovation gate G (None: off): a measurement this far off the prediction is not taken
    gate_hold: int = 20  # at most this many frames in a row are gated; the next is taken


def divergence(u_nn: np.ndarray, u_pde: np.ndarray, floor: float = 1e-3) -> float:
    """[nx, S] states: the relative RMS difference per field, averaged over the fields."""
    diff = np.asarray(u_nn, np.float32) - u_pde
    n = diff.shape[0]
    num = np.sqrt(np.einsum("ij,ij->j", diff, diff) / n)  # one pass each, float32: a monitor, not a metric
    ref = np.maximum(np.sqrt(np.einsum("ij,ij->j", u_pde, u_pde) / n), floor)
    return float((num / ref).mean())


class Shadow:
    """The PDE observer of one plant, fed the same accepted frames as the neural one, and
    the monitor's state machine.  `step(y)` after every accepted frame; `judge(u_nn)` for
    every estimate the neural observer releases, in order."""

    def __init__(self, classical, config: AssuranceConfig):
        self.pde, self.config = classical, config
        self.pending: collections.deque = collections.deque()  # PDE estimates awaiting the neural release
        self.in_fallback = False
        self.since_start = 0  # judged frames since the last (re)start
        self.over = 0
        self.window = 0  # frames into the current probation window
        self.window_max = 0.0
        self.counters = collections.Counter()
        self.divergences: collections.deque = collections.deque(maxlen=2000)
        self.step_s: collections.deque = collections.deque(maxlen=2000)
        self.last = float("nan")
        self.failing = False  # the PDE observer's latest step failed (health `degraded`)
        self.failure = ""  # why, one line
        self.gated_run = 0  # frames gated in a row
        self.taken_since_release = config.warmup  # frames taken since the gate last let a fault through
        self.carried: list | None = None  # the PDE estimates of a gated frame (stepped in `gate`)
        self.y_scale: collections.deque = collections.deque(maxlen=5)  # |y| of the last frames taken

    def restart(self, state=None) -> None:
        """The plant's observers start again (reset, gap): the shadow with them."""
        self.pde.reset(state)
        self.pending.clear()
        self.since_start = self.over = self.window = self.gated_run = 0
        self.taken_since_release = self.config.warmup
        self.window_max = 0.0
        self.y_scale.clear()
        self.carried = None

    def gate(self, values):
        """The frame's values as the observers should take them: as sent, or (innovation gate,
        module docstring) with the measurements replaced by the certified prediction."""
        cfg = self.config
        if cfg.gate is None:
            return values
        m = self.pde.info.measurements
        v = np.asarray(values, np.float64).reshape(-1)
        if self.gated_run >= cfg.gate_hold:  # held long enough: taken from here, re-armed after a warm-up
            self.counters["gate_released"] += 1
            self.gated_run, self.taken_since_release = 0, 0
        armed = self.since_start > cfg.warmup and self.taken_since_release >= cfg.warmup
        pred = self.pde.predicted(v) if armed else None
        if pred is not None and np.all(np.isfinite(pred)):
            scale = np.maximum(np.abs(pred[:m]), np.max(self.y_scale, axis=0) / 4 if self.y_scale else 0.0)
            r = np.max(np.abs(v[:m] - pred[:m]) / np.maximum(scale, 1e-30))
            if not r <= cfg.gate:  # NaN too
                self.gated_run += 1
                self.counters["gated"] += 1
                try:
                    self.carried, taken = self.pde.predict(v)
                except (ValueError, ArithmeticError):  # the model alone left the state's range: take the frame
                    self.carried = None
                    return values
                return taken.astype(np.asarray(values).dtype)
        self.gated_run = 0
        self.taken_since_release += 1
        self.y_scale.append(np.abs(v[:m]))
        return values

    def step(self, y) -> None:
        if self.carried is not None:  # a gated frame: the PDE observer stepped in `gate`
            self.pending.extend(self.carried)
            self.carried = None
            return
        t0 = time.perf_counter()
        try:
            self.pending.extend(self.pde.push(y))
            self.failing = False
        except Exception as e:  # noqa: BLE001 - e.g. arz's CFL check on a hostile stream
            self.counters["shadow_failed"] += 1
            self.failing, self.failure = True, str(e).splitlines()[0][:200] if str(e) else type(e).__name__
            self.pde.reset(None)
            self.pending.clear()
            self.pending.append(None)
        self.step_s.append(time.perf_counter() - t0)

    def judge(self, u_nn) -> tuple[float, np.ndarray | None, bool]:
        """(d_k, the PDE estimate for this frame, whether the neural observer must be
        re-synchronised to it now).  `in_fallback` then says which estimate goes out."""
        u_pde = self.pending.popleft() if self.pending else None
        if u_pde is None:
            return float("nan"), None, False
        d = divergence(u_nn, u_pde, self.config.floor)
        self.last = d
        self.divergences.append(d)
        self.since_start += 1
        cfg, resync = self.config, False
        if cfg.threshold is None or not np.isfinite(d):
            return d, u_pde, False
        if self.in_fallback:
            self.counters["fallback_frames"] += 1
            self.window += 1
            self.window_max = max(self.window_max, d)
            if self.window >= cfg.dwell:
                if self.window_max < cfg.threshold / 2:
                    self.in_fallback = False
                    self.counters["returns"] += 1
                self.window, self.window_max, resync = 0, 0.0, True
        elif self.since_start > cfg.warmup:
            self.over = self.over + 1 if d > cfg.threshold else 0
            if self.over >= cfg.frames:
                self.in_fallback, self.over, resync = True, 0, True
                self.window, self.window_max = 0, 0.0
                self.counters["alarms"] += 1
        return d, u_pde, resync

    def release(self, y, released: list, judge_first: bool, emit, monitor) -> tuple[np.ndarray | None, list]:
        """The release decision for one accepted frame: what goes out, with which flag, and
        when the neural observer re-syncs.  `released`: [(seq, t, u_nn, arrival)] the neural
        observer released for it; `judge_first` False (a recurrent estimate outside fallback)
        sends the neural estimate before the shadow steps (it never waits for it).  Calls
        `emit(seq, t, estimate, arrival, flags)` and `monitor(seq, t, d, source, u_nn, u_pde)`;
        returns (the state to re-sync the neural observer to, or None; [(seq, d, in_fallback)]
        at each switch)."""
        judge_first = judge_first or self.in_fallback
        if not judge_first:
            for seq, t, est, arrival in released:
                emit(seq, t, est, arrival, 0)
        self.step(y)
        resync_to, switches = None, []
        for seq, t, est, arrival in released:
            was_fallback = self.in_fallback
            d, u_pde, resync = self.judge(est)
            source = SOURCE_NEURAL
            if judge_first and (was_fallback or self.in_fallback):
                if u_pde is None:  # the certified observer failed on this frame: nothing certified to send
                    self.counters["withheld"] += 1
                    source = None
                else:
                    emit(seq, t, u_pde, arrival, FLAG_CLASSICAL)
                    source = SOURCE_CLASSICAL
            elif judge_first:
                emit(seq, t, est, arrival, 0)
            if source is not None:
                monitor(seq, t, d, source, est, u_pde)
            if resync:
                resync_to = u_pde
            if self.in_fallback != was_fallback:
                switches.append((seq, d, self.in_fallback))
        return resync_to, switches

    def status(self) -> dict:
        d = np.array([x for x in self.divergences if np.isfinite(x)])
        return {"divergence_last": self.last if np.isfinite(self.last) else None,
                "divergence_p50": float(np.percentile(d, 50)) if d.size else None,
                "divergence_max": float(d.max()) if d.size else None,
                "alarms": self.counters["alarms"], "returns": self.counters["returns"],
                "fallback_frames": self.counters["fallback_frames"], "shadow_failed": self.counters["shadow_failed"],
                "withheld": self.counters["withheld"], "gated": self.counters["gated"],
                "gate_released": self.counters["gate_released"],
                "shadow_step_us_p50": float(np.percentile(self.step_s, 50) * 1e6) if self.step_s else None,
                "threshold": self.config.threshold, "gate": self.config.gate}
