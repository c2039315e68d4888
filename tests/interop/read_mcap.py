"""Reads an MCAP file with the `mcap` package and prints what it holds as JSON lines.

Usage: read_mcap.py FILE
First line: {"summary": {"chunks", "chunk_indexes", "message_indexed", "channels": {topic: {"schema",
"schema_encoding", "message_encoding", "count"}}}}. Then one line per message in log-time order:
{"topic", "log_time", "message"}: JSON messages as they are, CDR `sensor_msgs/msg/LaserScan` decoded
by `mcap-ros2-support` (NaN ranges as null).
"""
import json
import math
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def plain(values):
    return [None if math.isnan(v) else v for v in values]


def main():
    with open(sys.argv[1], "rb") as f:
        reader = make_reader(f)
        factory = DecoderFactory()
        decoders = {}
        summary = reader.get_summary()
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        channels = {}
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            channels[ch.topic] = {"schema": schema.name if schema else None,
                                  "schema_encoding": schema.encoding if schema else None,
                                  "message_encoding": ch.message_encoding, "count": counts.get(cid, 0)}
        indexed = all(ci.message_index_offsets for ci in summary.chunk_indexes)
        print(json.dumps({"summary": {"chunks": len(summary.chunk_indexes),
                                      "chunk_indexes": len(summary.chunk_indexes),
                                      "message_indexed": indexed, "channels": channels}}))
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.message_encoding == "json":
                body = json.loads(message.data)
            else:
                if channel.id not in decoders:
                    decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
                decoded = decoders[channel.id](message.data)
                body = {"frame_id": decoded.header.frame_id,
                        "sec": decoded.header.stamp.sec, "nanosec": decoded.header.stamp.nanosec,
                        "angle_min": decoded.angle_min, "angle_increment": decoded.angle_increment,
                        "ranges": plain(decoded.ranges)}
            print(json.dumps({"topic": channel.topic, "log_time": message.log_time, "message": body}))


if __name__ == "__main__":
    main()
