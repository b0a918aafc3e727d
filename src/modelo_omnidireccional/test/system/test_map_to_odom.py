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
STAMPS = 50         # instants at which the probe holds all three edges, before the run is judged
STARTUP = 90.0      # [s] bounded wall-time wait for the run to get there, on a loaded machine
EDGES = (('map', 'odom'), ('odom', 'base_link'), ('map', 'base_link_gt'))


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

    def common_stamps(self, edges) -> list[float]:
        """The instants at which every one of `edges` was received (the probe, which is no
        lock-step participant, matches the publishers seconds into a loaded run and misses
        what came before)."""
        if not all(e in self.edges for e in edges):
            return []
        return sorted(set.intersection(*(set(self.edges[e]) for e in edges)))


def run(graph, spawn, *args, edges=(), static=()):  # noqa: F811
    """Run the square until WAYPOINTS are reached and the probe holds what the test judges:
    every one of `edges` at more than STAMPS common instants, every one of `static`. (The
    probe is no lock-step participant: it matches the publishers, the latched ones too,
    seconds into a loaded run, when the robot may be far along at --rtf max.)"""
    watch = Watch(graph)
    proc = spawn(omni_up('--rtf', 'max', *args))

    def there():
        return (watch.reached >= WAYPOINTS
                and (not edges or len(watch.common_stamps(edges)) > STAMPS)
                and all(e in watch.static for e in static))
    assert graph.spin_until(lambda: there() or proc.poll() is not None, STARTUP), \
        (f'{watch.reached} waypoints reached, {len(watch.common_stamps(edges))} instants held, '
         f'static {sorted(watch.static)}')
    assert proc.poll() is None, proc.communicate()
    proc.terminate()
    proc.communicate(timeout=30)
    return watch


@needs_every_node
@pytest.mark.parametrize('pose_source', ['odom', 'ekf'])
def test_map_to_odom_ekf_puts_base_link_where_the_filter_says(graph, spawn, pose_source):  # noqa: F811
    watch = run(graph, spawn, '--map-to-odom', 'ekf', '--pose-source', pose_source, edges=EDGES,
                static=[('base_link', 'front_laser')])
    assert ('map', 'odom') not in watch.static            # the simulator publishes none
    assert ('base_link', 'front_laser') in watch.static
    map_odom = watch.edges[('map', 'odom')]               # the EKF's, on /tf
    odom_base = watch.edges[('odom', 'base_link')]
    truth = watch.edges[('map', 'base_link_gt')]          # the truth hangs off map, not odom
    assert ('odom', 'base_link_gt') not in watch.edges
    assert watch.edges[('map', 'base_link_ekf')]          # the course's frame goes on beside it
    stamps = watch.common_stamps(EDGES)
    assert len(stamps) > STAMPS, len(stamps)
    errors = [np.hypot(*(compose(map_odom[t], odom_base[t])[:2] - truth[t][:2])) for t in stamps]
    # map -> odom -> base_link is the EKF's pose (millimetres off the truth), where the
    # odometry alone (from the start pose) drifts by centimetres to a metre over a lap.
    drifting = [np.hypot(*(compose(DEFAULT_INITIAL_POSE, odom_base[t])[:2] - truth[t][:2]))
                for t in stamps]
    print(f'base_link off the truth: at most {max(errors):.4f} m; the odometry alone '
          f'{max(drifting):.4f} m')
    assert max(errors) < 0.03, max(errors)
    assert max(drifting) > 2 * max(errors)
    driven = [np.hypot(*odom_base[t][:2]) for t in stamps]   # odom starts at the start pose
    assert max(driven) > 0.5   # it did drive


@needs_every_node
def test_the_default_tree_is_the_course_scenes(graph, spawn):  # noqa: F811
    watch = run(graph, spawn, '--pose-source', 'ekf',
                static=[('map', 'odom'), ('base_link', 'front_laser')])
    assert ('map', 'odom') in watch.static and ('base_link', 'front_laser') in watch.static
    assert ('map', 'odom') not in watch.edges
    assert ('odom', 'base_link_gt') in watch.edges and ('map', 'base_link_gt') not in watch.edges
    assert watch.edges[('map', 'base_link_ekf')]
