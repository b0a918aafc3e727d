"""Seeded runs of a statistical test spread over the machine's cores. Each run is a pure
function of its configuration (its seed included), so the results are those of a loop, in
the same order; only the wall time changes."""
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

from modelo_omnidireccional.offline.bags import typestore
from modelo_omnidireccional.offline.pipeline import run_pipeline


def run_pipelines(configs) -> list:
    """run_pipeline(config) for each of configs, in worker processes ('spawn': a fresh
    interpreter, so nothing of the test session, DDS threads included, is inherited)."""
    configs = list(configs)
    workers = min(len(configs), os.cpu_count() or 1)
    if workers <= 1:
        return [run_pipeline(config) for config in configs]
    typestore()   # a trace holds the EKF's input messages, of the types this registers
    context = multiprocessing.get_context('spawn')
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        return list(pool.map(run_pipeline, configs))
