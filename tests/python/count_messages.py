"""Counts the messages of a bag with both reference readers: the mcap package (from the
summary and by iterating) and rosbags (AnyReader, which needs a valid index and summary).
Prints one JSON object {"mcap": {topic: n}, "mcap_summary": total, "rosbags": {topic: n}}.

usage: count_messages.py BAG.mcap
"""

import json
import sys
from pathlib import Path

from common import require

require("mcap", "rosbags")
from mcap.reader import make_reader  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402


def main():
    path = Path(sys.argv[1])
    counts = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for _, channel, _ in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    ros = {}
    with AnyReader([path]) as r:
        for conn, _, _ in r.messages():
            ros[conn.topic] = ros.get(conn.topic, 0) + 1
    print(
        json.dumps(
            {
                "mcap": counts,
                "mcap_summary": summary.statistics.message_count,
                "rosbags": ros,
            }
        )
    )


if __name__ == "__main__":
    main()
