"""base_frame from /tf_static, through an independent DDS (Eclipse Cyclone DDS, PyPI `cyclonedds`).

Publishes, as tf2's static broadcaster does (reliable, transient local, keep last 1, every
transform in one message), base_link -> camera_link -> cyclone_optical, plus two bad transforms:
camera_link -> base_link (a loop) and other_parent -> camera_link (a second parent). Then
publishes Image + CameraInfo in cyclone_optical and reads rt/tf and rt/diagnostics of the node
(started with base_frame:=base_link). Prints one JSON line: the transforms seen (parent, child,
quaternion norm) and the last diagnostics values.
Run by tests/node_tf_static.rs inside a private network namespace.

usage: node_tf_static.py DOMAIN SECONDS
"""

import json
import math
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
    Time, Header, Image, RegionOfInterest, CameraInfo, Vector3, Quaternion, Transform,
    TransformStamped, TFMessage, DiagnosticArray,
)

W, H, F = 280, 224, 200.0
FRAME = "cyclone_optical"
reliable = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(5),
               Policy.Durability.Volatile)
static = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(1),
             Policy.Durability.TransientLocal)

dp = DomainParticipant(DOMAIN)
tf_static_w = DataWriter(dp, Topic(dp, "rt/tf_static", TFMessage), qos=static)
img_w = DataWriter(dp, Topic(dp, "rt/image", Image), qos=reliable)
info_w = DataWriter(dp, Topic(dp, "rt/camera_info", CameraInfo), qos=reliable)
tf_r = DataReader(dp, Topic(dp, "rt/tf", TFMessage), qos=reliable)
diag_r = DataReader(dp, Topic(dp, "rt/diagnostics", DiagnosticArray), qos=reliable)


def tf(parent, child, t, q):
    return TransformStamped(Header(Time(0, 0), parent), child,
                            Transform(Vector3(*t), Quaternion(*q)))


# The optical frame's usual rotation: optical z forward is camera_link x.
optical = (-0.5, 0.5, -0.5, 0.5)
tf_static_w.write(TFMessage([
    tf("base_link", "camera_link", (0.2, 0.0, 0.3), (0.0, 0.0, 0.0, 1.0)),
    tf("camera_link", FRAME, (0.0, 0.0, 0.0), optical),
    tf("camera_link", "base_link", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
    tf("other_parent", "camera_link", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
]))

pixels = bytes((x * 255 // W) if c == 0 else (y * 255 // H) if c == 1 else 90
               for y in range(H) for x in range(W) for c in range(3))
seen, diags = [], []
sec = 7000
start = time.time()
while time.time() - start < SECONDS:
    hdr = Header(Time(sec, 3), FRAME)
    cx, cy = (W - 1) / 2, (H - 1) / 2
    info_w.write(CameraInfo(hdr, H, W, "plumb_bob", [0.0] * 5, [F, 0, cx, 0, F, cy, 0, 0, 1],
                            [1, 0, 0, 0, 1, 0, 0, 0, 1], [F, 0, cx, 0, 0, F, cy, 0, 0, 0, 1, 0],
                            0, 0, RegionOfInterest(0, 0, 0, 0, False)))
    img_w.write(Image(hdr, H, W, "rgb8", 0, W * 3, pixels))
    sec += 1
    time.sleep(0.1)
    for m in tf_r.take(N=20):
        for t in m.transforms:
            q = t.transform.rotation
            seen.append([t.header.frame_id, t.child_frame_id,
                         math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)])
    diags.extend(diag_r.take(N=20))
    odom = [s for s in seen if s[:2] == ["dept3r_odom", "base_link"]]
    known = diags and any(v.key == "base_frame chain" and v.value == "base_link -> " + FRAME
                          for v in diags[-1].status[0].values)
    if len(odom) >= 2 and known:
        break

values = {v.key: v.value for v in diags[-1].status[0].values} if diags else {}
print(json.dumps({"tf": seen, "diagnostics": values}))
sys.stdout.flush()
