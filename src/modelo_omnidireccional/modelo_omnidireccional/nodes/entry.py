"""The executables' entry points (setup.py's console scripts): each node's main, behind a stop
handler installed before anything heavy is imported.

A stop asked while a node is still starting ends it cleanly, as one asked later does: when a
launch shuts down because one node failed at start-up, the others are often still importing
rclpy (about a second), and Python's default SIGINT handling would end them with a
KeyboardInterrupt traceback and a failed status. From ros.node_main.run on, its own signal
handling takes over. Only a signal in the first few milliseconds of the interpreter's start,
before this module runs, still ends a node by the signal's default action.
"""
import importlib
import signal


def _stop_while_starting(_signum, _frame):
    raise SystemExit(0)


def _main(module: str):
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _stop_while_starting)
    return importlib.import_module(f'{__package__}.{module}').main()


def omni_odometry_node():
    return _main('omni_odometry_node')


def omni_sim_node():
    return _main('omni_sim_node')


def laser_detector_node():
    return _main('laser_detector_node')


def trajectory_follower_node():
    return _main('trajectory_follower_node')


def ekf_node():
    return _main('ekf_node')
