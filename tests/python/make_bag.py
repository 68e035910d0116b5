"""Writes a small ROS 2 input bag with an independent encoder, for the replay tests.

usage: make_bag.py {rosbags|mcap} OUT [--kind normal|topicless|empty] [--frames N]
                   [--encodings rgb8,bgr8,...] [--width W] [--height H] [--chunk-size B]
                   [--storage mcap|sqlite3] [--split K]

rosbags writes a rosbag2 directory (metadata.yaml + uncompressed .mcap or sqlite3 .db3, Humble
typestore) with each CameraInfo after its image; with --split K, frames from K on go to a
second storage file OUT_1 and metadata.yaml lists both (as rosbag2's --max-bag-size does); mcap-ros2-support writes a bare zstd .mcap from dicts and schema
text, with each CameraInfo before its image. Frame i has stamp 1.7e9 s + i * 0.1 s.
"""

import argparse
import sys

from common import require

require("rosbags", "numpy", "mcap", "mcap_ros2")
import numpy as np  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

T0 = 1_700_000_000 * 10**9
DT = 100_000_000
BPP = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "16UC1": 2}


def frames(args):
    encs = args.encodings.split(",")
    for i in range(args.frames):
        enc = encs[i % len(encs)]
        w, h = args.width, args.height
        step = w * BPP[enc]
        data = (np.arange(h * step, dtype=np.uint32) * 7 + i) % 251
        stamp = T0 + i * DT
        yield i, stamp, enc, w, h, step, data.astype(np.uint8)


def k_of(w, h):
    f = 0.8 * w
    return [f, 0.0, (w - 1) / 2, 0.0, f, (h - 1) / 2, 0.0, 0.0, 1.0]


def with_rosbags(args):
    if args.split is None:
        return write_rosbags(args, args.out, range(args.frames))
    split_rosbags(args)


def split_rosbags(args):
    """Two rosbags bags (frames before and from K), joined into one directory whose
    metadata.yaml lists both files with their counts, as rosbag2 writes a split bag."""
    import shutil
    import tempfile
    from pathlib import Path

    from ruamel.yaml import YAML  # rosbags' own YAML library

    yaml = YAML(typ="safe")
    out = Path(args.out)
    out.mkdir()
    merged = None
    with tempfile.TemporaryDirectory() as tmp:
        for part, frames_of in enumerate([range(args.split), range(args.split, args.frames)]):
            d = Path(tmp) / ("p%d" % part)
            write_rosbags(args, d, frames_of)
            meta = yaml.load((d / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
            (src,) = meta["relative_file_paths"]
            name = "%s_%d%s" % (out.name, part, Path(src).suffix)
            shutil.move(str(d / src), str(out / name))
            meta["files"][0]["path"] = name
            if merged is None:
                merged = meta
                merged["relative_file_paths"] = [name]
                continue
            merged["relative_file_paths"].append(name)
            merged["files"].append(meta["files"][0])
            merged["message_count"] += meta["message_count"]
            end = max(meta["starting_time"]["nanoseconds_since_epoch"] + meta["duration"]["nanoseconds"],
                      merged["starting_time"]["nanoseconds_since_epoch"] + merged["duration"]["nanoseconds"])
            merged["duration"]["nanoseconds"] = end - merged["starting_time"]["nanoseconds_since_epoch"]
            counts = {t["topic_metadata"]["name"]: t for t in merged["topics_with_message_count"]}
            for t in meta["topics_with_message_count"]:
                counts[t["topic_metadata"]["name"]]["message_count"] += t["message_count"]
    with open(out / "metadata.yaml", "w") as f:
        yaml.dump({"rosbag2_bagfile_information": merged}, f)


def write_rosbags(args, out, frames_of):
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    Image = ts.types["sensor_msgs/msg/Image"]
    Info = ts.types["sensor_msgs/msg/CameraInfo"]
    Roi = ts.types["sensor_msgs/msg/RegionOfInterest"]
    String = ts.types["std_msgs/msg/String"]
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[args.storage]
    with Writer(out, version=9 if args.storage == "mcap" else 8, storage_plugin=plugin) as w:
        if args.kind == "empty":
            w.add_connection("/cam/image_raw", "sensor_msgs/msg/Image", typestore=ts)
            return
        if args.kind == "topicless":
            c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
            for i in range(3):
                w.write(c, T0 + i, ts.serialize_cdr(String(data="hi %d" % i), "std_msgs/msg/String"))
            return
        ci = w.add_connection("/cam/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        cc = w.add_connection("/cam/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        for i, stamp, enc, wd, h, step, data in frames(args):
            if i not in frames_of:
                continue
            hdr = Header(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id="cam_optical")
            img = Image(header=hdr, height=h, width=wd, encoding=enc, is_bigendian=0, step=step, data=data)
            info = Info(header=hdr, height=h, width=wd, distortion_model="plumb_bob",
                        d=np.zeros(5), k=np.array(k_of(wd, h)), r=np.eye(3).ravel(),
                        p=np.zeros(12), binning_x=0, binning_y=0,
                        roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
            w.write(ci, stamp, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
            w.write(cc, stamp + 1000, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))


def with_mcap(args):
    from mcap_ros2.writer import Writer

    ts = get_typestore(Stores.ROS2_HUMBLE)
    defs = {t: ts.generate_msgdef(t, ros_version=2)[0]
            for t in ("sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo", "std_msgs/msg/String")}
    with open(args.out, "wb") as f:
        w = Writer(f, chunk_size=args.chunk_size)
        if args.kind == "empty":
            w.finish()
            return
        if args.kind == "topicless":
            s = w.register_msgdef("std_msgs/msg/String", defs["std_msgs/msg/String"])
            for i in range(3):
                w.write_message("/chatter", s, {"data": "hi"}, log_time=T0 + i, publish_time=T0 + i)
            w.finish()
            return
        si = w.register_msgdef("sensor_msgs/msg/Image", defs["sensor_msgs/msg/Image"])
        sc = w.register_msgdef("sensor_msgs/msg/CameraInfo", defs["sensor_msgs/msg/CameraInfo"])
        for i, stamp, enc, wd, h, step, data in frames(args):
            hdr = {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}, "frame_id": "cam_optical"}
            info = {"header": hdr, "height": h, "width": wd, "distortion_model": "plumb_bob",
                    "d": [0.0] * 5, "k": k_of(wd, h), "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                    "p": [0.0] * 12, "binning_x": 0, "binning_y": 0,
                    "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}
            img = {"header": hdr, "height": h, "width": wd, "encoding": enc, "is_bigendian": 0,
                   "step": step, "data": data.tobytes()}
            w.write_message("/cam/camera_info", sc, info, log_time=stamp - 1000, publish_time=stamp - 1000)
            w.write_message("/cam/image_raw", si, img, log_time=stamp, publish_time=stamp)
        w.finish()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("writer", choices=["rosbags", "mcap"])
    ap.add_argument("out")
    ap.add_argument("--kind", default="normal", choices=["normal", "topicless", "empty"])
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--encodings", default="rgb8")
    ap.add_argument("--width", type=int, default=56)
    ap.add_argument("--height", type=int, default=42)
    ap.add_argument("--chunk-size", type=int, default=1 << 20, help="mcap writer only")
    ap.add_argument("--storage", default="mcap", choices=["mcap", "sqlite3"], help="rosbags writer only")
    ap.add_argument("--split", type=int, help="rosbags writer only: frames from K in a second file")
    args = ap.parse_args()
    {"rosbags": with_rosbags, "mcap": with_mcap}[args.writer](args)
    print("wrote", args.out)


main()
