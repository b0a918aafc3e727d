"""The one `main()` every node executable shares: init, spin, and clean exits.

A node whose parameters are invalid at start-up stops with one line naming the parameter and
the reason, and exit status 2; Ctrl-C and SIGTERM end it cleanly with status 0.

Signals are handled here, not by rclpy's default handlers: those shut the context down from
inside whatever callback the signal interrupts, and a shutdown from within a callback can
deadlock (ros2/rclpy#944, #1646). We saw it: under load the simulator, which spends most of its
time in its stepping timer, now and then ignored SIGINT and SIGTERM until killed. Here a signal
only sets a flag; the spin loop returns to Python at least every SPIN_PERIOD to look at it, and
the node is destroyed and the context shut down outside any callback.

Even so, the middleware can hang in its teardown now and then when a whole graph stops at once
(seen about once in ten loaded `./omni up` stops with Fast DDS; cf. eProsima/Fast-DDS#235,
ros2/rclpy#456). So the first stop signal also arms a watchdog: if the process is still alive
STOP_GRACE later, it prints every thread's stack (where it hung) and one line, and exits. When
the hang holds the GIL the watchdog cannot run either; the first signal therefore also gives
SIGTERM back its default action, so a supervisor's SIGTERM (`./omni up` sends one after 10 s)
still ends the process, with the status "terminated by SIGTERM", after faulthandler (which
needs no GIL) has printed every thread's Python stack: where it hung. Once stopping, further
SIGINTs are ignored to the end of the process (a Ctrl-C reaches a launched node twice: from
the terminal and from ros2 launch).
"""
from __future__ import annotations

import faulthandler
import inspect
import os
import signal
import sys
import threading
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from .lockstep import LockstepParticipant
from .params import ParameterError

SPIN_PERIOD = 0.1   # [s] longest wait before a pending stop signal is seen
STOP_GRACE = 5.0    # [s] from the stop signal to a forced exit (below supervisors' 10 s)

# rclpy raises this from the executor when a received message cannot be turned into its
# Python type (seen once under heavy load; cf. ros2/rclpy#848, ros/joint_state_publisher#117).
# The message is lost either way; the node must not be.
_UNTAKEABLE = 'to Python object'


def _spin(executor, node, stop: StopSignals, participant: LockstepParticipant | None) -> None:
    dropped = 0
    while not stop and getattr(node, 'exit_status', None) is None:
        try:
            if participant is None:
                executor.spin_once(timeout_sec=SPIN_PERIOD)
            else:
                before = participant.activity
                executor.spin_once(timeout_sec=SPIN_PERIOD)
                participant.settle(executor, idle=participant.activity == before)
        except RuntimeError as exc:
            if _UNTAKEABLE not in str(exc):
                raise
            dropped += 1
            node.get_logger().warning(f'a received message could not be read and was dropped '
                                      f'({dropped} so far): {exc}', throttle_duration_sec=5.0)


class StopSignals:
    """SIGINT and SIGTERM set a flag instead of rclpy's handlers (which shut the context down
    from inside whatever callback the signal interrupts): the work then ends in order. True
    once a signal came; `name` is the first one's; on_signal(name, count) is called at each
    (a second Ctrl-C may hurry a stop). The previous handlers come back on leaving; with
    `ignore_sigint_once_stopped`, SIGINT is ignored instead once a signal came (it is then put
    in place of this handler directly, so no SIGINT finds the previous one in between)."""

    def __init__(self, on_signal: Callable[[str, int], None] | None = None,
                 ignore_sigint_once_stopped: bool = False):
        self.name: str | None = None
        self.count = 0
        self._on_signal = on_signal
        self._ignore = ignore_sigint_once_stopped
        self._previous: dict = {}

    def __enter__(self) -> 'StopSignals':
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, _frame) -> None:
        self.count += 1
        name = signal.Signals(signum).name
        self.name = self.name or name
        if self._on_signal is not None:
            self._on_signal(name, self.count)

    def __bool__(self) -> bool:
        return self.count > 0

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            if sig == signal.SIGINT and self._ignore and self.count:
                handler = signal.SIG_IGN
            signal.signal(sig, handler)


def make_executor(context=None):
    """rclpy's EventsExecutor where this rclpy has it (Jazzy 7.1.5 and later; its dispatch is
    C++, about four times cheaper per message than SingleThreadedExecutor's Python wait-set
    loop, measured by ./omni bench), else the SingleThreadedExecutor. OMNI_EXECUTOR=single
    forces the latter."""
    if os.environ.get('OMNI_EXECUTOR', '') != 'single':
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            pass
        else:
            return EventsExecutor(context=context)
    return SingleThreadedExecutor(context=context)


def _prime_logging() -> None:
    """rclpy names each log call's site with inspect.getframeinfo, and its first call maps every
    loaded module to its file (inspect.getmodule): 25-60 ms here, with numpy loaded. Paid at
    start-up, not inside a node's first warning: there it delayed the wheels' stop at
    cmd_timeout by that much (x4 in sim time at 4x real time)."""
    inspect.getframeinfo(inspect.currentframe())


def _stuck(name: str) -> None:
    faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    print(f'{name}: still stopping {STOP_GRACE:g} s after the stop signal (the stacks above '
          'show where); exiting', file=sys.stderr, flush=True)
    os._exit(0)


def run(node_factory: Callable[[], Node], name: str, args=None) -> int:
    def on_signal(_name, count):
        if count == 1:
            watchdog = threading.Timer(STOP_GRACE, _stuck, args=(name,))
            watchdog.daemon = True
            watchdog.start()
            # A teardown stuck in the middleware's C code can hold the GIL, and then neither
            # the watchdog nor any Python handler runs again: from now on SIGTERM (a
            # supervisor's next step) ends the process by its default action.
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            faulthandler.register(signal.SIGTERM, file=sys.stderr, all_threads=True,
                                  chain=True)

    # Once stopping, more SIGINTs come (a terminal's Ctrl-C reaches every process of its
    # group, and ros2 launch then sends each node one of its own). One that found Python's
    # handler back (KeyboardInterrupt out of main) or its default action (once Python
    # finalizes) would end the exit with -2 instead of its status: from the stop on, SIGINT
    # goes from this handler straight to ignored, and stays so through finalization.
    with StopSignals(on_signal, ignore_sigint_once_stopped=True) as stop:
        status = _run(node_factory, name, args, stop)
    return status


def _run(node_factory, name: str, args, stop: StopSignals) -> int:
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        try:
            node = node_factory()
        except ParameterError as exc:
            print(f'{name}: invalid parameter: {exc}', file=sys.stderr)
            return 2
        _prime_logging()
        executor = make_executor()
        executor.add_node(node)
        participant = LockstepParticipant(node) if node.get_parameter('use_sim_time').value \
            else None
        _spin(executor, node, stop, participant)
        status = getattr(node, 'exit_status', None)
        if status is not None:
            return int(status)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0
