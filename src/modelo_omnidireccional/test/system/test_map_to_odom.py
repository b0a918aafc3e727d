"""./omni up --map-to-odom ekf (the launch file's map_to_odom:=ekf): the EKF publishes the REP-105
map -> odom, the simulator none, and base_link (so the laser hanging off it) is where the filter
says, near the truth, while the follower drives the square on either pose source. The default
tree (the start pose on /tf_static, as the course scene publishes it) is checked beside it."""
from __future__ import annotations

import numpy as np
import pytest
from std_msgs.msg import Int32
from tf2_msgs.msg import TFMessage

from modelo_omnidireccional.core.geometry import compose
from modelo_omnidireccional.ros import qos
from modelo_omnidireccional.ros.conversions import pose2d_of_transform, stamp_to_seconds
from modelo_omnidireccional.sim.config import DEFAULT_INITIAL_POSE

from .test_up import graph, needs_every_node, omni_up, spawn  # noqa: F401

pytestmark = [pytest.mark.system, pytest.mark.ros]

WAYPOINTS = 8       # reached before the run is judged
STARTUP = 90.0      # [s] bounded wall-time wait for the run to get there, on a loaded machine


class Watch:
    """/tf, /tf_static and the follower's progress, on the graph probe."""

    def __init__(self, graph):
        self.edges: dict[tuple[str, str], dict[float, np.ndarray]] = {}
        self.static: dict[tuple[str, str], np.ndarray] = {}
        self.reached = 0
        node = graph.node
        node.create_subscription(TFMessage, '/tf', self.on_tf, qos.TF)
        node.create_subscription(TFMessage, '/tf_static', self.on_static, qos.TF_STATIC)
        node.create_subscription(Int32, '/trajectory/waypoints_reached', self.on_reached,
                                 qos.LATCHED)

    def on_tf(self, msg):
        for t in msg.transforms:
            self.edges.setdefault((t.header.frame_id, t.child_frame_id), {})[
                stamp_to_seconds(t.header.stamp)] = pose2d_of_transform(t.transform)

    def on_static(self, msg):
        for t in msg.transforms:
            self.static[(t.header.frame_id, t.child_frame_id)] = pose2d_of_transform(t.transform)

    def on_reached(self, msg):
        self.reached = msg.data


def run(graph, spawn, *args):  # noqa: F811
    watch = Watch(graph)
    proc = spawn(omni_up('--rtf', 'max', *args))
    assert graph.spin_until(lambda: watch.reached >= WAYPOINTS or proc.poll() is not None,
                            STARTUP), f'{watch.reached} waypoints reached'
    assert proc.poll() is None, proc.communicate()
    proc.terminate()
    proc.communicate(timeout=30)
    return watch


@needs_every_node
@pytest.mark.parametrize('pose_source', ['odom', 'ekf'])
def test_map_to_odom_ekf_puts_base_link_where_the_filter_says(graph, spawn, pose_source):  # noqa: F811
    watch = run(graph, spawn, '--map-to-odom', 'ekf', '--pose-source', pose_source)
    assert ('map', 'odom') not in watch.static            # the simulator publishes none
    assert ('base_link', 'front_laser') in watch.static
    map_odom = watch.edges[('map', 'odom')]               # the EKF's, on /tf
    odom_base = watch.edges[('odom', 'base_link')]
    truth = watch.edges[('map', 'base_link_gt')]          # the truth hangs off map, not odom
    assert ('odom', 'base_link_gt') not in watch.edges
    assert watch.edges[('map', 'base_link_ekf')]          # the course's frame goes on beside it
    stamps = sorted(set(map_odom) & set(odom_base) & set(truth))
    assert len(stamps) > 50, len(stamps)
    errors = [np.hypot(*(compose(map_odom[t], odom_base[t])[:2] - truth[t][:2])) for t in stamps]
    # map -> odom -> base_link is the EKF's pose (millimetres off the truth), where the
    # odometry alone (from the start pose) drifts by centimetres to a metre over a lap.
    drifting = [np.hypot(*(compose(DEFAULT_INITIAL_POSE, odom_base[t])[:2] - truth[t][:2]))
                for t in stamps]
    print(f'base_link off the truth: at most {max(errors):.4f} m; the odometry alone '
          f'{max(drifting):.4f} m')
    assert max(errors) < 0.03, max(errors)
    assert max(drifting) > 2 * max(errors)
    drift = [np.hypot(*(odom_base[t][:2] - odom_base[stamps[0]][:2])) for t in stamps]
    assert max(drift) > 0.5   # it did drive


@needs_every_node
def test_the_default_tree_is_the_course_scenes(graph, spawn):  # noqa: F811
    watch = run(graph, spawn, '--pose-source', 'ekf')
    assert ('map', 'odom') in watch.static and ('base_link', 'front_laser') in watch.static
    assert ('map', 'odom') not in watch.edges
    assert ('odom', 'base_link_gt') in watch.edges and ('map', 'base_link_gt') not in watch.edges
    assert watch.edges[('map', 'base_link_ekf')]
