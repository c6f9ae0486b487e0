"""ROS 2 over rmw_zenoh: starnetd's predictions for RViz and planners, tracked people in.

A ROS 2 node on rmw_zenoh is a Zenoh session, so the daemon's own session can be one: this
package declares the liveliness tokens ``ros2 node/topic list`` read, publishes CDR on the keys
rmw_zenoh subscribes to, with the attachment its subscriptions require, and reads tracked people
the same way. No ROS 2 install is needed. Topics and types (starnetd.ros2.cdr says field by
field how they are filled; deploy/ros2.md how to run it on a robot):

* ``<ns>/starnet/<scene>/markers``: visualization_msgs/msg/MarkerArray, for RViz;
* ``<ns>/starnet/<scene>/predicted_paths``: trajectory_msgs/msg/MultiDOFJointTrajectory,
  for planners (one joint per track; the current positions, then the mean path);
* ``<ns>/starnet/<scene>/people``: tf2_msgs/msg/TFMessage in (child_frame_id = track id).

Imports zenoh, numpy, rosbags, xxhash, starnetd.wire, starnetd.session and starnetd.config only.
"""

from starnetd.ros2.cdr import (
    MARKERS_TYPE,
    PEOPLE_TYPE,
    PLANNER_TYPE,
    decode_people,
    encode_markers,
    encode_people,
    encode_planner,
)
from starnetd.ros2.node import Endpoint, Ros2Node

__all__ = [
    "MARKERS_TYPE",
    "PEOPLE_TYPE",
    "PLANNER_TYPE",
    "Endpoint",
    "Ros2Node",
    "decode_people",
    "encode_markers",
    "encode_people",
    "encode_planner",
]
