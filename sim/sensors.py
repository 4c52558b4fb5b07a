"""Real sensors (issue 39): a measurement as a sensor delivers it, and the PDE observer run on it.

A sensor spec, as `observer-sim generate BENCH --sensor SPEC` takes it:

    snr_db=30[,bits=12][,range=LO:HI][,drop=0.01][,jitter=S][,seed=N]

| key | what the sensor does (in this order) | default |
|---|---|---|
| `jitter` | samples frame k at t_k + d, d ~ N(0, S^2) clipped to +-h/2 (the value linearly interpolated between the plant's frames); the observer still takes it as t_k | 0 |
| `snr_db` | adds Gaussian noise, sigma = RMS / 10^(snr/20) per channel: the RMS of the clean channel over every instance and frame 1..K (a sensor has one noise floor, stated against the family's signal) | none |
| `bits` | an ADC: clips to `range` and rounds to the nearest of 2^bits levels | none |
| `range` | the ADC's range LO:HI (one for every channel) | each channel's clean min..max over the data, widened 5 % |
| `drop` | loses frame k >= 1 with this probability (frame 0, the observer's start, is kept); a lost frame is NaN in `y` | 0 |
| `seed` | the sensor's own random stream (independent of the plant's) | the dataset's seed + 1 |

`SensorSpec.parse` refuses a bad spec with one line naming the key.  `deliver` applies a spec
to clean measurements; `sim.simulate.observe` runs the PDE observer on what was delivered,
carrying the estimate over a lost frame on the model alone (`StreamingObserver.predict`, what
the runtime's innovation gate does).  A dataset's metadata keeps the spec under `sensor`, and
the sigma, range and levels it resolved to.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np


KEYS = ("snr_db", "bits", "range", "drop", "jitter", "seed")
BITS_MAX = 24  # beyond a float32's mantissa: no ADC to model


@dataclasses.dataclass(frozen=True)
class SensorSpec:
    snr_db: float | None = None
    bits: int | None = None
    range: tuple[float, float] | None = None
    drop: float = 0.0
    jitter: float = 0.0
    seed: int | None = None

    @classmethod
    def parse(cls, text: str) -> "SensorSpec":
        """`snr_db=30,bits=12,...` (module docstring); ValueError, one line, naming the key."""
        values: dict = {}
        for part in (p.strip() for p in str(text).split(",")):
            key, eq, value = part.partition("=")
            key = key.strip()
            if not eq or key not in KEYS:
                raise ValueError(f"--sensor: {part!r} is not KEY=VALUE with KEY one of {', '.join(KEYS)}")
            if key in values:
                raise ValueError(f"--sensor: {key} given twice")
            values[key] = _value(key, value.strip())
        if not values:
            raise ValueError("--sensor: empty (give e.g. snr_db=30)")
        if "range" in values and "bits" not in values:
            raise ValueError("--sensor: range is the ADC's: it needs bits")
        return cls(**values)

    def describe(self) -> str:
        """The spec back as the text `parse` takes."""
        parts = [f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in
                 (("snr_db", self.snr_db), ("bits", self.bits), ("drop", self.drop or None),
                  ("jitter", self.jitter or None), ("seed", self.seed)) if v is not None]
        if self.range is not None:
            parts.insert(2, f"range={self.range[0]:g}:{self.range[1]:g}")
        return ",".join(parts)


def _value(key: str, text: str):
    try:
        if key == "range":
            lo, sep, hi = text.partition(":")
            lo_v, hi_v = float(lo), float(hi)
            if not sep or not (math.isfinite(lo_v) and math.isfinite(hi_v) and lo_v < hi_v):
                raise ValueError
            return (lo_v, hi_v)
        if key in ("bits", "seed"):
            v = int(text)
            if key == "bits" and not 1 <= v <= BITS_MAX:
                raise ValueError
            if key == "seed" and not 0 <= v < 2**63:
                raise ValueError
            return v
        v = float(text)
    except ValueError:
        want = {"range": "LO:HI with LO < HI, finite", "bits": f"a whole number in 1..{BITS_MAX}",
                "seed": "a whole number >= 0"}.get(key, "a number")
        raise ValueError(f"--sensor: {key}={text!r} is not {want}") from None
    ok = {"snr_db": -40.0 <= v <= 200.0, "drop": 0.0 <= v < 1.0, "jitter": 0.0 <= v < 1e3}[key]
    if not (math.isfinite(v) and ok):
        limits = {"snr_db": "in [-40, 200] dB", "drop": "a probability in [0, 1)", "jitter": "seconds in [0, 1000)"}
        raise ValueError(f"--sensor: {key}={text} must be {limits[key]}")
    return v


@dataclasses.dataclass
class Delivered:
    y: np.ndarray  # [N, K+1, M] as delivered (NaN where a frame was lost)
    lost: np.ndarray  # [N, K+1] bool
    resolved: dict  # what the spec resolved to: sigma and range per channel, levels


def deliver(spec: SensorSpec, y: np.ndarray, h: float, seed: int) -> Delivered:
    """The clean measurements y [N, K+1, M] of frames spaced h as the sensor delivers them."""
    rng = np.random.default_rng(spec.seed if spec.seed is not None else seed + 1)
    y = np.asarray(y, np.float64)
    out = y.copy()
    resolved: dict = {}
    if spec.jitter > 0:  # when the plant is sampled: between the frames, linearly
        d = np.clip(rng.normal(0.0, spec.jitter, y.shape[:2]), -h / 2, h / 2) / h  # in frames
        d[:, 0] = 0.0
        ahead = np.concatenate([y[:, 1:], y[:, -1:]], axis=1) - y
        behind = y - np.concatenate([y[:, :1], y[:, :-1]], axis=1)
        out = y + np.where(d[..., None] >= 0, d[..., None] * ahead, d[..., None] * behind)
    if spec.snr_db is not None:
        rms = np.sqrt(np.mean(y[:, 1:] ** 2, axis=(0, 1)))  # [M]
        sigma = rms / 10 ** (spec.snr_db / 20)
        out = out + rng.standard_normal(out.shape) * sigma
        resolved["sigma"] = sigma.tolist()
    if spec.bits is not None:
        if spec.range is not None:
            lo, hi = np.full(y.shape[-1], spec.range[0]), np.full(y.shape[-1], spec.range[1])
        else:
            lo, hi = y.min(axis=(0, 1)), y.max(axis=(0, 1))
            pad = 0.05 * np.maximum(hi - lo, 1e-12)
            lo, hi = lo - pad, hi + pad
        step = (hi - lo) / (2**spec.bits - 1)
        out = lo + np.round((np.clip(out, lo, hi) - lo) / step) * step
        resolved.update(range=np.stack([lo, hi], axis=-1).tolist(), step=step.tolist())
    lost = np.zeros(y.shape[:2], bool)
    if spec.drop > 0:
        lost[:, 1:] = rng.random((y.shape[0], y.shape[1] - 1)) < spec.drop
        out[lost] = np.nan
    resolved["lost_frames"] = int(lost.sum())
    return Delivered(out, lost, resolved)


class LiveSensor:
    """A sensor frame by frame, for a loop (`sim.closed_loop.simulate_loop(sensor=...)`): the
    spec's noise, ADC and losses (no jitter: a loop's plant is sampled on its clock), with the
    noise floor and the ADC range of a stated reference signal (`rms`, `lo`, `hi` per channel:
    the open-loop family's, as `deliver` resolves them), its own random stream."""

    def __init__(self, spec: SensorSpec, rms: float, lo: float, hi: float, seed: int = 0):
        if spec.jitter:
            raise ValueError("--sensor jitter: not modelled in a loop (its plant is sampled on its clock)")
        self.spec, self.rng = spec, np.random.default_rng(spec.seed if spec.seed is not None else seed)
        self.sigma = None if spec.snr_db is None else rms / 10 ** (spec.snr_db / 20)
        if spec.bits is not None:
            self.lo, self.hi = spec.range if spec.range is not None else (lo, hi)
            self.step = (self.hi - self.lo) / (2**spec.bits - 1)

    def __call__(self, y: np.ndarray, k: int) -> np.ndarray:
        y = np.asarray(y, np.float64).copy()
        if self.sigma is not None:
            y = y + self.rng.standard_normal(y.shape) * self.sigma
        if self.spec.bits is not None:
            y = self.lo + np.round((np.clip(y, self.lo, self.hi) - self.lo) / self.step) * self.step
        if self.spec.drop > 0 and k > 0:
            y[self.rng.random(y.shape) < self.spec.drop] = np.nan
        return y
