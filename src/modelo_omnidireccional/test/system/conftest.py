"""System-level fixtures: node executables started as their own processes."""
from __future__ import annotations

import os
import signal
import subprocess

import pytest
from ament_index_python.packages import get_package_prefix


def executable(name: str) -> str:
    """The installed console script, where `ros2 run modelo_omnidireccional NAME` finds it."""
    path = os.path.join(get_package_prefix('modelo_omnidireccional'), 'lib',
                        'modelo_omnidireccional', name)
    assert os.access(path, os.X_OK), f'{path} is not an executable: was the workspace built?'
    return path


@pytest.fixture
def processes():
    """Started processes; any still running at the end of the test is stopped, never orphaned."""
    started: list[subprocess.Popen] = []

    def start(name: str, *args: str, **kwargs) -> subprocess.Popen:
        proc = subprocess.Popen([executable(name), *args], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, **kwargs)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
