"""The machine a run was measured on, and its speed reference."""
from __future__ import annotations

import os
import platform
import time

import numpy as np

from .common import median_of_repeats


def machine_info() -> dict:
    import numpy
    try:
        import filterpy
        filterpy_version = filterpy.__version__
    except ImportError:
        filterpy_version = None
    return {'python': platform.python_version(), 'machine': platform.machine(),
            'system': f'{platform.system()} {platform.release()}',
            'cpus': os.cpu_count(), 'load_average': list(os.getloadavg()),
            'numpy': numpy.__version__, 'filterpy': filterpy_version}


def machine_reference(repeats: int = 5) -> dict:
    """[us] two fixed workloads that say how fast this machine runs the kind of code timed
    here, so figures from different machines (or sessions on a shared one) can be compared:
    'numpy_call', one np.add of two 3-vectors (the per-call overhead that bounds the EKF,
    the detector and the pipeline on these small arrays), and 'python_loop', 1000 float
    multiply-adds in a plain Python loop. Medians of repeats."""
    a, b = np.ones(3), np.full(3, 0.5)
    calls = 20000

    def numpy_call() -> float:
        start = time.perf_counter()
        for _ in range(calls):
            np.add(a, b)
        return (time.perf_counter() - start) / calls * 1e6

    def python_loop() -> float:
        start = time.perf_counter()
        total, x = 0.0, 1.000001
        for _ in range(1000):
            total = total * x + 0.5
        return (time.perf_counter() - start) * 1e6

    return {'numpy_call': median_of_repeats(numpy_call, repeats, 1),
            'python_loop': median_of_repeats(python_loop, repeats * 20, 5)}
