"""Field-level checks of a replay output bag with both reference readers: mcap-ros2-support
(decodes from the embedded schema text) and rosbags (AnyReader with the embedded msgdefs, QoS
metadata parsed, every message re-serialized and compared byte for byte with what Rust wrote).

usage: check_output.py OUT EXPECT.json
OUT: a .mcap file, or a rosbag2 directory (its .mcap is decoded by mcap-ros2-support; rosbags reads
     the directory through its metadata.yaml, checked by check_rosbag2_dir.py)
EXPECT: {"stamps": [[sec, nsec], ..], "log_times": [..], "frame_id": .., "world_frame": ..,
         "namespace": .., "height": H, "width": W, "window": N, "has_motion": bool,
         "motion_steps": frames from the motion source to the query, "track_len": positions per track,
         "inputs": {topic: [type, count], ..} (optional: the input copy of --with-inputs)}
"""

import json
import math
import sys
from pathlib import Path

from common import require

require("rosbags", "numpy", "mcap", "mcap_ros2")
import numpy as np  # noqa: E402

FAIL = []


def check(cond, what):
    if not cond:
        FAIL.append(what)


def main():
    out, exp = Path(sys.argv[1]), json.load(open(sys.argv[2]))
    ns = exp["namespace"]
    types = {
        ns + "/points": "sensor_msgs/msg/PointCloud2",
        ns + "/track_markers": "visualization_msgs/msg/MarkerArray",
        ns + "/tracks": "dept3r_msgs/msg/TrackArray",
        ns + "/depth": "sensor_msgs/msg/Image",
        "/tf": "tf2_msgs/msg/TFMessage",
        ns + "/window_state": "dept3r_msgs/msg/WindowState",
        ns + "/odom": "nav_msgs/msg/Odometry",
        ns + "/path": "nav_msgs/msg/Path",
    }
    # The map comes at most map.rate Hz of stamps, so not necessarily once per output.
    rated = {ns + "/map": "sensor_msgs/msg/PointCloud2"}
    odom_frame = exp.get("odom_frame", "dept3r_odom")
    if exp["has_motion"]:
        types[ns + "/motion"] = "sensor_msgs/msg/PointCloud2"
    stamps = [tuple(s) for s in exp["stamps"]]
    n = len(stamps)
    inputs = exp.get("inputs", {})
    mcap_file = out
    if out.is_dir():
        (mcap_file,) = sorted(out.glob("*.mcap"))

    # --- mcap-ros2-support
    from mcap_ros2.reader import read_ros2_messages

    by_topic = {}
    for m in read_ros2_messages(str(mcap_file)):
        by_topic.setdefault(m.channel.topic, []).append(m)
        check(m.schema.encoding == "ros2msg", "schema encoding %s" % m.schema.encoding)
        check(m.channel.message_encoding == "cdr", "message encoding")
    for topic, t in types.items():
        msgs = by_topic.get(topic, [])
        check(len(msgs) == n, "%s: %d messages, expected %d" % (topic, len(msgs), n))
        for i, m in enumerate(msgs[:n]):
            check(m.schema.name == t, "%s type %s" % (topic, m.schema.name))
            check(m.log_time_ns == exp["log_times"][i], "%s log_time %d" % (topic, m.log_time_ns))
            r = m.ros_msg
            hdr = r.transforms[0].header if topic == "/tf" else (
                r.markers[-1].header if topic.endswith("markers") else r.header)
            check((hdr.stamp.sec, hdr.stamp.nanosec) == stamps[i], "%s stamp %s" % (topic, hdr.stamp))
            want_frame = {ns + "/window_state": exp["world_frame"], ns + "/odom": odom_frame,
                          ns + "/path": odom_frame}.get(topic, exp["frame_id"])
            check(hdr.frame_id == want_frame, "%s frame_id %r" % (topic, hdr.frame_id))
    extra = set(by_topic) - set(types) - set(inputs) - set(rated)
    check(not extra, "unexpected topics %s" % extra)
    for topic, (t, count) in inputs.items():
        msgs = by_topic.get(topic, [])
        check(len(msgs) == count, "input %s: %d messages, expected %d" % (topic, len(msgs), count))
        for m in msgs:
            check(m.schema.name == t, "input %s type %s" % (topic, m.schema.name))
        # Each input sits at the log time of an output or of a frame that entered the window.
        if t.endswith("Image") and msgs:
            check(m.ros_msg.header.frame_id == exp["frame_id"], "input frame_id")

    h, w = exp["height"], exp["width"]
    for i, m in enumerate(by_topic.get(ns + "/points", [])):
        c = m.ros_msg
        check((c.height, c.width) == (h, w), "cloud size %dx%d" % (c.width, c.height))
        check([(f.name, f.offset, f.datatype, f.count) for f in c.fields] ==
              [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("rgb", 12, 7, 1), ("confidence", 16, 7, 1)],
              "cloud fields %s" % c.fields)
        check(c.point_step == 20 and c.row_step == 20 * w and len(c.data) == 20 * w * h, "cloud steps")
        check(c.is_dense is False and c.is_bigendian is False, "cloud flags")
        if len(c.data) == 20 * w * h:
            pts = np.frombuffer(bytes(c.data), dtype="<f4").reshape(h, w, 5)
            check(np.isnan(pts[0, :, 0]).all(), "row 0 (low confidence) is not NaN")
            check(np.allclose(pts[1:, :, 2], 1.0), "plane model points are not at z = 1")
    for m in by_topic.get(ns + "/motion", []):
        c = m.ros_msg
        check([f.name for f in c.fields] == ["x", "y", "z", "dx", "dy", "dz", "confidence"], "motion fields")
        check(c.point_step == 28 and len(c.data) == 28 * w * h and (c.height, c.width) == (h, w), "motion size")
        if len(c.data) == 28 * w * h:
            v = np.frombuffer(bytes(c.data), dtype="<f4").reshape(h, w, 7)
            check(np.allclose(v[1:, :, 3], 0.01 * exp["motion_steps"], atol=1e-6), "motion dx %s" % v[1, 1, 3])
    for m in by_topic.get(ns + "/depth", []):
        d = m.ros_msg
        check(d.encoding == "32FC1" and d.step == 4 * w and len(d.data) == 4 * w * h and d.is_bigendian == 0,
              "depth layout")
    for m in by_topic.get("/tf", []):
        t = m.ros_msg.transforms[0]
        q = t.transform.rotation
        # The odometry frame hangs under the image frame, never the other way round.
        check(t.child_frame_id == odom_frame, "tf child %s" % t.child_frame_id)
        check(t.header.frame_id == exp["frame_id"], "tf parent %s" % t.header.frame_id)
    for m in by_topic.get(ns + "/odom", []):
        check(m.ros_msg.child_frame_id == exp["frame_id"], "odom child %s" % m.ros_msg.child_frame_id)
    for i, m in enumerate(by_topic.get(ns + "/path", [])):
        check(len(m.ros_msg.poses) == i + 1, "path of %d poses at output %d" % (len(m.ros_msg.poses), i))
    maps = by_topic.get(ns + "/map", [])
    check(0 < len(maps) <= n, "%d maps for %d outputs" % (len(maps), n))
    for m in maps:
        c = m.ros_msg
        check(c.header.frame_id == odom_frame and c.height == 1 and c.point_step == 16, "map layout")
        check(abs(math.sqrt(q.x**2 + q.y**2 + q.z**2 + q.w**2) - 1) < 1e-9, "tf quaternion norm")
    for i, m in enumerate(by_topic.get(ns + "/window_state", [])[:n]):
        s = m.ros_msg
        check(len(s.stamps) == exp["window"] and s.query_index == exp["window"] - 1, "window stamps")
        check((s.stamps[-1].sec, s.stamps[-1].nanosec) == stamps[i], "window query stamp")
        check(len(s.camera_poses) == exp["window"] and len(s.intrinsics) == 9 * exp["window"], "window poses")
        check((s.input_width, s.input_height) == (w, h), "window input size")
        check(s.reset == (i == 0), "window reset flag")
    for i, m in enumerate(by_topic.get(ns + "/track_markers", [])):
        ms = m.ros_msg.markers
        check(len(ms) > 0, "no markers")
        if i == 0:
            check(ms[0].action == 3, "first marker array does not start with DELETEALL")
        ids = [k.id for k in ms if k.action != 3]
        check(len(ids) == len(set(ids)), "duplicate marker ids")
        check(all(k.type == 4 and k.ns == "dept3r_tracks" for k in ms if k.action == 0), "marker type")
    for m in by_topic.get(ns + "/tracks", []):
        tr = m.ros_msg.tracks
        check(len(tr) > 0, "no tracks")
        for t in tr:
            check(len(t.positions) == len(t.stamps) == len(t.confidences) == exp["track_len"],
                  "track lengths %d %d %d" % (len(t.positions), len(t.stamps), len(t.confidences)))
            dx = [p.x - t.positions[0].x for p in t.positions]
            check(np.allclose(dx, [0.01 * k * (exp["window"] - 1) / max(exp["track_len"] - 1, 1)
                                   for k in range(exp["track_len"])], atol=1e-6), "track motion %s" % dx)

    # --- rosbags
    from rosbags.highlevel import AnyReader

    with AnyReader([out]) as r:
        conns = {c.topic: c for c in r.connections}
        check(set(conns) == set(types) | set(inputs) | set(rated), "rosbags topics %s" % sorted(conns))
        for topic, t in types.items():
            c = conns.get(topic)
            if c is None:
                continue
            check(c.msgtype == t, "rosbags type %s" % c.msgtype)
            qos = c.ext.offered_qos_profiles
            check(len(qos) == 1, "%s: offered_qos_profiles %r" % (topic, qos))
        count = 0
        for c, ts, raw in r.messages():
            msg = r.deserialize(raw, c.msgtype)
            again = bytes(r.typestore.serialize_cdr(msg, c.msgtype))
            check(again == bytes(raw), "%s: rosbags re-serialization differs" % c.topic)
            count += 1
        want = n * len(types) + sum(c for _, c in inputs.values()) + len(maps)
        check(count == want, "rosbags read %d messages, expected %d" % (count, want))

    for f in FAIL[:30]:
        print("FAIL", f)
    print("checked %d topics x %d outputs" % (len(types), n))
    sys.exit(1 if FAIL else 0)


main()
