"""Writes laser scans as a ROS 1 bag and a ROS 2 MCAP bag with the `rosbags` package.

Usage: write_ros.py SCANS.ndjson OUT.bag OUT_MCAP_DIR
Each input line: {"topic", "sec", "nanosec", "frame_id", "angle_min", "angle_max", "angle_increment",
"time_increment", "scan_time", "range_min", "range_max", "ranges": [number or null], "intensities": [...]}.
A null range is written as NaN (REP 117: no valid return).
A line with "type": "odometry" is a nav_msgs/Odometry {"topic", "sec", "nanosec", "frame_id",
"child_frame_id", "x", "y", "yaw"}; one with "type": "tf" a tf2_msgs/TFMessage {"topic", "sec",
"nanosec", "transforms": [{"frame_id", "child_frame_id", "x", "y", "yaw"}]} (planar poses, radians).
"""
import json
import math
import sys

import numpy as np
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin, Writer as Ros2Writer
from rosbags.typesys import Stores, get_typestore, get_types_from_msg


def messages(path):
    with open(path) as f:
        for line in f:
            if line.strip():
                yield json.loads(line)


def header(types, m, frame_id):
    header_kwargs = {"stamp": types["builtin_interfaces/msg/Time"](sec=m["sec"], nanosec=m["nanosec"]),
                     "frame_id": frame_id}
    if "seq" in types["std_msgs/msg/Header"].__dataclass_fields__:
        header_kwargs["seq"] = 0
    return types["std_msgs/msg/Header"](**header_kwargs)


def planar(types, p):
    """Position and quaternion of a planar pose."""
    position = (p["x"], p["y"], 0.0)
    rotation = dict(x=0.0, y=0.0, z=math.sin(p["yaw"] / 2), w=math.cos(p["yaw"] / 2))
    return position, types["geometry_msgs/msg/Quaternion"](**rotation)


def odometry(types, m):
    (x, y, z), rotation = planar(types, m)
    pose = types["geometry_msgs/msg/Pose"](position=types["geometry_msgs/msg/Point"](x=x, y=y, z=z),
                                           orientation=rotation)
    zero = types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return types["nav_msgs/msg/Odometry"](
        header=header(types, m, m["frame_id"]), child_frame_id=m["child_frame_id"],
        pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=types["geometry_msgs/msg/TwistWithCovariance"](
            twist=types["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)))


def tf_message(types, m):
    transforms = []
    for t in m["transforms"]:
        (x, y, z), rotation = planar(types, t)
        transforms.append(types["geometry_msgs/msg/TransformStamped"](
            header=header(types, m, t["frame_id"]), child_frame_id=t["child_frame_id"],
            transform=types["geometry_msgs/msg/Transform"](
                translation=types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z), rotation=rotation)))
    return types["tf2_msgs/msg/TFMessage"](transforms=transforms)


def laser_scan(types, m):
    def floats(values):
        return np.array([math.nan if v is None else v for v in values], dtype=np.float32)

    return types["sensor_msgs/msg/LaserScan"](
        header=header(types, m, m["frame_id"]),
        angle_min=m["angle_min"], angle_max=m["angle_max"], angle_increment=m["angle_increment"],
        time_increment=m["time_increment"], scan_time=m["scan_time"],
        range_min=m["range_min"], range_max=m["range_max"],
        ranges=floats(m["ranges"]), intensities=floats(m.get("intensities", [])))


def write(writer, store, serialize, path, log_time_of):
    types = store.types
    connections = {}
    kinds = {"scan": ("sensor_msgs/msg/LaserScan", laser_scan), "odometry": ("nav_msgs/msg/Odometry", odometry),
             "tf": ("tf2_msgs/msg/TFMessage", tf_message)}
    for m in messages(path):
        topic = m["topic"]
        msgtype, make = kinds[m.get("type", "scan")]
        if topic not in connections:
            connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
        data = serialize(make(types, m), msgtype)
        writer.write(connections[topic], log_time_of(m), data)


def main():
    scans, bag, mcap_dir = sys.argv[1:4]
    log_time = lambda m: m["sec"] * 1_000_000_000 + m["nanosec"]
    ros1 = get_typestore(Stores.ROS1_NOETIC)
    if "tf2_msgs/msg/TFMessage" not in ros1.types:
        # The Noetic store has geometry_msgs but not tf2_msgs; its one message is this.
        ros1.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    with Ros1Writer(bag) as writer:
        write(writer, ros1, ros1.serialize_ros1, scans, log_time)
    ros2 = get_typestore(Stores.ROS2_HUMBLE)
    with Ros2Writer(mcap_dir, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        write(writer, ros2, ros2.serialize_cdr, scans, log_time)


if __name__ == "__main__":
    main()
