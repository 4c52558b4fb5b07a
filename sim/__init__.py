"""Simulation layer: the three benchmark plants with their backstepping PDE observers,
batched and streaming solvers, initial-condition samplers and dataset files.

numpy and scipy only; see `../spec/benchmarks.md` for the equations and checks.
"""
from __future__ import annotations

from sim.arz import Arz, CflError
from sim.base import Benchmark
from sim.rd_exp import RdExp
from sim.rd_pt import RdPt

__version__ = "0.1.0"

BENCHMARKS: dict[str, type[Benchmark]] = {"rd-exp": RdExp, "rd-pt": RdPt, "arz": Arz}


def make_benchmark(name: str, variant: str = "design", **kwargs) -> Benchmark:
    """A benchmark by name; kwargs are parameter overrides (and arz's rho_star)."""
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r} (choose from {', '.join(BENCHMARKS)})")
    return BENCHMARKS[name](variant=variant, **kwargs)


__all__ = ["BENCHMARKS", "Arz", "Benchmark", "CflError", "RdExp", "RdPt", "make_benchmark"]
