"""The executables' entry points (nodes/entry.py): a stop signal that arrives while a node is
still starting (importing rclpy, declaring its parameters) ends it with status 0 and no
traceback, as one that arrives once it spins does; without the entry point's handler the same
signal ends it with a KeyboardInterrupt. And the shared runner's stops: further SIGINTs ignored
once stopping, and a teardown hung holding the GIL ended at SIGTERM with its stacks printed."""
import subprocess
import sys
import threading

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


# The shared node runner's stop signals (ros/node_main.StopSignals), in a process of its own.
STOP_THEN_MORE = '''
import os, signal
from modelo_omnidireccional.ros.node_main import StopSignals
previous = signal.getsignal(signal.SIGINT)
with StopSignals(ignore_sigint_once_stopped=True) as stop:
    pass
assert not stop and signal.getsignal(signal.SIGINT) is previous
with StopSignals(ignore_sigint_once_stopped=True) as stop:
    os.kill(os.getpid(), signal.SIGINT)
    assert stop and stop.name == 'SIGINT'
assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
os.kill(os.getpid(), signal.SIGINT)
'''


def test_once_stopped_a_node_ignores_more_sigints_from_its_handler_on():
    """A node stopping on SIGINT goes on getting them (a terminal's Ctrl-C, then ros2 launch's
    own): leaving the stop handler puts SIGINT straight to ignored, never back to Python's
    KeyboardInterrupt handler first, where one arriving in between ended the node with -2
    (seen under load); without a signal the previous handler comes back."""
    done = subprocess.run([sys.executable, '-c', STOP_THEN_MORE], capture_output=True,
                          text=True, timeout=30)
    assert done.returncode == 0, done.stderr


def test_every_executable_has_its_entry_point():
    from modelo_omnidireccional import launching
    from modelo_omnidireccional.nodes import entry
    for executable in (launching.SIMULATOR, *launching.NODES):
        assert callable(getattr(entry, executable)), executable


# A node whose teardown hangs in C code that holds the GIL, as the middleware's now and then
# does when a whole graph stops at once: neither its watchdog nor any Python handler can run.
HANGS_IN_TEARDOWN = '''
import ctypes, os, signal, sys
from rclpy.node import Node
from modelo_omnidireccional.ros import node_main

class HangsInTeardown(Node):
    def __init__(self):
        super().__init__('hangs_in_teardown')
        self.create_timer(0.01, self.stop_myself)

    def stop_myself(self):
        os.kill(os.getpid(), signal.SIGINT)

    def destroy_node(self):
        print('tearing down', flush=True)
        ctypes.PyDLL(None).sleep(60)

sys.exit(node_main.run(HangsInTeardown, 'hangs'))
'''


def test_a_teardown_stuck_holding_the_gil_ends_at_sigterm_and_says_where():
    """The supervisor's next step after SIGINT (SIGTERM) ends it by the default action, and
    every thread's stack is printed first: the one place the hang can be read from."""
    proc = subprocess.Popen([sys.executable, '-c', HANGS_IN_TEARDOWN], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    bound = threading.Timer(60.0, proc.kill)     # the readline below is bounded by this
    bound.start()
    try:
        assert proc.stdout.readline() == 'tearing down\n', proc.communicate(timeout=30)
        proc.terminate()
        _, stderr = proc.communicate(timeout=30)
    finally:
        bound.cancel()
        proc.kill()
    assert proc.returncode == -15, stderr
    assert 'in destroy_node' in stderr and 'in _run' in stderr, stderr
