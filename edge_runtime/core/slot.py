"""The model a daemon serves, as one swappable unit: `ModelSlot` holds the model's contract
(`ModelInfo`), its runner (one onnxruntime session for every plant, or none for the
classical backend) and the factories of a plant's observer and shadow.

Only the worker swaps the daemon's slot, between two rounds (`Daemon.swap_model` asks; the
worker applies it before its next round): every plant's observer is rebuilt from the new
slot and continues from its last estimate and frame count, so no frame is lost and no
plant restarts.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from edge_runtime.core.assurance import AssuranceConfig, Shadow
from edge_runtime.core.gains import GainsRunner, read_gains
from edge_runtime.core.model import ModelInfo
from edge_runtime.core.observers import Classical, make_observer
from edge_runtime.core.runner import OnnxRunner
from sim import BENCHMARKS


@dataclass
class ModelSlot:
    info: ModelInfo
    runner: OnnxRunner | None  # None: the classical backend
    backend: str = "onnx"
    hop: int | None = None
    assurance: AssuranceConfig | None = None  # None: no shadow
    gains_runner: object | None = None  # the neural-gains backend's GainsRunner (edge_runtime.core.gains)
    anchor: bool = False  # onnx: each plant's step anchored at its equilibrium (observers.RecurrentOnnx)

    @classmethod
    def build(cls, info: ModelInfo, backend: str = "onnx", hop: int | None = None, threads: int = 1,
              assurance: AssuranceConfig | None = None, runner: OnnxRunner | None = None,
              gains: str | None = None, anchor: bool = False) -> "ModelSlot":
        """A slot with its own runner (`threads` intra-op threads), unless one is given; the
        neural-gains backend opens the gains model `gains` (default: `<benchmark>-gains`)."""
        if backend == "neural-gains":
            return cls(info, None, backend, hop, assurance, GainsRunner(cls.check_gains(info, gains), threads))
        if backend == "onnx" and runner is None:
            runner = OnnxRunner(info, threads=threads)
        return cls(info, None if backend == "classical" else runner, backend, hop, assurance, anchor=anchor)

    @staticmethod
    def check_gains(info: ModelInfo, gains: str | None):
        """The gains model (`edge_runtime.core.gains.GainsInfo`) the neural-gains backend would run for
        `info`'s plants, or ValueError: the model takes no coefficients, the gains model does not
        load or does not fit its grid and coefficients."""

        if not info.coeff_names:
            raise ValueError(f"--backend neural-gains serves parameter-varying plants: {info.path.name} takes no "
                             "coefficients")

        if info.benchmark in BENCHMARKS and not BENCHMARKS[info.benchmark].kernel_gains:
            raise ValueError(f"--backend neural-gains: {info.benchmark}'s observer gains are closed form in its "
                             "coefficients (no kernel to solve); --backend classical computes them")
        g = read_gains(gains or f"{info.benchmark}-gains")
        if g.nx != info.nx or g.coeff_names != info.coeff_names:
            raise ValueError(f"gains model {g.path.name} ({g.nx} nodes, {g.coeff_names}) does not fit "
                             f"{info.path.name} ({info.nx} nodes, {info.coeff_names})")
        return g

    def coeff_ranges(self) -> dict:
        """The coefficients' admitted range: the model's training range, within the gains
        model's too (neural-gains)."""
        ranges = dict(self.info.coeff_range)
        if self.gains_runner is not None:
            g = self.gains_runner.info.coeff_range
            ranges = {k: [max(v[0], g[k][0]), min(v[1], g[k][1])] for k, v in ranges.items()}
        return ranges

    def warm_up(self) -> float:
        """One step (or window) of the model on the initial estimate and zero measurements,
        outside any plant: the session's first call allocates.  Seconds it took."""
        t0, info = time.perf_counter(), self.info
        u0 = info.initial_estimate()[None].astype(np.float32)
        if self.runner is None:
            return 0.0  # the classical backend builds its propagators per plant, on its first frame
        if info.kind == "recurrent":
            coeffs = np.zeros((1, info.nx, len(info.coeff_names)), np.float32) if info.coeff_names else None
            self.runner.step(u0, np.zeros((1, info.frame_width), np.float32), None, coeffs)
        else:
            self.runner.window(u0, np.zeros((1, info.window, info.frame_width), np.float32))
        return time.perf_counter() - t0

    def observer(self):
        """A new plant's observer; plants of one slot share its runner (stepped together)."""
        return make_observer(self.info, self.backend, self.hop, runner=self.runner, gains_runner=self.gains_runner,
                             anchor=self.anchor)

    def shadow(self) -> Shadow | None:
        return Shadow(Classical(self.info), self.assurance) if self.assurance is not None else None

    def continue_from(self, old):
        """This slot's observer for a plant, continuing where `old` is: its last estimate and
        frame count (the clock of time-varying models)."""
        new = self.observer()
        new.reset(old.state)
        new.frame = old.frame
        new.from_stream = False
        if old.coeffs is not None:  # a parameter-varying plant keeps its coefficients
            new.set_coeffs(old.coeffs)
        if hasattr(old, "pending") and hasattr(new, "pending"):  # a feed-forward window part filled
            new.pending = list(old.pending)
        return new
