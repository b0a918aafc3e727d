"""The installed executables: invalid parameters stop them with one line; signals stop them cleanly."""
import signal
import subprocess
import time

import pytest
import rclpy
from rclpy.context import Context

pytestmark = pytest.mark.system

BAD_PARAMETERS = {
    'omni_odometry_node': [('wheel_radius', '-0.05'), ('ticks_per_revolution', '0'),
                           ('integration', 'rk4'), ('half_width', '0.0')],
    'laser_detector_node': [('post_radius', '-0.05'), ('method', 'hough'), ('min_points', '2'),
                            ('breakpoint_angle', '2.0')],
    'omni_sim_node': [('world', '/nonexistent/world.yaml'), ('real_time_factor', '0.0')],
    'ekf_node': [('gate_probability', '1.5'), ('process_noise', 'huge'), ('association', 'nearest'),
                 ('initial_pose_source', 'gps'), ('ekf_frame', 'base_link'),
                 ('map_file', '/nonexistent/map.yaml'), ('buffer_duration', '0.0'),
                 ('preset', 'best')],
    'trajectory_follower_node': [('kp_x', '-1.0'), ('position_tolerance', '-0.1'),
                                 ('pose_source', 'gps'), ('waypoints_per_side', '0'),
                                 ('half_side', '0.0'), ('direction', 'up'), ('kp_theta', '0.0'),
                                 ('base_frame', 'map')],
}


@pytest.mark.parametrize('exe,name,value', [(exe, n, v) for exe, cases in BAD_PARAMETERS.items()
                                            for n, v in cases])
def test_invalid_parameter_at_start_stops_with_one_line(processes, exe, name, value):
    proc = processes(exe, '--ros-args', '-p', f'{name}:={value}')
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f'{exe}: invalid parameter') and name in lines[0]


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM, 'SIGINT, again and again'])
def test_node_with_no_arguments_runs_and_stops_cleanly_on_signal(processes, ros_domain_id, sig):
    """A signal stops a running node with status 0. So do repeated SIGINTs: a terminal's
    Ctrl-C reaches every process of the foreground group, nodes included, and `ros2 launch`
    then sends each node its own; a SIGINT that comes while a node is already stopping, even
    as its interpreter finalizes, must not end it by the signal's default action (-2)."""
    repeated = isinstance(sig, str)
    # A namespace of its own tells this process's node from endpoints of earlier tests that
    # discovery may still list; its topics are relative, so they move there with it.
    namespace = f'/signal_test_{"repeated" if repeated else sig.name.lower()}'
    proc = processes('omni_odometry_node', '--ros-args', '-r', f'__ns:={namespace}')
    context = Context()
    rclpy.init(context=context, domain_id=ros_domain_id)
    try:
        probe = rclpy.create_node('probe', context=context)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(probe)

        def appeared():
            return any(info.node_namespace == namespace
                       for info in probe.get_publishers_info_by_topic(
                           f'{namespace}/robot/odometry'))
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not appeared():
            executor.spin_once(timeout_sec=0.05)
        assert appeared(), 'the node never appeared'
        if repeated:
            deadline = time.monotonic() + 10
            while proc.poll() is None and time.monotonic() < deadline:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=0.002)
                except subprocess.TimeoutExpired:
                    pass
        else:
            proc.send_signal(sig)
        proc.wait(timeout=10)
        assert proc.returncode == 0, proc.stderr.read()
    finally:
        probe.destroy_node()
        rclpy.shutdown(context=context)
