"""Simulation layer: the three benchmark plants with their backstepping PDE observers,
batched and streaming solvers, initial-condition samplers and dataset files.

numpy and scipy only; the equations, the corrections to the paper and the checks with known
answers are summarised in the README ("The benchmarks") and tested in tests/test_<benchmark>.py.
"""
from __future__ import annotations

from sim.arz import Arz, CflError
from sim.base import Benchmark
from sim.rd_exp import RdExp
from sim.rd_pt import RdPt

from importlib.metadata import PackageNotFoundError, version as _version

try:  # one home for the version: pyproject.toml
    __version__ = _version("edge-observer")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

BENCHMARKS: dict[str, type[Benchmark]] = {"rd-exp": RdExp, "rd-pt": RdPt, "arz": Arz}


def make_benchmark(name: str, variant: str = "design", **kwargs) -> Benchmark:
    """A benchmark by name; kwargs are parameter overrides (and arz's rho_star)."""
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r} (choose from {', '.join(BENCHMARKS)})")
    return BENCHMARKS[name](variant=variant, **kwargs)


__all__ = ["BENCHMARKS", "Arz", "Benchmark", "CflError", "RdExp", "RdPt", "make_benchmark"]
