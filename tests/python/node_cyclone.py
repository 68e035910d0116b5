"""Issue 5 test (c): an independent DDS (Eclipse Cyclone DDS, PyPI `cyclonedds`) talks to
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
from dataclasses import dataclass, field

DOMAIN = int(sys.argv[1])
SECONDS = float(sys.argv[2])

os.environ["CYCLONEDDS_URI"] = (
    "<CycloneDDS><Domain id='any'>"
    "<General><Interfaces><NetworkInterface name='lo' multicast='false'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General>"
    "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
    "<MaxAutoParticipantIndex>20</MaxAutoParticipantIndex>"
    "<Peers><Peer address='127.0.0.1'/></Peers></Discovery>"
    "<Internal><SocketReceiveBufferSize min='4MB'/></Internal>"
    "</Domain></CycloneDDS>"
)

from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.idl import IdlStruct  # noqa: E402
from cyclonedds.idl.types import array, float32, float64, int32, sequence, uint8, uint32  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Duration(IdlStruct, typename="builtin_interfaces::msg::dds_::Duration_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


@dataclass
class RegionOfInterest(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
    x_offset: uint32
    y_offset: uint32
    height: uint32
    width: uint32
    do_rectify: bool


@dataclass
class CameraInfo(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
    header: Header
    height: uint32
    width: uint32
    distortion_model: str
    d: sequence[float64]
    k: array[float64, 9]
    r: array[float64, 9]
    p: array[float64, 12]
    binning_x: uint32
    binning_y: uint32
    roi: RegionOfInterest


@dataclass
class PointField(IdlStruct, typename="sensor_msgs::msg::dds_::PointField_"):
    name: str
    offset: uint32
    datatype: uint8
    count: uint32


@dataclass
class PointCloud2(IdlStruct, typename="sensor_msgs::msg::dds_::PointCloud2_"):
    header: Header
    height: uint32
    width: uint32
    fields: sequence[PointField]
    is_bigendian: bool
    point_step: uint32
    row_step: uint32
    data: sequence[uint8]
    is_dense: bool


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3
    rotation: Quaternion


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: sequence[TransformStamped]


@dataclass
class ColorRGBA(IdlStruct, typename="std_msgs::msg::dds_::ColorRGBA_"):
    r: float32
    g: float32
    b: float32
    a: float32


@dataclass
class CompressedImage(IdlStruct, typename="sensor_msgs::msg::dds_::CompressedImage_"):
    header: Header
    format: str
    data: sequence[uint8]


@dataclass
class UVCoordinate(IdlStruct, typename="visualization_msgs::msg::dds_::UVCoordinate_"):
    u: float32
    v: float32


@dataclass
class MeshFile(IdlStruct, typename="visualization_msgs::msg::dds_::MeshFile_"):
    filename: str
    data: sequence[uint8]


@dataclass
class Marker(IdlStruct, typename="visualization_msgs::msg::dds_::Marker_"):
    header: Header
    ns: str
    id: int32
    type: int32
    action: int32
    pose: Pose
    scale: Vector3
    color: ColorRGBA
    lifetime: Duration
    frame_locked: bool
    points: sequence[Point]
    colors: sequence[ColorRGBA]
    texture_resource: str
    texture: CompressedImage
    uv_coordinates: sequence[UVCoordinate]
    text: str
    mesh_resource: str
    mesh_file: MeshFile
    mesh_use_embedded_materials: bool


@dataclass
class MarkerArray(IdlStruct, typename="visualization_msgs::msg::dds_::MarkerArray_"):
    markers: sequence[Marker]


@dataclass
class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    key: str
    value: str


@dataclass
class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    level: uint8
    name: str
    message: str
    hardware_id: str
    values: sequence[KeyValue]


@dataclass
class DiagnosticArray(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
    header: Header
    status: sequence[DiagnosticStatus]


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
    if tr.header.frame_id != "dept3r_world" or tr.child_frame_id != "cyclone_optical" \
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
