"""The live viewer: a Foxglove WebSocket server (foxglove-sdk, subprotocol foxglove.sdk.v1)
that relays the DDS topics as foxglove_bridge does, or streams a recorded bag, and an optional
rerun web viewer. It is never in the control path: a process of its own that takes no part in
lock-step, best-effort subscriptions, and per-client outboxes that drop the oldest message.

- schema: the `ros2msg` schema text of a type, built as foxglove_bridge builds it (no rclpy).
- server: the WebSocket server's start (one-line errors) and the bag's playback timing.
- relay: live DDS topics to channels (rclpy).
- bagstream: a rosbag2 bag (MCAP or sqlite3) to channels at its own timing (no rclpy).
- rerun_view: the same scene logged to rerun's locally served web viewer (optional extra).
- launch: the viewer as a process next to a run (--view); client: a minimal protocol client
  (the tests' and the bench's).
"""
