"""Imported before numpy: one BLAS thread unless the environment already says otherwise.

The daemon's worker is one thread and its matrices are ~100 x 100: BLAS threads only contend
with the other work on the box (measured: a parameter-varying plant's propagator build 7.5 ms
with OpenBLAS's default threads on a loaded 2-core machine, 1.7 ms with one).  The CLI and the
benchmarks that measure the daemon's path import this first.
"""
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
