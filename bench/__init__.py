"""The ``make bench`` harness (``python -m bench.run_all``) and the benchmarks it runs.

Nothing is imported here: :mod:`bench.common` must pin the BLAS threads before numpy loads.
One-off measurements live in :mod:`bench.experiments` (index: bench/experiments/README.md).
"""
