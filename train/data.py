"""Datasets as tensors for training and evaluation, read through `sim.dataset`."""
from __future__ import annotations

import numpy as np
import torch

from sim import BENCHMARKS
from sim.dataset import DatasetError, load


LABELS = ("pde", "truth")


class ObserverData:
    """One dataset file: u, u_hat [N, K+1, nx, S], y [N, K+1, M (+ P)] as float32 tensors.
    A dataset with inputs (closed-loop data) has them after the measurements in y, as the
    measurement frame carries them: the models take them as further measurement channels."""

    def __init__(self, path, benchmark: str | None = None, max_instances: int | None = None, label: str = "pde"):
        """`label`: the targets, "pde" (u_hat, the PDE observer's estimates) or "truth" (u);
        rollouts start from u_hat either way (frame 0: the observer's initial estimate)."""
        if label not in LABELS:
            raise DatasetError(f"label must be one of {', '.join(LABELS)}, got {label!r}")
        ds = load(path)
        if np.isnan(ds.y).any():
            raise DatasetError(f"{path}: lost frames (NaN in y, a sensor's drop): a model trains on delivered "
                               "frames only; the runtime carries a lost frame on the model (drop=0 for training)")
        if benchmark is not None and ds.benchmark != benchmark:
            raise DatasetError(f"{path}: holds {ds.benchmark} data, not {benchmark}")
        sl = slice(None, max_instances)
        self.path, self.meta, self.benchmark = str(path), ds.meta, ds.benchmark
        self.u = torch.from_numpy(ds.u[sl])
        self.u_hat = torch.from_numpy(ds.u_hat[sl])
        self.label = label
        self.input_names = list(ds.meta.get("input_names") or [])
        self.y = torch.from_numpy(ds.y[sl] if ds.inputs is None else np.concatenate([ds.y, ds.inputs], axis=-1)[sl])
        self.x, self.t, self.h = ds.x, ds.t, ds.h
        self.params = {k: v[sl] for k, v in ds.params.items()}
        # functional coefficients (rd-var's lam): [N, K+1, nx, P] per frame (a constant one is
        # repeated over the frames as a view), the conditioned model's extra channels
        self.coeff_names = list(ds.meta.get("coeff_names") or [])
        self.coeffs = None
        if ds.coeffs is not None:
            c = torch.from_numpy(ds.coeffs[sl].astype(np.float32))
            self.coeffs = c if c.ndim == 4 else c[:, None].expand(-1, len(ds.t), -1, -1)
        # each instance's start time (a window of a long closed loop of a time-varying observer)
        self.t_start = torch.from_numpy(np.zeros(ds.n) if ds.t_start is None else ds.t_start)[sl].float()
        self.time_varying = BENCHMARKS[ds.benchmark].time_varying
        self.global_n, self.rank, self.world = self.u_hat.shape[0], 0, 1

    def keep_shard(self, rank: int, world: int) -> None:
        """Distributed training: keep only this rank's instances (global index i with
        i % world == rank).  Batches are still drawn over all `global_n` instances, and
        `local(idx)` says which of a batch's entries this rank holds."""
        self.rank, self.world = rank, world
        self.u, self.u_hat, self.y = self.u[rank::world], self.u_hat[rank::world], self.y[rank::world]
        self.params = {k: v[rank::world] for k, v in self.params.items()}
        self.t_start = self.t_start[rank::world]
        if self.coeffs is not None:
            self.coeffs = self.coeffs[rank::world]

    def local(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mask over the entries of global indices `idx` this rank holds, their local rows)."""
        mask = idx % self.world == self.rank
        return mask, idx[mask] // self.world

    @property
    def target(self) -> torch.Tensor:
        """What the model is fitted to and scored against: u_hat, or u for `label` truth."""
        return self.u if self.label == "truth" else self.u_hat

    @property
    def n(self) -> int:
        return self.u_hat.shape[0]

    @property
    def frames(self) -> int:  # K
        return self.u_hat.shape[1] - 1

    @property
    def shape(self) -> tuple[int, int, int]:  # nx, S, M
        return self.u_hat.shape[2], self.u_hat.shape[3], self.y.shape[2]

    def start_times(self, rows, starts) -> torch.Tensor:
        """The times of frames `starts` of instances `rows` (their `t_start` plus the frame's)."""
        return self.t_start[rows] + starts.float() * self.h

    def coeffs_of(self, rows, frames=None):
        """Coefficients of instances `rows` at frames `frames` (None: all), or None."""
        if self.coeffs is None:
            return None
        return self.coeffs[rows] if frames is None else self.coeffs[rows, frames]

    def check_compatible(self, other: "ObserverData") -> None:
        if other.coeff_names != self.coeff_names:
            raise DatasetError(f"{other.path}: coefficients {other.coeff_names or 'none'} do not match {self.path}'s "
                               f"{self.coeff_names or 'none'}")
        if other.input_names != self.input_names:
            raise DatasetError(f"{other.path}: inputs {other.input_names or 'none'} do not match {self.path}'s "
                               f"{self.input_names or 'none'}")
        if other.benchmark != self.benchmark or other.shape != self.shape or other.frames != self.frames:
            raise DatasetError(f"{other.path}: {other.benchmark} {other.shape} x {other.frames} frames does not match "
                               f"{self.path}: {self.benchmark} {self.shape} x {self.frames} frames")


def rel_l2_per_field(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per instance and state channel: ||pred - target|| / ||target|| over all frames and
    nodes; [B, S].  (arz: rho and v separately, as the spec asks.)"""
    dims = tuple(range(1, pred.ndim - 1))
    return (pred - target).square().sum(dims).sqrt() / target.square().sum(dims).sqrt().clamp_min(1e-12)
