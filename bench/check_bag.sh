#!/usr/bin/env bash
# Checks a `dissect record` bag with Python tools ROS 2 users have: `mcap` + `mcap-ros2-support`
# (the Foxglove decoder: parses each ros2msg schema and decodes every CDR message) and
# `rosbags` (its rosbag2 MCAP reader and typestore). Installed in a throwaway venv under /tmp
# (or $BAG_VENV), never a dependency of the crates.
#
#   bench/check_bag.sh FILE.mcap
set -euo pipefail
bag=${1:?usage: bench/check_bag.sh FILE.mcap}
venv=${BAG_VENV:-/tmp/dissect-bag-venv}
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q mcap mcap-ros2-support rosbags
fi
"$venv/bin/python" - "$bag" <<'PY'
import sys
from collections import Counter
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

path = sys.argv[1]
with open(path, "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    header = reader.get_header()
    print(f"profile {header.profile!r}, library {header.library!r}")
    summary = reader.get_summary()
    for cid, ch in sorted(summary.channels.items()):
        s = summary.schemas[ch.schema_id]
        print(f"channel {ch.topic}: schema {s.name} ({s.encoding}), encoding {ch.message_encoding}, metadata {dict(ch.metadata)}")
    counts = Counter()
    for schema, channel, message, ros in reader.iter_decoded_messages():
        counts[channel.topic] += 1
        if counts[channel.topic] == 1:
            if schema.name == "sensor_msgs/msg/Image":
                print(f"  {channel.topic}: {ros.width}x{ros.height} {ros.encoding} step {ros.step}, "
                      f"stamp {ros.header.stamp.sec}.{ros.header.stamp.nanosec:09d}, {len(ros.data)} bytes")
            elif schema.name == "sensor_msgs/msg/JointState":
                print(f"  {channel.topic}: names {list(ros.name)}, position {[round(p, 4) for p in ros.position]}")
            else:
                print(f"  {channel.topic}: {ros.data!r}")
    print("mcap_ros2 decoded:", dict(counts))

try:
    from pathlib import Path
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        n = Counter()
        for conn, t, raw in r.messages():
            msg = r.deserialize(raw, conn.msgtype)
            n[(conn.topic, conn.msgtype)] += 1
        print("rosbags decoded:", {f"{k[0]} ({k[1]})": v for k, v in n.items()})
except Exception as e:  # report, do not hide, what rosbags made of it
    print(f"rosbags: {type(e).__name__}: {e}")
PY
