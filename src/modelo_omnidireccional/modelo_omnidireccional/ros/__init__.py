"""Glue between the numpy core and ROS 2 messages, shared by the nodes."""
