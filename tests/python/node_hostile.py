"""Issue 21 item 6: dept3r_node under a hostile peer (Eclipse Cyclone DDS, PyPI `cyclonedds`).

Publishes, one case at a time, input that a broken or malicious peer could send on the node's
subscribed topics (rt/image, rt/camera_info, rt/image/compressed): extreme image shapes, PNG
bombs, malformed CDR (written as raw bytes under the right type name, so the node's reader
matches and receives them) and NaN CameraInfo. After each case it waits for the node's
/diagnostics to change and records which counters moved. Then it publishes a valid stream and
counts the node's ~/points clouds. Prints one JSON line; tests/node_hostile.rs judges it.

The node reads one image transport (its `image_transport` parameter), so TRANSPORT picks the
cases: `raw` sends the Image and CameraInfo cases and a raw valid stream, `compressed` the
CompressedImage cases and a PNG valid stream.

Each hostile sample is sent at most SENDS times (the node's subscriptions are best effort, so a
sample may be lost) and each wait is bounded, so the whole run is bounded by SECONDS.
Run inside a private network namespace only; Cyclone is restricted to lo and 127.0.0.1.

usage: node_hostile.py DOMAIN SECONDS TRANSPORT
"""

import binascii
import json
import math
import os
import struct
import sys
import time
import types
import zlib
from dataclasses import dataclass

DOMAIN = int(sys.argv[1])
SECONDS = float(sys.argv[2])
TRANSPORT = sys.argv[3]
assert TRANSPORT in ("raw", "compressed"), TRANSPORT
SENDS = 3
WAIT_PER_SEND = 2.5

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ros_idl import LOCALHOST_URI  # noqa: E402

os.environ["CYCLONEDDS_URI"] = LOCALHOST_URI

from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.idl import IdlStruct  # noqa: E402
from cyclonedds.idl.types import array, float64, int32, uint8, uint32  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402

from ros_idl import (CameraInfo, CompressedImage, DiagnosticArray, Header, Image,  # noqa: E402
                     PointCloud2, Time, camera_info)

start = time.time()
deadline = start + SECONDS
reliable = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(8),
               Policy.Durability.Volatile)
best_effort = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(8),
                  Policy.Durability.Volatile)

dp = DomainParticipant(DOMAIN)
img_w = DataWriter(dp, Topic(dp, "rt/image", Image), qos=reliable)
info_w = DataWriter(dp, Topic(dp, "rt/camera_info", CameraInfo), qos=reliable)
comp_w = DataWriter(dp, Topic(dp, "rt/image/compressed", CompressedImage), qos=reliable)
diag_r = DataReader(dp, Topic(dp, "rt/diagnostics", DiagnosticArray), qos=reliable)
points_r = DataReader(dp, Topic(dp, "rt/dept3r/points", PointCloud2), qos=best_effort)

report = {"cases": [], "errors": [], "points": 0, "diagnostics": {}}
diag = {}


def poll_diagnostics():
    """Takes the waiting /diagnostics messages; `diag` becomes the newest one's values."""
    global diag
    got = False
    for d in diag_r.take(N=50):
        if d.status:
            diag = {kv.key: kv.value for kv in d.status[0].values}
            diag["level"] = str(d.status[0].level)
            diag["message"] = d.status[0].message
            got = True
    return got


def counters(d):
    """The counters a bad input can move: every bad-input cause and the drop counts."""
    out = {}
    for k, v in d.items():
        if k.startswith("bad input: ") or k in ("images without camera_info", "model errors",
                                                "queue drops", "window resets"):
            try:
                out[k] = int(v)
            except ValueError:
                pass
    return out


def bad_total(d):
    return sum(v for k, v in counters(d).items() if k.startswith("bad input: "))


# Discovery: every writer matched by the node, and the node's diagnostics arriving.
while time.time() < deadline:
    poll_diagnostics()
    image_w = img_w if TRANSPORT == "raw" else comp_w
    if diag and all(w.get_matched_subscriptions() for w in (image_w, info_w)):
        break
    time.sleep(0.1)
else:
    report["errors"].append("the node never matched the peer's writers")
    print(json.dumps(report))
    sys.exit(0)


# Malformed CDR. Cyclone checks what it writes against the writer's type, so each malformed
# payload is the valid serialization of a made-up struct that carries the ROS type name: the
# node's reader matches by that name and receives the bytes, which are not its type's layout.
def lie(ros_type, fields):
    """A struct named like `ros_type` whose layout is `fields`, and a writer for it on the
    topic that type is published on."""
    topic = {"Image": "rt/image", "CameraInfo": "rt/camera_info",
             "CompressedImage": "rt/image/compressed"}[ros_type]
    def body(ns):
        ns["__annotations__"] = dict(fields)
    cls = dataclass(types.new_class(f"Lie{len(LIES)}", (IdlStruct,),
                                    {"typename": f"sensor_msgs::msg::dds_::{ros_type}_"}, body))
    # Its own participant: one participant does not hold two topics of one name with
    # different types.
    p = DomainParticipant(DOMAIN)
    w = DataWriter(p, Topic(p, topic, cls), qos=reliable)
    LIES.append((p, w, topic))
    return cls, w


LIES = []
HEAD = [("sec", int32), ("nanosec", uint32)]
ShortImage, short_image_w = lie("Image", [("a", uint8), ("b", uint8), ("c", uint8)])
StringLie, string_lie_w = lie("Image", HEAD + [("len", uint32), ("tail", array[uint8, 24])])
DataLie, data_lie_w = lie("Image", HEAD + [("frame_id", str), ("height", uint32),
                                           ("width", uint32), ("encoding", str),
                                           ("is_bigendian", uint8), ("step", uint32),
                                           ("len", uint32), ("tail", array[uint8, 16])])
ShortInfo, short_info_w = lie("CameraInfo", [("a", uint8), ("b", uint8)])
DLie, d_lie_w = lie("CameraInfo", HEAD + [("frame_id", str), ("height", uint32),
                                          ("width", uint32), ("model", str), ("len", uint32),
                                          ("tail", array[float64, 2])])
CompLie, comp_lie_w = lie("CompressedImage", HEAD + [("frame_id", str), ("format", str),
                                                    ("len", uint32), ("tail", array[uint8, 8])])

# Discovery of the lying writers too.
# (Only those on a topic the node reads: rt/image or rt/image/compressed by the transport.)
READ = {"rt/camera_info", "rt/image" if TRANSPORT == "raw" else "rt/image/compressed"}
while time.time() < deadline and not all(w.get_matched_subscriptions()
                                         for _, w, t in LIES if t in READ):
    time.sleep(0.1)


def png(w, h, rows):
    """A grey PNG whose IHDR says `w`x`h`; `rows` is the raw (filtered) scanline data."""
    def chunk(kind, data):
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", binascii.crc32(kind + data) & 0xFFFFFFFF))
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows, 9))
            + chunk(b"IEND", b""))


W, H, F = 280, 224, 200.0
sec = 6000


def next_sec():
    global sec
    sec += 1
    return sec


def case_mono_1x100000():
    s = next_sec()
    info_w.write(camera_info(s, 7, "hostile", 1, 100000, 200.0))
    img_w.write(Image(Header(Time(s, 7), "hostile"), 100000, 1, "mono8", 0, 1,
                      bytes(range(256)) * 390 + bytes(160)))


def case_png_bomb():
    # IHDR claims 60000x60000 (3.6 GB of grey pixels); the compressed rows are a few bytes.
    comp_w.write(CompressedImage(Header(Time(next_sec(), 7), "hostile"), "png",
                                 png(60000, 60000, b"\0" * 60001)))


def case_png_1x200000():
    s = next_sec()
    info_w.write(camera_info(s, 7, "hostile", 1, 200000, 200.0))
    comp_w.write(CompressedImage(Header(Time(s, 7), "hostile"), "png",
                                 png(1, 200000, b"\x00\x80" * 200000)))


def case_short_image():
    short_image_w.write(ShortImage(1, 2, 3))


def case_image_string_length():
    # frame_id says 2^31 - 1 bytes and 24 follow.
    string_lie_w.write(StringLie(next_sec(), 7, 0x7FFFFFFF, [0] * 24))


def case_image_sequence_2_31():
    # data says 2^31 bytes and 16 follow.
    data_lie_w.write(DataLie(next_sec(), 7, "hostile", 4, 4, "mono8", 0, 4, 1 << 31, [0] * 16))


def case_image_rows_lie():
    # Valid CDR whose header claims 2^32 - 1 rows of step 2^32 - 1 over 16 bytes of data.
    img_w.write(Image(Header(Time(next_sec(), 7), "hostile"), 0xFFFFFFFF, 4, "mono8", 0,
                      0xFFFFFFFF, bytes(16)))


def case_short_camera_info():
    short_info_w.write(ShortInfo(1, 2))


def case_camera_info_sequence_2_31():
    # d (float64[]) says 2^31 elements and 2 follow.
    d_lie_w.write(DLie(next_sec(), 7, "hostile", H, W, "plumb_bob", 1 << 31, [0.0, 0.0]))


def case_compressed_sequence_2_31():
    comp_lie_w.write(CompLie(next_sec(), 7, "hostile", "png", 1 << 31, list(b"\x89PNG\r\n\x1a\n")))


def case_nan_camera_info():
    info_w.write(camera_info(next_sec(), 7, "hostile", W, H, F, [math.nan] * 9))


COMPRESSED_CASES = [
    ("PNG bomb 60000x60000", case_png_bomb),
    ("PNG 1x200000", case_png_1x200000),
    ("CompressedImage data length 2^31", case_compressed_sequence_2_31),
]
RAW_CASES = [
    ("mono8 1x100000 image", case_mono_1x100000),
    ("short Image payload", case_short_image),
    ("Image frame_id length 2^31-1", case_image_string_length),
    ("Image data length 2^31", case_image_sequence_2_31),
    ("Image rows x step lie", case_image_rows_lie),
    ("short CameraInfo payload", case_short_camera_info),
    ("CameraInfo d length 2^31", case_camera_info_sequence_2_31),
    ("NaN CameraInfo", case_nan_camera_info),
]
CASES = RAW_CASES if TRANSPORT == "raw" else COMPRESSED_CASES

for name, send in CASES:
    poll_diagnostics()
    before = dict(diag)
    case = {"name": name, "sends": 0, "counted": False, "seconds": 0.0}
    t0 = time.time()
    try:
        while case["sends"] < SENDS and not case["counted"] and time.time() < deadline - 15:
            send()
            case["sends"] += 1
            until = min(time.time() + WAIT_PER_SEND, deadline - 15)
            while time.time() < until:
                if poll_diagnostics() and bad_total(diag) > bad_total(before):
                    case["counted"] = True
                    break
                time.sleep(0.05)
    except Exception as e:  # a case the peer cannot even send is reported, not fatal
        report["errors"].append(f"{name}: cannot send: {e}")
    # One more diagnostics period, so that a counter the worker moves late is seen too.
    settle = time.time() + 1.2
    while time.time() < settle:
        poll_diagnostics()
        time.sleep(0.05)
    a, b = counters(before), counters(diag)
    case["moved"] = {k: v - a.get(k, 0) for k, v in b.items() if v != a.get(k, 0)}
    case["seconds"] = round(time.time() - t0, 2)
    report["cases"].append(case)

# A valid stream afterwards: the node must still pair, run and publish.
pixels = bytes((x * 255 // W) if c == 0 else (y * 255 // H) if c == 1 else 90
               for y in range(H) for x in range(W) for c in range(3))
grey_png = png(W, H, b"".join(b"\0" + bytes(x % 256 for x in range(W)) for _ in range(H)))
clouds = []
while time.time() < deadline:
    s = next_sec()
    info_w.write(camera_info(s, 7, "cyclone_optical", W, H, F))
    if TRANSPORT == "raw":
        img_w.write(Image(Header(Time(s, 7), "cyclone_optical"), H, W, "rgb8", 0, W * 3, pixels))
    else:
        comp_w.write(CompressedImage(Header(Time(s, 7), "cyclone_optical"), "png", grey_png))
    time.sleep(0.1)
    clouds.extend(c for c in points_r.take(N=20) if c.header.frame_id == "cyclone_optical")
    if len(clouds) >= 2:
        break
report["points"] = len(clouds)
for c in clouds:
    if (c.width, c.height) != (70, 56) or len(c.data) != c.row_step * c.height:
        report["errors"].append(f"points {c.width}x{c.height}, {len(c.data)} bytes")
settle = time.time() + 1.2
while time.time() < settle:
    poll_diagnostics()
    time.sleep(0.05)
report["diagnostics"] = diag
report["seconds"] = round(time.time() - start, 2)
print(json.dumps(report))
sys.stdout.flush()
