"""One BLAS thread per process.

Every process of the fleet is one robot (or the plant, or the orchestrator) working on
3×3 to 40×40 matrices: a BLAS thread pool only adds start-up and hand-off costs, and with
several processes per core the pools fight over the cores (a 5×5 matrix exponential took
11–16 µs on one thread and up to 4 ms with the default pool on a loaded 2-core machine,
benchmarks/results.md). Entry points call this before numpy is imported; a value the user
set in the environment wins.
"""

import os

_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_blas() -> None:
    for name in _VARIABLES:
        os.environ.setdefault(name, "1")
