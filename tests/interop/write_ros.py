"""Writes laser scans as a ROS 1 bag and a ROS 2 MCAP bag with the `rosbags` package.

Usage: write_ros.py SCANS.ndjson OUT.bag OUT_MCAP_DIR
Each input line: {"topic", "sec", "nanosec", "frame_id", "angle_min", "angle_max", "angle_increment",
"time_increment", "scan_time", "range_min", "range_max", "ranges": [number or null], "intensities": [...]}.
A null range is written as NaN (REP 117: no valid return).
"""
import json
import math
import sys

import numpy as np
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin, Writer as Ros2Writer
from rosbags.typesys import Stores, get_typestore


def messages(path):
    with open(path) as f:
        for line in f:
            if line.strip():
                yield json.loads(line)


def laser_scan(types, m):
    def floats(values):
        return np.array([math.nan if v is None else v for v in values], dtype=np.float32)

    header_kwargs = {"stamp": types["builtin_interfaces/msg/Time"](sec=m["sec"], nanosec=m["nanosec"]),
                     "frame_id": m["frame_id"]}
    if "seq" in types["std_msgs/msg/Header"].__dataclass_fields__:
        header_kwargs["seq"] = 0
    return types["sensor_msgs/msg/LaserScan"](
        header=types["std_msgs/msg/Header"](**header_kwargs),
        angle_min=m["angle_min"], angle_max=m["angle_max"], angle_increment=m["angle_increment"],
        time_increment=m["time_increment"], scan_time=m["scan_time"],
        range_min=m["range_min"], range_max=m["range_max"],
        ranges=floats(m["ranges"]), intensities=floats(m.get("intensities", [])))


def write(writer, store, serialize, path, log_time_of):
    types = store.types
    connections = {}
    for m in messages(path):
        topic = m["topic"]
        if topic not in connections:
            connections[topic] = writer.add_connection(topic, "sensor_msgs/msg/LaserScan", typestore=store)
        data = serialize(laser_scan(types, m), "sensor_msgs/msg/LaserScan")
        writer.write(connections[topic], log_time_of(m), data)


def main():
    scans, bag, mcap_dir = sys.argv[1:4]
    log_time = lambda m: m["sec"] * 1_000_000_000 + m["nanosec"]
    ros1 = get_typestore(Stores.ROS1_NOETIC)
    with Ros1Writer(bag) as writer:
        write(writer, ros1, ros1.serialize_ros1, scans, log_time)
    ros2 = get_typestore(Stores.ROS2_HUMBLE)
    with Ros2Writer(mcap_dir, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        write(writer, ros2, ros2.serialize_cdr, scans, log_time)


if __name__ == "__main__":
    main()
