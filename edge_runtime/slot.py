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

from edge_runtime.assurance import AssuranceConfig, Shadow
from edge_runtime.model import ModelInfo
from edge_runtime.observers import Classical, make_observer
from edge_runtime.runner import OnnxRunner


@dataclass
class ModelSlot:
    info: ModelInfo
    runner: OnnxRunner | None  # None: the classical backend
    backend: str = "onnx"
    hop: int | None = None
    assurance: AssuranceConfig | None = None  # None: no shadow

    @classmethod
    def build(cls, info: ModelInfo, backend: str = "onnx", hop: int | None = None, threads: int = 1,
              assurance: AssuranceConfig | None = None, runner: OnnxRunner | None = None) -> "ModelSlot":
        """A slot with its own runner (`threads` intra-op threads), unless one is given."""
        if backend != "classical" and runner is None:
            runner = OnnxRunner(info, threads=threads)
        return cls(info, None if backend == "classical" else runner, backend, hop, assurance)

    def warm_up(self) -> float:
        """One step (or window) of the model on the initial estimate and zero measurements,
        outside any plant: the session's first call allocates.  Seconds it took."""
        t0, info = time.perf_counter(), self.info
        u0 = info.initial_estimate()[None].astype(np.float32)
        if self.runner is None:
            return 0.0  # the classical backend builds its propagators per plant, on its first frame
        if info.kind == "recurrent":
            self.runner.step(u0, np.zeros((1, info.frame_width), np.float32))
        else:
            self.runner.window(u0, np.zeros((1, info.window, info.frame_width), np.float32))
        return time.perf_counter() - t0

    def observer(self):
        """A new plant's observer; plants of one slot share its runner (stepped together)."""
        return make_observer(self.info, self.backend, self.hop, runner=self.runner)

    def shadow(self) -> Shadow | None:
        return Shadow(Classical(self.info), self.assurance) if self.assurance is not None else None

    def continue_from(self, old):
        """This slot's observer for a plant, continuing where `old` is: its last estimate and
        frame count (the clock of time-varying models)."""
        new = self.observer()
        new.reset(old.state)
        new.frame = old.frame
        new.from_stream = False
        if hasattr(old, "pending") and hasattr(new, "pending"):  # a feed-forward window part filled
            new.pending = list(old.pending)
        return new
