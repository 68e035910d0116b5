"""Interop test: an independent DDS (Eclipse Cyclone DDS, PyPI `cyclonedds`) talks to
dept3r_node under the ROS 2 type names.

Publishes sensor_msgs Image + CameraInfo on rt/image and rt/camera_info, subscribes to the
node's rt/dept3r/points, rt/dept3r/depth, rt/dept3r/track_markers, rt/tf and rt/diagnostics, and
checks contents. Cyclone matches readers and writers by type name, so a wrong name fails here.
Cyclone is restricted to lo without multicast, peer 127.0.0.1, with a 4 MB receive buffer.
Run by tests/node_cyclone.rs inside a private network namespace; prints one JSON line.

usage: node_cyclone.py DOMAIN SECONDS
"""

import json
import os
import sys
import time

DOMAIN = int(sys.argv[1])
SECONDS = float(sys.argv[2])

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ros_idl import LOCALHOST_URI  # noqa: E402

os.environ["CYCLONEDDS_URI"] = LOCALHOST_URI

from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402
from ros_idl import (  # noqa: E402
    Time,
    Duration,
    Header,
    Image,
    RegionOfInterest,
    CameraInfo,
    PointField,
    PointCloud2,
    Vector3,
    Point,
    Quaternion,
    Pose,
    Transform,
    TransformStamped,
    TFMessage,
    ColorRGBA,
    CompressedImage,
    UVCoordinate,
    MeshFile,
    Marker,
    MarkerArray,
    KeyValue,
    DiagnosticStatus,
    DiagnosticArray,
)

W, H, F = 280, 224, 200.0
reliable = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(5),
               Policy.Durability.Volatile)
best_effort = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(5), Policy.Durability.Volatile)

dp = DomainParticipant(DOMAIN)
img_w = DataWriter(dp, Topic(dp, "rt/image", Image), qos=reliable)
info_w = DataWriter(dp, Topic(dp, "rt/camera_info", CameraInfo), qos=reliable)
readers = {
    "points": DataReader(dp, Topic(dp, "rt/dept3r/points", PointCloud2), qos=best_effort),
    "depth": DataReader(dp, Topic(dp, "rt/dept3r/depth", Image), qos=best_effort),
    "tracks": DataReader(dp, Topic(dp, "rt/dept3r/track_markers", MarkerArray), qos=reliable),
    "tf": DataReader(dp, Topic(dp, "rt/tf", TFMessage), qos=reliable),
    "diagnostics": DataReader(dp, Topic(dp, "rt/diagnostics", DiagnosticArray), qos=reliable),
}
got = {k: [] for k in readers}
pixels = bytes((x * 255 // W) if c == 0 else (y * 255 // H) if c == 1 else 90
               for y in range(H) for x in range(W) for c in range(3))
sent = set()
sec = 5000
start = time.time()
while time.time() - start < SECONDS:
    hdr = Header(Time(sec, 7), "cyclone_optical")
    cx, cy = (W - 1) / 2, (H - 1) / 2
    info_w.write(CameraInfo(hdr, H, W, "plumb_bob", [0.0] * 5, [F, 0, cx, 0, F, cy, 0, 0, 1],
                            [1, 0, 0, 0, 1, 0, 0, 0, 1], [F, 0, cx, 0, 0, F, cy, 0, 0, 0, 1, 0],
                            0, 0, RegionOfInterest(0, 0, 0, 0, False)))
    img_w.write(Image(hdr, H, W, "rgb8", 0, W * 3, pixels))
    sent.add((sec, 7))
    sec += 1
    time.sleep(0.1)
    for k, r in readers.items():
        got[k].extend(r.take(N=20))
    if all(len(v) >= 2 for v in got.values()):
        break

report = {"counts": {k: len(v) for k, v in got.items()}, "errors": []}
err = report["errors"]


def stamp_ok(h):
    return (h.stamp.sec, h.stamp.nanosec) in sent


for c in got["points"]:
    if c.header.frame_id != "cyclone_optical" or not stamp_ok(c.header):
        err.append(f"points header {c.header}")
    if (c.width, c.height) != (70, 56):
        err.append(f"points size {c.width}x{c.height}")
    if len(c.data) != c.row_step * c.height or [f.name for f in c.fields][:3] != ["x", "y", "z"]:
        err.append("points layout")
for d in got["depth"]:
    if d.encoding != "32FC1" or (d.width, d.height) != (70, 56) or len(d.data) != 70 * 56 * 4:
        err.append(f"depth {d.encoding} {d.width}x{d.height} {len(d.data)}")
    if not stamp_ok(d.header):
        err.append("depth stamp")
for m in got["tracks"]:
    if not m.markers or any(mk.header.frame_id != "cyclone_optical" for mk in m.markers):
        err.append("tracks markers")
for t in got["tf"]:
    tr = t.transforms[0]
    if tr.header.frame_id != "cyclone_optical" or tr.child_frame_id != "dept3r_odom" \
            or not stamp_ok(tr.header):
        err.append(f"tf {tr.header} {tr.child_frame_id}")
    q = tr.transform.rotation
    if abs(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w - 1) > 1e-6:
        err.append("tf quaternion not normalised")
for g in got["diagnostics"]:
    if g.status[0].hardware_id != "/dept3r" or not g.status[0].values:
        err.append("diagnostics content")
print(json.dumps(report))
sys.stdout.flush()
