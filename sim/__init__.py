"""Simulation layer: the benchmark plants (the paper's three, two parameter-varying ones, and plug-ins)
with their backstepping PDE observers,
batched and streaming solvers, initial-condition samplers and dataset files.

numpy and scipy only; the equations, the corrections to the paper and the checks with known
answers are summarised in docs/training.md ("The benchmarks") and tested in tests/test_<benchmark>.py.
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

ENTRY_POINT_GROUP = "edge_observer.benchmarks"
BENCHMARKS: dict[str, type[Benchmark]] = {"rd-exp": RdExp, "rd-pt": RdPt, "arz": Arz}
DEFAULT_BENCHMARK = "rd-exp"  # the tour's and the Python API's default (the paper's first benchmark)


def register_benchmark(cls: type[Benchmark], name: str | None = None) -> type[Benchmark]:
    """Make a benchmark known to every layer (generate, train, export, the runtime)."""
    BENCHMARKS[name or cls.name] = cls
    return cls


def _load_plugins() -> None:
    """Installed packages add benchmarks through the entry-point group
    `edge_observer.benchmarks` (name = "module:Class"); the built-ins are listed there too."""
    import warnings
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in BENCHMARKS:
            continue
        try:
            register_benchmark(ep.load(), ep.name)
        except Exception as e:  # noqa: BLE001 - a broken plug-in must not break the package
            warnings.warn(f"benchmark plug-in {ep.name!r} ({ep.value}) not loaded: {e}", stacklevel=2)


_load_plugins()


def make_benchmark(name: str, variant: str = "design", **kwargs) -> Benchmark:
    """A benchmark by name; kwargs are parameter overrides (and arz's rho_star)."""
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r} (choose from {', '.join(BENCHMARKS)})")
    return BENCHMARKS[name](variant=variant, **kwargs)


__all__ = ["BENCHMARKS", "DEFAULT_BENCHMARK", "Arz", "Benchmark", "CflError", "RdExp", "RdPt", "make_benchmark", "register_benchmark"]
