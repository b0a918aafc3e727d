"""Each experiment in a short form: the real nodes over DDS with the simulator, a real bag,
then its metrics, checked against closed forms of the simulator's slip where one exists.

Simulator defaults used below (worlds/default.yaml): body slip ground truth / odometry
x 0.98, y 0.90, yaw 1.10; motor saturation 10.4 rad/s; r = 0.05 m, lx + ly = 0.35 m.
"""
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from modelo_omnidireccional.experiments import ekf, faults, ik, kp_sweep, odometry, square
from modelo_omnidireccional.experiments import runner
from modelo_omnidireccional.experiments.runner import read_bag, stamp_of

pytestmark = [pytest.mark.ros, pytest.mark.system]

SCALE_X, SCALE_Y, SCALE_YAW = 0.98, 0.90, 1.10


def quick_args(**changes):
    values = dict(seed=0, rtf=0.0, sync=True, quick=True, twist=None, pose_source='ekf')
    values.update(changes)
    return SimpleNamespace(**values)


def stored_metrics(out):
    return json.loads((out / 'metrics.json').read_text())


def test_faults_refuses_a_fault_free_lap_that_is_not_this_runs(tmp_path):
    """Without running anything: a lap of another seed, another square or no run at all."""
    lap = tmp_path / 'lap'
    (lap / 'bag').mkdir(parents=True)
    (lap / 'run.json').write_text(json.dumps({'t0_s': 0.0, 'pose_source': 'ekf',
                                              'sync': True}))
    (lap / 'params.yaml').write_text('omni_sim:\n  ros__parameters:\n    seed: 3\n'
                                     'trajectory_follower:\n  ros__parameters:\n'
                                     '    half_side: 1.0\n    waypoints_per_side: 5\n')
    with pytest.raises(runner.ExperimentError, match='seed 3, not 0; .*half side 1.0 m'):
        faults.run(tmp_path / 'out', ['kidnap'], waypoints_per_side=5, fault_free=lap)
    with pytest.raises(runner.ExperimentError, match='is not a run of the square'):
        faults.run(tmp_path / 'out', ['kidnap'], fault_free=tmp_path / 'nothing')
    (lap / 'params.yaml').write_text('omni_sim:\n  ros__parameters:\n    seed: 3\n'
                                     'trajectory_follower:\n  ros__parameters:\n'
                                     '    waypoints_per_side: 5\n')
    assert faults.check_fault_free(lap, 3, True, 5) == 0.0       # that one is seed 3's
    with pytest.raises(runner.ExperimentError, match='sync True, not False'):
        faults.check_fault_free(lap, 3, False, 5)


def test_twist_gaps_count_only_while_the_schedule_speaks():
    gaps = runner.TwistGaps()
    for t in (0.0, 0.05, 0.1, 0.7, 0.75):     # one 0.6 s stall of the driver
        gaps.sent(t)
    gaps.silent()                              # a (t, None) row: silence on purpose
    for t in (5.0, 5.05):
        gaps.sent(t)
    assert gaps.largest == pytest.approx(0.6)


def test_the_runner_knows_the_odometry_nodes_default_cmd_timeout():
    from modelo_omnidireccional.nodelogic.odometry import PARAMS
    assert runner.CMD_TIMEOUT == next(p.default for p in PARAMS if p.name == 'cmd_timeout')


def test_ik_scales_the_seed_twist_to_the_wheel_limit_and_the_body_slips(tmp_path):
    m = ik.run(tmp_path, duration=3.0)
    # T+ of (-0.5, -0.5, 0): wheels (0, -20, -20, 0) rad/s; the limit 10.4 gives 0.52.
    assert m['saturated'] is True
    assert m['scale'] == pytest.approx(10.4 / 20.0, abs=1e-6)
    assert m['wheel_speeds_sent'] == pytest.approx([0.0, -10.4, -10.4, 0.0], abs=1e-6)
    # Achieved = slip scale * feasible command, once the motors have settled.
    assert m['achieved_vx'] == pytest.approx(SCALE_X * -0.26, abs=0.005)
    assert m['achieved_vy'] == pytest.approx(SCALE_Y * -0.26, abs=0.005)
    assert m['rmse_vy'] == pytest.approx((1 - SCALE_Y) * 0.26, abs=0.005)
    assert m['rmse_wz'] < 0.01
    for axis in ('vx', 'vy', 'wz'):   # the transient only adds error
        assert m[f'rmse_{axis}_all'] >= m[f'rmse_{axis}'] - 1e-12
    assert stored_metrics(tmp_path) == json.loads(json.dumps(m))
    assert {'velocities.png', 'wheel_speeds.png'} <= {p.name for p in tmp_path.glob('*.png')}


def test_feasible_twist_is_not_scaled(tmp_path):
    m = ik.run(tmp_path, twist=(0.1, 0.0, 0.0), duration=3.0)
    assert m['saturated'] is False
    assert m['scale'] == pytest.approx(1.0, abs=1e-6)
    assert m['achieved_vx'] == pytest.approx(SCALE_X * 0.1, abs=0.003)


MOTOR_LAG = 0.05   # [s] the simulator's motor time constant: how far a ramp lags its command


def odometry_span(bag) -> float:
    """[s] from the first to the last odometry message that the analysis uses (those the
    recorded ground truth covers)."""
    data = read_bag(bag, ['/robot/odometry', '/robot/ground_truth'])
    last_truth = stamp_of(data.get('/robot/ground_truth')[-1][1])
    stamps = [stamp_of(m) for _, m in data.get('/robot/odometry') if stamp_of(m) <= last_truth]
    return stamps[-1] - stamps[0]


def test_odometry_drift_follows_the_slip_of_each_motion(tmp_path):
    m = odometry.run(tmp_path, time_scale=0.4)['motions']
    for run_json in tmp_path.rglob('run.json'):   # lock-step: a Twist at every 20 Hz tick
        assert json.loads(run_json.read_text())['largest_twist_gap_s'] == pytest.approx(0.05)
    assert set(m) == {'pure_x', 'pure_y', 'rotation', 'combined'}
    for figures in m.values():
        assert {'final_position_error_m', 'final_yaw_error_rad', 'path_length_m'} <= set(figures)
    # Pure y at 0.2 m/s: the encoders roll 0.2 m/s over the odometry's span, less the motors'
    # lag at the start; the body goes 0.9 of it.
    rolled = m['pure_y']['odometry_path_length_m']
    assert rolled == pytest.approx(0.2 * odometry_span(tmp_path / 'pure_y' / 'bag'),
                                   abs=0.2 * MOTOR_LAG)
    assert m['pure_y']['path_length_m'] == pytest.approx(SCALE_Y * rolled, abs=0.03)
    assert m['pure_y']['final_position_error_m'] == pytest.approx((1 - SCALE_Y) * rolled,
                                                                  abs=0.03)
    # Pure x slips least: 2 % of the distance plus random slip.
    assert m['pure_x']['final_position_error_m'] < m['pure_y']['final_position_error_m']
    # Rotation: the body turns 1.1 times what odometry says, so the error is -0.1 of that.
    counted = m['rotation']['odometry_path_angle_rad']
    assert counted == pytest.approx(0.5 * odometry_span(tmp_path / 'rotation' / 'bag'),
                                    abs=0.5 * MOTOR_LAG)
    assert m['rotation']['path_angle_rad'] == pytest.approx(SCALE_YAW * counted, rel=0.03)
    assert m['rotation']['final_yaw_error_rad'] == pytest.approx(-(SCALE_YAW - 1) * counted,
                                                                 abs=0.06)
    assert m['rotation']['path_length_m'] < 0.1


def test_kp_sweep_higher_linear_gain_converges_sooner(tmp_path):
    m = kp_sweep.run(tmp_path, quick=True)
    runs = m['runs']
    assert [(r['kp_x'], r['kp_theta']) for r in runs] == [(kp_sweep.LOW, kp_sweep.MEDIUM),
                                                          (kp_sweep.HIGH, kp_sweep.MEDIUM)]
    for r in runs:
        assert {'kp_x', 'kp_y', 'kp_theta', 'overshoot_m', 'steady_state_error_m',
                'convergence_time_s'} <= set(r)
        assert r['convergence_time_s'] is not None
        assert 0.0 <= r['overshoot_m'] < 0.05
        assert r['steady_state_error_m'] < kp_sweep.BAND_M
    low, high = runs
    assert high['convergence_time_s'] < low['convergence_time_s']


def test_ekf_removes_the_odometry_drift(tmp_path):
    m = ekf.run(tmp_path, duration=25.0)
    assert {'odom_position_rmse_m', 'ekf_position_rmse_m', 'ekf_yaw_rmse_rad',
            'nees_mean'} <= set(m)
    assert m['ekf_position_rmse_m'] < 0.1
    assert m['ekf_position_rmse_m'] < m['odom_position_rmse_m'] / 2
    assert np.isfinite(m['nees_mean']) and m['nees_mean'] > 0
    assert m['posts_in_world'] == 9   # the 7 east of x = 0.5 m removed from the 16
    assert (tmp_path / 'world.yaml').is_file() and (tmp_path / 'covariance.png').is_file()


@pytest.fixture(scope='module')
def quick_square(tmp_path_factory):
    """The quick square on the EKF, seed 0: the square test reads it, and the faults test
    takes it as its fault-free lap (the same lap, so it is not run twice)."""
    out = tmp_path_factory.mktemp('square')
    return out, square.main(out, quick_args())


def test_square_on_the_ekf_reaches_every_waypoint(quick_square):
    tmp_path, m = quick_square
    assert m['pose_source'] == 'ekf'
    assert m['waypoints_total'] == 20
    assert m['waypoints_reached'] == 20
    assert m['lap_time_s'] is not None and m['lap_time_s'] > 0
    assert m['path_rmse_m'] < 0.08
    assert m['ate_rmse_m'] < 0.05
    assert m['heading_rmse_rad'] < 0.2
    # The bag is real: every node's output is in it, and the follower's commands.
    topics = read_bag(tmp_path / 'bag').topics
    for topic in ('/robot/cmd_vel', '/robot/odometry', '/landmarks', '/robot/odometry_ekf',
                  '/trajectory/waypoints_reached', '/robot/ground_truth'):
        assert topics.get(topic), topic
    assert (tmp_path / 'report.md').read_text().startswith('# Square trajectory')


def test_faults_kidnap_recovers_and_a_silent_cmd_vel_stops_the_robot(tmp_path, quick_square):
    square_out, square_metrics = quick_square
    m = faults.run(tmp_path, ['kidnap', 'kidnap_far', 'cmd_silence'], waypoints_per_side=5,
                   fault_free=square_out)
    # The same seed's fault-free run comes first: its errors are the recovery envelope.
    assert set(m['scenarios']) == {'fault_free', 'kidnap', 'kidnap_far', 'cmd_silence'}
    free = m['scenarios']['fault_free']
    assert free['passed'] and free['recovered_in_s'] is None
    assert free['waypoints_reached'] == 20
    # The square's own ATE is over its lap's window, this one from t0 on: nearly the same.
    assert free['ate_rmse_m'] == pytest.approx(square_metrics['ate_rmse_m'], rel=0.01)
    for r in m['scenarios'].values():
        assert {'passed', 'ate_rmse_m', 'max_error_m', 'recovered_in_s'} <= set(r)
    kidnap = m['scenarios']['kidnap']
    # The push is 0.3 m: the error jumps to about that, then the posts pull the estimate back.
    assert 0.2 < kidnap['max_error_m'] < 0.45
    assert kidnap['recovered_in_s'] is not None and kidnap['recovered_in_s'] <= 10.0
    assert kidnap['waypoints_reached'] == 20
    assert kidnap['recovery_threshold_m'] >= faults.RECOVERED_M
    # A 2 m push with a 2 rad turn: refuted at the next scans and found again by the global
    # search, not by widening the covariance over tens of seconds.
    far = m['scenarios']['kidnap_far']
    assert far['max_error_m'] > 1.5
    assert far['recovered_in_s'] is not None and far['recovered_in_s'] <= 2.0
    assert far['waypoints_reached'] == 20 and far['passed']
    silence = m['scenarios']['cmd_silence']
    # Lock-step, on sim time: the last Twist at t, the timeout passes at t + cmd_timeout, and
    # the first tick of the 20 Hz command timer after it sends the zero: exactly one command
    # period later.
    assert silence['wheels_zero_in_s'] == pytest.approx(faults.CMD_TIMEOUT + 0.05, abs=1e-9)
    assert silence['stopped_in_s'] is not None
    assert silence['wheels_zero_in_s'] < silence['stopped_in_s'] < silence['wheels_zero_in_s'] + 0.5
    assert silence['passed'] and kidnap['passed']
    assert json.loads((tmp_path / 'metrics.json').read_text())['scenarios'].keys() == \
        m['scenarios'].keys()
