"""Compares definition texts with rosbags' generate_msgdef per distro.

usage: check_defs.py DEFS.json   where DEFS = {"humble": {type: text}, "jazzy": {type: text}}
"""

import json
import sys

from common import require, typestore

require("rosbags")


def main():
    defs = json.load(open(sys.argv[1]))
    bad = 0
    n = 0
    for distro, types in defs.items():
        ts = typestore(distro)
        for t, text in types.items():
            want = ts.generate_msgdef(t, ros_version=2)[0]
            n += 1
            if want != text:
                bad += 1
                print("FAIL %s %s:\n%r\n%r" % (distro, t, want, text))
    print("checked %d definitions" % n)
    sys.exit(1 if bad else 0)


main()
