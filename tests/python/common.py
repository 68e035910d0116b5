"""Helpers shared by the interop scripts: a clear failure when the reference packages are
missing, and typestores with the dept3r_msgs types registered."""

import sys

DELIM = "=" * 80 + "\n"


def require(*modules):
    """Import the reference packages or exit with the install hint (CI installs them)."""
    missing = []
    for m in modules:
        try:
            __import__(m)
        except ImportError:
            missing.append(m)
    if missing:
        print(
            "missing Python packages %s: run `pip install -r tests/requirements.txt`" % missing,
            file=sys.stderr,
        )
        sys.exit(3)


def typestore(distro, definitions=()):
    """rosbags typestore of `distro` plus every type of the given full ros2msg definitions that
    the store does not know (the dept3r_msgs types)."""
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    store = {"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY}[distro]
    ts = get_typestore(store)
    for name, text in definitions:
        parts = text.split(DELIM)
        add = {}
        first = True
        for part in parts:
            if first:
                tname, body = name, part
                first = False
            else:
                head, body = part.split("\n", 1)
                assert head.startswith("MSG: "), head
                pkg, short = head[5:].split("/")
                tname = "%s/msg/%s" % (pkg, short)
            if tname not in ts.fielddefs:
                add.update(get_types_from_msg(body, tname))
        if add:
            ts.register(add)
    return ts
