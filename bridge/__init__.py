"""Real data in and out: ROS 2 bags and MCAP files (analyze, record, play) and live ROS 2
JointState over rmw_zenoh. I/O adapters around the pure `detector.ros2` and
`detector.timing`; `mcap`, `rosbags` and Zenoh are imported by the modules that use them."""

from .bag import DEFAULT_TOPIC, JointStream, Truncated, read_joint_states

__all__ = ["DEFAULT_TOPIC", "JointStream", "Truncated", "read_joint_states"]
