"""TransformCache: a node's /tf and /tf_static subscriptions feeding a nodelogic.tf
TransformTree (tf2_ros is not published on the package registry)."""
from __future__ import annotations

from rclpy.node import Node
from tf2_msgs.msg import TFMessage

from ..nodelogic.tf import Lookup, TransformTree  # noqa: F401
from . import qos


class TransformCache(TransformTree):
    """A TransformTree fed by the node's /tf and /tf_static subscriptions.

    dynamic=False listens to /tf_static only: a node that needs only static transforms (a
    sensor mount) then does not handle every /tf message of the robot's motion; stop_dynamic()
    does the same later (a node that needed /tf only to start)."""

    def __init__(self, node: Node, on_update=None, dynamic: bool = True):
        super().__init__(lambda text: node.get_logger().warn(text, throttle_duration_sec=5.0),
                         on_update)
        self._node = node
        self._dynamic = node.create_subscription(
            TFMessage, '/tf', lambda m: self.store(m, False), qos.TF) if dynamic else None
        node.create_subscription(TFMessage, '/tf_static', lambda m: self.store(m, True),
                                 qos.TF_STATIC)

    def stop_dynamic(self) -> None:
        """Stop listening to /tf (keeps what was stored, and /tf_static)."""
        if self._dynamic is not None:
            self._node.destroy_subscription(self._dynamic)
            self._dynamic = None
