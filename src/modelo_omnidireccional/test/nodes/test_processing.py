"""The processors shared by the nodes and ./omni replay: rclpy-free, and the node-side glue
(StepPublisher) throttles per key as rclpy throttles per call site."""
from __future__ import annotations

import subprocess
import sys
import textwrap

from modelo_omnidireccional.nodelogic.messages import Step
from modelo_omnidireccional.ros.step_publisher import StepPublisher


def test_processors_run_on_rosbags_messages_with_rclpy_unimportable():
    # With rclpy made unimportable, the replay's path must still build odometry from ticks.
    script = textwrap.dedent('''
        import sys
        sys.modules['rclpy'] = None          # any `import rclpy` now raises ImportError
        import numpy as np
        from types import SimpleNamespace as NS
        from modelo_omnidireccional.offline import bags
        from modelo_omnidireccional.core.kinematics import MecanumGeometry
        from modelo_omnidireccional.core.odometry import OdometryConfig
        from modelo_omnidireccional.nodelogic import (detector, ekf, follower, lockstep,
                                                      odometry, params, sim, tf)
        from modelo_omnidireccional.nodelogic.messages import RosbagsMessages
        config = NS(odometry=OdometryConfig(geometry=MecanumGeometry(0.05, 0.175, 0.175, 500)),
                    odom_frame='odom', base_frame='base_link', publish_tf=True,
                    max_wheel_speed=10.4, cmd_timeout=0.5)
        processor = odometry.OdometryProcessor(config, RosbagsMessages(bags.typestore()))
        def reading(k):
            return NS(ticks=np.array([10, 10, 10, 10]) * k,
                      header=NS(stamp=NS(sec=100, nanosec=50_000_000 * k)))
        assert processor.on_encoders(reading(0)).outputs == []   # the reference reading
        step = processor.on_encoders(reading(1))
        topics = [topic for topic, _ in step.outputs]
        odom = step.outputs[0][1]
        # Pure x: 10 ticks of 2 pi / 500 rad on 0.05 m wheels.
        print(topics, round(odom.pose.pose.position.x, 12), odom.header.frame_id,
              'rclpy' in sys.modules and sys.modules['rclpy'] is not None)
    ''')
    done = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    expected_x = round(10 * 2 * 3.141592653589793 / 500 * 0.05, 12)
    assert done.stdout.split() == ["['/robot/odometry',", "'/robot/odometry/pose',", "'/tf']",
                                   str(expected_x), 'odom', 'False']


class _Logger:
    def __init__(self):
        self.lines = []

    def debug(self, text):
        self.lines.append(('debug', text))

    def info(self, text):
        self.lines.append(('info', text))

    def warning(self, text):
        self.lines.append(('warn', text))

    def error(self, text):
        self.lines.append(('error', text))


class _Publisher:
    def __init__(self, sent, topic):
        self.sent, self.topic = sent, topic

    def publish(self, msg):
        self.sent.append((self.topic, msg))


def test_step_publisher_throttles_each_key_alone_and_publishes_in_order():
    logger, sent = _Logger(), []
    emit = StepPublisher(logger, {'/a': _Publisher(sent, '/a'), '/b': _Publisher(sent, '/b')})
    step = Step()
    step.refuse('bad_input', 'bad input 1', throttle=3600.0)
    step.refuse('bad_input', 'bad input 2', throttle=3600.0)     # same key: throttled
    step.log('warn', 'other warning', key='other', throttle=3600.0)   # its own throttle
    step.log('info', 'said every time')
    step.log('info', 'said every time')
    step.log('debug', 'detail')
    step.refuse('broken', 'not published', level='error')
    step.publish('/b', 1)
    step.publish('/a', 2)
    emit(step)
    emit(Step(lines=[step.lines[0]]))                            # still within its hour
    assert logger.lines == [('warn', 'bad input 1'), ('warn', 'other warning'),
                            ('info', 'said every time'), ('info', 'said every time'),
                            ('debug', 'detail'), ('error', 'not published')]
    assert sent == [('/b', 1), ('/a', 2)]
    assert [line.refusal for line in step.lines] == [True, True, False, False, False, False,
                                                     True]
