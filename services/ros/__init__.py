"""The ROS 2 adapter: a ROS 2 robot streams in, receives goals and is driven over Zenoh (rmw_zenoh or
zenoh-bridge-ros2dds), with no ROS install on our side (docs/ros2.md)."""
