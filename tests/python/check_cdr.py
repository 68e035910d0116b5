"""CDR parity: every message the Rust side serialized (tests/msgs_cdr_parity.rs) is rebuilt here
from its field values with rosbags' dataclasses, serialized by rosbags, and compared byte for byte;
the Rust bytes are also decoded by rosbags and the definitions compared with generate_msgdef.

usage: check_cdr.py CASES.jsonl DISTRO_OF_DEFINITIONS
"""

import json
import sys

from common import require, typestore

require("rosbags", "numpy")
import numpy as np  # noqa: E402
from rosbags.typesys.base import Nodetype  # noqa: E402

DTYPES = {
    "bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8,
    "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32,
    "int64": np.int64, "uint64": np.uint64, "float32": np.float32, "float64": np.float64,
}


def build(ts, typename, value):
    cls = ts.types[typename]
    _, fields = ts.fielddefs[typename]
    kwargs = {}
    for fname, (ntype, detail) in fields:
        v = value[fname]
        kwargs[fname] = build_field(ts, ntype, detail, v)
    return cls(**kwargs)


def build_field(ts, ntype, detail, v):
    if ntype == Nodetype.BASE:
        base = detail[0]
        if base == "string":
            return v
        if base == "bool":
            return bool(v)
        if base in ("float32", "float64"):
            return float(v)
        return int(v)
    if ntype == Nodetype.NAME:
        return build(ts, detail, v)
    (etype, edetail), _n = detail
    if etype == Nodetype.BASE and edetail[0] != "string":
        return np.array(v, dtype=DTYPES[edetail[0]])
    return [build_field(ts, etype, edetail, e) for e in v]


def main():
    cases = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
    def_distro = sys.argv[2]
    custom = [(c["type"], c["definition"]) for c in cases if c["type"].startswith("dept3r_msgs/")]
    failures = []
    checked = 0
    for distro in ("humble", "jazzy"):
        ts = typestore(distro, custom)
        for c in cases:
            t = c["type"]
            rust = bytes.fromhex(c["cdr"])
            msg = build(ts, t, c["value"])
            ref = bytes(ts.serialize_cdr(msg, t))
            if ref != rust:
                n = next((i for i in range(min(len(ref), len(rust))) if ref[i] != rust[i]), None)
                failures.append("%s %s (%s): rosbags %d bytes, Rust %d bytes, first difference at %s"
                                % (distro, t, c["name"], len(ref), len(rust), n))
                continue
            back = ts.deserialize_cdr(rust, t)
            if bytes(ts.serialize_cdr(back, t)) != rust:
                failures.append("%s %s (%s): decode/re-encode differs" % (distro, t, c["name"]))
            if distro == def_distro and not t.startswith("dept3r_msgs/"):
                want = ts.generate_msgdef(t, ros_version=2)[0]
                if want != c["definition"]:
                    failures.append("%s %s: definition differs from generate_msgdef:\n%r\n%r"
                                    % (distro, t, want, c["definition"]))
            checked += 1
    for f in failures:
        print("FAIL", f)
    print("checked %d messages" % checked)
    sys.exit(1 if failures else 0)


main()
