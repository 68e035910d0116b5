"""Checks a rosbag2 directory written by `dept3r replay --out DIR` the way rosbag2 would read it.

usage: check_rosbag2_dir.py DIR

- rosbags.rosbag2.Reader opens the directory (parsing metadata.yaml) and its counts, duration
  and per-topic counts agree with the messages it reads;
- metadata.yaml has the keys and version 5 layout of rosbag2's own writer
  (rosbag2_storage/src/rosbag2_storage/metadata_io.cpp, Humble), the storage file is
  DIR_0.mcap as `ros2 bag record` names it, and every offered_qos_profiles (in metadata.yaml and
  in the MCAP channels) is a YAML string decoded here by Humble's rules
  (rosbag2_transport/src/rosbag2_transport/qos.cpp: history, reliability, durability and
  liveliness as integers, durations as {sec, nsec}), which Jazzy's parser also takes.
Prints "rosbag2 dir ok: N messages, T topics".
"""

import sys
from pathlib import Path

from common import require

require("rosbags", "mcap")
from mcap.reader import make_reader  # noqa: E402
from rosbags.rosbag2 import Reader  # noqa: E402
from ruamel.yaml import YAML  # noqa: E402

FAIL = []


def check(cond, what):
    if not cond:
        FAIL.append(what)


def humble_qos(text, where):
    """Decodes an offered_qos_profiles string as Humble does; returns the profiles."""
    check(isinstance(text, str), "%s: offered_qos_profiles is not a string" % where)
    profiles = YAML(typ="safe").load(text)
    check(isinstance(profiles, list) and len(profiles) >= 1, "%s: not a list of profiles" % where)
    for p in profiles or []:
        for key in ("history", "depth", "reliability", "durability", "liveliness"):
            check(type(p.get(key)) is int, "%s: %s is %r, not an integer" % (where, key, p.get(key)))
        for key in ("deadline", "lifespan", "liveliness_lease_duration"):
            d = p.get(key)
            check(isinstance(d, dict) and type(d.get("sec")) is int and type(d.get("nsec")) is int,
                  "%s: %s is %r" % (where, key, d))
        check(type(p.get("avoid_ros_namespace_conventions")) is bool, "%s: avoid_ros..." % where)
        check(p.get("history") in (0, 1, 2) and p.get("reliability") in (0, 1, 2)
              and p.get("durability") in (0, 1, 2), "%s: enum out of range %r" % (where, p))
    return profiles


def main():
    d = Path(sys.argv[1])
    meta = YAML(typ="safe").load((d / "metadata.yaml").read_text())
    info = meta["rosbag2_bagfile_information"]
    check(info["version"] == 5, "version %r" % info["version"])
    for key in ("storage_identifier", "duration", "starting_time", "message_count",
                "topics_with_message_count", "compression_format", "compression_mode",
                "relative_file_paths", "files"):
        check(key in info, "metadata.yaml lacks %s" % key)
    name = d.name + "_0.mcap"
    check(info["storage_identifier"] == "mcap", "storage_identifier %r" % info["storage_identifier"])
    check(info["relative_file_paths"] == [name], "relative_file_paths %r" % info["relative_file_paths"])
    check(sorted(p.name for p in d.iterdir()) == sorted(["metadata.yaml", name]),
          "directory holds %s" % sorted(p.name for p in d.iterdir()))
    f0 = info["files"][0]
    check(f0["path"] == name and f0["message_count"] == info["message_count"], "files %r" % f0)
    for t in info["topics_with_message_count"]:
        humble_qos(t["topic_metadata"]["offered_qos_profiles"], "metadata " + t["topic_metadata"]["name"])
        check(t["topic_metadata"]["serialization_format"] == "cdr", "serialization_format")

    with open(d / name, "rb") as f:
        for ch in make_reader(f).get_summary().channels.values():
            humble_qos(ch.metadata.get("offered_qos_profiles"), "channel " + ch.topic)

    with Reader(d) as r:
        counts = {}
        times = []
        for c, t, _raw in r.messages():
            counts[c.topic] = counts.get(c.topic, 0) + 1
            times.append(t)
        total = sum(counts.values())
        check(r.message_count == total, "message_count %d, read %d" % (r.message_count, total))
        for c in r.connections:
            check(c.msgcount == counts.get(c.topic, 0), "%s: msgcount %d, read %d"
                  % (c.topic, c.msgcount, counts.get(c.topic, 0)))
            check(len(c.ext.offered_qos_profiles) == 1, "%s: qos %r" % (c.topic, c.ext.offered_qos_profiles))
        check(times and r.start_time == min(times), "start_time %s" % r.start_time)
        # rosbags' end_time is one past the last message.
        check(times and r.end_time in (max(times), max(times) + 1), "end_time %s" % r.end_time)
        check(times and r.duration in (max(times) - min(times), max(times) - min(times) + 1),
              "duration %s" % r.duration)

    for f in FAIL[:30]:
        print("FAIL", f)
    print("rosbag2 dir ok: %d messages, %d topics" % (total, len(counts)))
    sys.exit(1 if FAIL else 0)


main()
