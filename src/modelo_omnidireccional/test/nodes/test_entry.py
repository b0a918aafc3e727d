"""The executables' entry points (nodes/entry.py): a stop signal that arrives while a node is
still starting (importing rclpy, declaring its parameters) ends it with status 0 and no
traceback, as one that arrives once it spins does; without the entry point's handler the same
signal ends it with a KeyboardInterrupt."""
import subprocess
import sys

import pytest

# A node module whose main is interrupted while it starts: the signal is sent to the process
# itself, so it is delivered at a known point, not after some wall time.
SLOW_START = '''
import os, signal, sys, time, types
from modelo_omnidireccional.nodes import entry
module = types.ModuleType('modelo_omnidireccional.nodes.slow_start')
def main():
    os.kill(os.getpid(), signal.{sig})
    time.sleep(10)
    return 3
module.main = main
sys.modules['modelo_omnidireccional.nodes.slow_start'] = module
sys.exit(entry._main('slow_start') if {wrapped} else main())
'''


@pytest.mark.parametrize('sig', ['SIGINT', 'SIGTERM'])
def test_a_stop_while_a_node_starts_is_a_clean_exit(sig):
    done = subprocess.run([sys.executable, '-c', SLOW_START.format(sig=sig, wrapped=True)],
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    assert 'Traceback' not in done.stderr


def test_without_the_entry_points_handler_the_same_stop_is_a_failure():
    done = subprocess.run([sys.executable, '-c', SLOW_START.format(sig='SIGINT', wrapped=False)],
                          capture_output=True, text=True, timeout=30)
    assert done.returncode != 0 and 'KeyboardInterrupt' in done.stderr


def test_every_executable_has_its_entry_point():
    from modelo_omnidireccional import launching
    from modelo_omnidireccional.nodes import entry
    for executable in (launching.SIMULATOR, *launching.NODES):
        assert callable(getattr(entry, executable)), executable
