"""Model configurations and training profiles.

`paper` reproduces the paper's models and recipe; `cpu` is the recipe for a 2-core
machine (found by measurement, see docs/results.md); `cpu-long` is the same model trained for
hours across sessions (resumed from its checkpoint, results/long-runs.md); `smoke` runs in
seconds for tests.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

KINDS = ("feedforward", "recurrent", "lstm")
PROFILES = ("paper", "cpu", "cpu-long", "smoke")


@dataclass(frozen=True)
class ModelConfig:
    kind: str
    modes: int = 16  # recurrent FNO1d modes; feedforward: modes along x and t
    width: int = 64
    layers: int = 4
    head: int = 128
    padding: int = 9  # feedforward FNO2d only
    residual: bool = False  # predict the increment over the input estimate
    time_channel: bool = True  # time-varying observers (rd-pt) see t as a channel
    # recurrent: scale-equivariant, G(a u, a y) = a G(u, y) for a > 0 (the observers are linear):
    # the network sees its inputs divided by their RMS, the output is scaled back, so one model
    # serves every amplitude (a closed loop decays through decades; issue 21)
    homogeneous: bool = False
    hidden: int = 1000  # lstm
    window: int | None = None  # feedforward: frames per window (None: the whole horizon)


@dataclass(frozen=True)
class TrainConfig:
    epochs: int
    batch: int
    lr: float = 1e-3
    weight_decay: float = 1e-4
    lr_step: int = 100  # epochs between halvings
    lr_gamma: float = 0.5
    scheduler: str = "step"  # "step" (the paper) or "cosine"
    rollout: int = 1  # recurrent/lstm: steps unrolled in training (1 = teacher forcing)
    rollout_growth: int = 0  # epochs per +1 step of the rollout curriculum (0: fixed)
    max_train: int | None = None  # use at most this many training instances
    max_minutes: float | None = None  # stop (checkpointed) after this wall time
    max_batches: int | None = None  # cap on optimiser steps per epoch (smoke runs)
    coarse_epochs: int = 0  # feed-forward: the first epochs train on every `coarse_stride`-th node and frame
    coarse_stride: int = 2
    seed: int = 0
    # what the model learns to output: "pde" (the PDE observer, the paper's and the default) or
    # "truth" (the true state; issue 39: noisy-sensor data, where the PDE observer is not the best)
    label: str = "pde"


@dataclass(frozen=True)
class Profile:
    model: ModelConfig
    train: TrainConfig
    notes: str = ""

    def to_dict(self) -> dict:
        return {"model": asdict(self.model), "train": asdict(self.train), "notes": self.notes}


_PAPER_MODEL = {
    "feedforward": ModelConfig("feedforward", modes=12, width=32, padding=9, time_channel=False),
    "recurrent": ModelConfig("recurrent", modes=16, width=64, time_channel=False),
    "lstm": ModelConfig("lstm", hidden=1000, time_channel=False),
}

_CPU_MODEL = {
    "feedforward": ModelConfig("feedforward", modes=12, width=24, padding=9),
    "recurrent": ModelConfig("recurrent", modes=16, width=32, residual=True),
    "lstm": ModelConfig("lstm", hidden=256),
}

# measured on this machine, one thread each (two runs share the two cores): feed-forward
# ~45 s per epoch of 1000 instances, recurrent ~60 s per epoch of 1000 x 100 steps
_CPU_TRAIN = {
    "feedforward": TrainConfig(epochs=60, batch=10, scheduler="cosine", max_minutes=58),
    "recurrent": TrainConfig(epochs=45, batch=20, scheduler="cosine", rollout=1, rollout_growth=4,
                             max_minutes=58),
    "lstm": TrainConfig(epochs=40, batch=20, scheduler="cosine", max_minutes=20),
}


# the shipped runs (edge_runtime/models), their one home (scripts/reproduce.sh trains with these):
# per benchmark and kind where they differ from _CPU_TRAIN.  arz feed-forward: ~60 s an epoch
# on one core, 115 epochs let the cosine schedule end inside the budget (8.65e-3; 28 epochs gave
# 9.95e-3); the recurrent rd-pt and arz runs end their schedules inside 80 minutes.
_CPU_SHIPPED = {
    ("arz", "feedforward"): {"epochs": 115, "max_minutes": 135},
    ("arz", "recurrent"): {"epochs": 30, "max_minutes": 80},
    ("rd-pt", "recurrent"): {"epochs": 45, "max_minutes": 80},
}


# cpu-long (issue 38): the cpu models' curves (results/*-curve.png) were still falling when their
# cosine schedules ended, with train loss equal to test error: under-fitted by the time budget, not
# by the model's size.  So the same models, a schedule five times longer (no wall-time cap: the run
# is resumed session after session), and feed-forward's first epochs on the half grid (a quarter
# of the cost each; the curves' first half-hour is the coarse fit that needs no fine grid).
_CPU_LONG_TRAIN = {
    "feedforward": TrainConfig(epochs=240, batch=10, scheduler="cosine", coarse_epochs=40),
    "recurrent": TrainConfig(epochs=150, batch=20, scheduler="cosine", rollout=1, rollout_growth=8),
    "lstm": TrainConfig(epochs=120, batch=20, scheduler="cosine"),
}


def profile(name: str, kind: str, benchmark: str) -> Profile:
    if kind not in KINDS:
        raise ValueError(f"unknown model kind {kind!r} (choose from {', '.join(KINDS)})")
    if name == "paper":
        # the paper's recurrent and LSTM models were trained with teacher forcing
        return Profile(_PAPER_MODEL[kind], TrainConfig(epochs=500, batch=20), "the paper's recipe")
    if name == "cpu":
        train = replace(_CPU_TRAIN[kind], **_CPU_SHIPPED.get((benchmark, kind), {}))
        return Profile(_CPU_MODEL[kind], train, "2-core CPU recipe")
    if name == "cpu-long":
        return Profile(_CPU_MODEL[kind], _CPU_LONG_TRAIN[kind], "2-core CPU, hours across sessions")
    if name == "smoke":
        tiny = ModelConfig(kind, modes=4, width=8, layers=2, head=16, padding=2, hidden=16, residual=kind == "recurrent")
        return Profile(tiny, TrainConfig(epochs=3, batch=4, lr=3e-3, max_train=16, rollout=2, max_batches=6), "seconds, for tests")
    raise ValueError(f"unknown profile {name!r} (choose from {', '.join(PROFILES)})")
