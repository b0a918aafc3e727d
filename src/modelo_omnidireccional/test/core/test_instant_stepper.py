"""The schedule of instants (nodelogic.sim.InstantStepper) that omni_sim_node's lock-step and
offline.pipeline share: checked against a simulator stepped one physics step at a time, its
own rates deciding which steps hold a reading, a scan or a landmark-sensor scan."""
import math

import numpy as np
import pytest

from modelo_omnidireccional.nodelogic.sim import (ENCODERS, LANDMARKS, SCAN, Instant,
                                                  InstantStepper)
from modelo_omnidireccional.sim import FaultConfig, LidarConfig, SimConfig, Simulator
from modelo_omnidireccional.sim.landmarks import LandmarkSensorConfig

# Encoders at 20 Hz (every 10 steps of 200 Hz), the LiDAR at 10 Hz (20), the landmark sensor
# at 8 Hz (25): all three together every half second, each alone or in pairs in between.
SENSORS = SimConfig(landmark_sensor=LandmarkSensorConfig(enabled=True, rate=8.0))
# A scan delivered 12 ms after its stamp: on a step of its own, between two readings.
LATE_SCANS = SimConfig(landmark_sensor=LandmarkSensorConfig(enabled=True, rate=8.0),
                       faults=FaultConfig(lidar_latency=0.012))
TRUTH_EVERY, TRUTH_TF_EVERY = 4, 10      # 50 Hz and 20 Hz at 200 Hz


def reference_steps(config, seconds):
    """StepOutputs of a simulator stepped one step at a time, by step number (1, 2, ...)."""
    sim = Simulator(config, seed=7)
    return {sim.step_count: out for out in sim.run_until(seconds)}


def same_reading(a, b):
    if a is None or b is None:
        return a is None and b is None
    fields = [f for f in ('ticks', 'ranges', 'bearings', 'truth') if hasattr(a, f)]
    return a.stamp == b.stamp and all(
        np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True) for f in fields)


@pytest.mark.parametrize('config', [SENSORS, LATE_SCANS], ids=['on_the_grid', 'late_scans'])
def test_instants_are_the_steps_with_a_reading_and_hold_it_in_order(config):
    seconds = 3.0
    reference = reference_steps(config, seconds)
    expected = [n for n, out in sorted(reference.items())
                if out.encoders is not None or out.scan is not None
                or out.landmarks is not None]
    stepper = InstantStepper(Simulator(config, seed=7), TRUTH_EVERY, TRUTH_TF_EVERY)
    instants, previous = [], 0
    while not instants or instants[-1].step < expected[-1]:
        instant = stepper.advance()
        assert isinstance(instant, Instant)
        out = reference[instant.step]
        # Its clock, its readings (those of its step) and their order.
        assert instant.clock_ns == instant.step * 5_000_000
        assert stepper.sim.step_count == instant.step
        assert same_reading(instant.encoders, out.encoders)
        assert same_reading(instant.scan, out.scan)
        assert same_reading(instant.landmarks, out.landmarks)
        order = [topic for topic, reading in (
            (ENCODERS, out.encoders), (SCAN, out.scan), (LANDMARKS, out.landmarks))
            if reading is not None]
        assert [topic for topic, _ in instant.batches] == order
        for (_, reading), topic in zip(instant.batches, order):
            assert reading is getattr(instant, {ENCODERS: 'encoders', SCAN: 'scan',
                                                LANDMARKS: 'landmarks'}[topic])
        # The ground truth of every step since the previous instant at which a truth rate
        # is due, this one's included, as the simulator had it then.
        due = [n for n in range(previous + 1, instant.step + 1)
               if n % TRUTH_EVERY == 0 or n % TRUTH_TF_EVERY == 0]
        assert [s.step for s in instant.truth] == due
        for sample in instant.truth:
            assert (sample.odometry, sample.transform) == (sample.step % TRUTH_EVERY == 0,
                                                           sample.step % TRUTH_TF_EVERY == 0)
            truth = reference[sample.step].ground_truth
            assert sample.ground_truth.stamp == truth.stamp
            for field in ('pose_map', 'pose_odom', 'twist_body', 'wheel_speeds'):
                np.testing.assert_array_equal(getattr(sample.ground_truth, field),
                                              getattr(truth, field))
        previous = instant.step
        instants.append(instant)
    assert [i.step for i in instants] == expected
    batches = {tuple(topic for topic, _ in i.batches) for i in instants}
    if config is SENSORS:   # every combination the rates make, all three together included
        assert batches == {(ENCODERS,), (LANDMARKS,), (ENCODERS, SCAN), (ENCODERS, LANDMARKS),
                           (ENCODERS, SCAN, LANDMARKS)}
    else:                   # the late scans on steps of their own
        assert (SCAN,) in batches and (ENCODERS, SCAN) not in batches


def test_the_timer_limit_makes_an_instant_of_its_own_step():
    stepper = InstantStepper(Simulator(SENSORS, seed=7), TRUTH_EVERY, TRUTH_TF_EVERY)
    # A 30 Hz timer: its first call (33.3 ms) falls on step 7, before the first reading (10).
    limit = stepper.step_at(math.ceil(1e9 / 30.0))
    assert limit == 7
    instant = stepper.advance(limit)
    assert instant.step == 7 and instant.clock_ns == 35_000_000 and instant.batches == ()
    assert [s.step for s in instant.truth] == [4]
    # A limit past the next reading: the reading comes first.
    instant = stepper.advance(30)
    assert instant.step == 10 and [t for t, _ in instant.batches] == [ENCODERS]
    # A limit already passed (a timer that is due now): one step, never none.
    instant = stepper.advance(3)
    assert instant.step == 11 and instant.batches == ()
    # A timer exactly on a step is that step.
    assert stepper.step_at(60_000_000) == 12 and stepper.step_at(60_010_000) == 13


def test_without_readings_or_timers_an_instant_is_at_most_a_second_away():
    quiet = SimConfig(lidar=LidarConfig(enabled=False),
                      faults=FaultConfig(encoder_dropouts=((0.0, 10.0),)))
    stepper = InstantStepper(Simulator(quiet, seed=7))   # no truth rates: no samples
    for second in (1, 2):
        instant = stepper.advance()
        assert instant.step == 200 * second and instant.batches == () and instant.truth == ()
    assert stepper.advance(450).step == 400 + 50


def test_the_nodes_truth_rates_round_to_whole_steps():
    stepper = InstantStepper.at_rates(Simulator(SENSORS, seed=7), 50.0, 20.0)
    assert (stepper.truth_every, stepper.truth_tf_every) == (4, 10)
    assert InstantStepper.at_rates(Simulator(SENSORS, seed=7), 1000.0, 30.0).truth_every == 1
