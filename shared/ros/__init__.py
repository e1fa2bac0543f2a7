"""ROS 2 messages without a ROS installation: CDR through ``rosbags``' type store, sensor decoding
(``sensor_msgs`` images, camera info), a TF buffer, approximate-time pairing and rosbag2 reading.

Shared because the ROS adapter service (live, over Zenoh) and mapping / replay (rosbag2 recordings)
must decode and pair exactly alike. Conventions at this edge: ROS ``map`` / ``odom`` frames are
REP-103 like our world, ``*_optical_frame`` cameras are optical like ours, ROS quaternions are xyzw;
so a ``map -> camera optical`` transform is our ``world_from_camera`` as it is.
"""
