"""Pipeline.run()'s loop and Simulator.advance() give exactly what stepping gives.

The rule: a fast path that changes results is a bug. run() skips the StepOutput /
GroundTruth of every physics step and calls the sensor processing only on steps that have a
reading or a control tick; the truth rows it records are read from the simulator then. Both
are checked bit for bit against the plain forms (Simulator.step(), Pipeline.step() in a
loop) on runs with delayed, dropped and glitched sensor data, so readings and deliveries
fall on steps other than the usual ones."""
import numpy as np

from modelo_omnidireccional.offline.pipeline import Pipeline, PipelineConfig
from modelo_omnidireccional.sim import (EncoderGlitch, FaultConfig, SimConfig,
                                                   Simulator)

FAULTS = FaultConfig(lidar_latency=0.03, scan_dropouts=((1.0, 1.3),),
                     encoder_dropouts=((2.0, 2.2),),
                     encoder_glitches=(EncoderGlitch(time=2.5, wheel=1, offset=400),))


def _trace_fields(trace):
    fields = {name: getattr(trace, name) for name in (
        't', 'truth', 'odom_pose', 'odom_twist', 'odom_map', 'command', 'wheel_command',
        'command_scale', 'wheel_speeds', 'reached', 'scan_t', 'scan_delivered', 'scan_truth',
        'scan_detections')}
    for name, estimate in trace.estimates.items():
        for field in ('pose', 'covariance', 'update_t', 'nis', 'update_post', 'scales'):
            fields[f'{name}.{field}'] = getattr(estimate, field)
        fields[f'{name}.counts'] = np.array(
            [estimate.rejected, estimate.ambiguous, estimate.invalid])
    fields['landmarks'] = np.concatenate(trace.landmarks)
    return fields


def test_advance_gives_what_step_gives_and_the_truth_is_the_state_after_it():
    stepped, advanced = Simulator(SimConfig(faults=FAULTS)), Simulator(SimConfig(faults=FAULTS))
    scans = 0
    for step in range(3000):   # 3 s: past the dropouts and the glitch
        if step % 10 == 0:   # commands that change, as a controller's would
            speeds = [4.0 * np.sin(0.01 * step + k) for k in range(4)]
            stepped.set_wheel_commands(speeds)
            advanced.set_wheel_commands(speeds)
        out = stepped.step()
        now, encoders, scan = advanced.advance()
        truth = advanced.ground_truth()
        assert now == out.time
        assert (encoders is None) == (out.encoders is None)
        if encoders is not None:
            assert encoders.stamp == out.encoders.stamp
            np.testing.assert_array_equal(encoders.ticks, out.encoders.ticks)
        assert (scan is None) == (out.scan is None)
        if scan is not None:
            scans += 1
            assert scan.stamp == out.scan.stamp
            np.testing.assert_array_equal(scan.ranges, out.scan.ranges)
        for field in ('pose_map', 'pose_odom', 'twist_body', 'wheel_speeds', 'wheel_angles'):
            np.testing.assert_array_equal(getattr(truth, field), getattr(out.ground_truth, field))
        np.testing.assert_array_equal(advanced.pose, out.ground_truth.pose_map)
        np.testing.assert_array_equal(advanced.wheel_speeds, out.ground_truth.wheel_speeds)
    assert scans > 20


def test_run_records_what_stepping_records_bit_for_bit():
    config = PipelineConfig(sim=SimConfig(faults=FAULTS), duration=4.0)
    ran = Pipeline(config).run()
    pipeline = Pipeline(config)
    outputs = []
    while not pipeline.finished:
        outputs.append(pipeline.step())
    stepped = pipeline.trace()
    expected, actual = _trace_fields(stepped), _trace_fields(ran)
    assert expected.keys() == actual.keys()
    for name in expected:
        np.testing.assert_array_equal(actual[name], expected[name], err_msg=name)
    assert ran.duration == stepped.duration == 4.0
    # The truth rows are the StepOutputs' ground truth at the odometry and scan steps.
    rate = config.sim.physics_rate   # stamps and sim times may differ by a rounding
    by_step = {round(out.time * rate): out.ground_truth for out in outputs}
    np.testing.assert_array_equal(
        stepped.truth, np.array([by_step[round(t * rate)].pose_map for t in stepped.t]))
    np.testing.assert_array_equal(
        stepped.wheel_speeds,
        np.array([by_step[round(t * rate)].wheel_speeds for t in stepped.t]))
    np.testing.assert_array_equal(
        stepped.scan_truth,
        np.array([by_step[round(t * rate)].pose_map for t in stepped.scan_delivered]))
    assert len(stepped.scan_t) > 20 and not np.array_equal(stepped.scan_t,
                                                          stepped.scan_delivered)
