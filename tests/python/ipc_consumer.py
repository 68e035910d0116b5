#!/usr/bin/env python3
"""Python consumer of dept3r's zero-copy outputs (iceoryx2, PyPI `iceoryx2==0.10.0`).

Reads a service such as ``dept3r/<node>/points`` and views each sample's floats as a numpy array
of shape (height, width, floats_per_point) -- no copy, straight from shared memory.

    python3 tests/python/ipc_consumer.py --service dept3r/dept3r/points --count 5

Prints one JSON object per sample on stdout. Exit status 2: no sample before --timeout;
3: the iceoryx2 or numpy package is missing.

Two things every consumer must get right (see src/ipc/mod.rs):
* the QoS below must equal the Rust side's `ipc::qos` exactly: the first process to create a
  service fixes its QoS, and a later one asking for more fails to open it;
* iceoryx2 0.10.0's `sample.payload()` for a `Slice[c_float]` reports 4x the element count
  (it counts bytes; upstream issue #1533). The view is therefore built from
  `sample.header.number_of_elements` and `sample.payload_ptr` instead.
"""

import argparse
import ctypes
import json
import sys
import time

try:
    import iceoryx2 as iox2
    import numpy as np
except ImportError as e:  # pragma: no cover - reported to the Rust test harness
    print(f"missing package: {e}", file=sys.stderr)
    sys.exit(3)

# --- the shared definitions: keep equal to src/ipc (Rust) ---------------------------------

MAX_PUBLISHERS = 2
MAX_SUBSCRIBERS = 4
MAX_NODES = 16
HISTORY_SIZE = 1
SUBSCRIBER_MAX_BUFFER_SIZE = 2
SUBSCRIBER_MAX_BORROWED_SAMPLES = 2
SAFE_OVERFLOW = True
MAX_NOTIFIERS = 2
MAX_LISTENERS = 4
EVENT_SAMPLE, EVENT_CREATED, EVENT_DROPPED, EVENT_DEAD = 0, 1, 2, 3
LAYOUT_VERSION = 1


class OutputMeta(ctypes.Structure):
    """`ipc::OutputMeta`, 192 bytes."""

    _fields_ = [
        ("stamp_sec", ctypes.c_int32),
        ("stamp_nanosec", ctypes.c_uint32),
        ("sequence", ctypes.c_uint64),
        ("window_index", ctypes.c_uint64),
        ("publish_time_ns", ctypes.c_uint64),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("floats_per_point", ctypes.c_uint32),
        ("scale_convention", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("layout_version", ctypes.c_uint32),
        ("ref_stamp_sec", ctypes.c_int32),
        ("ref_stamp_nanosec", ctypes.c_uint32),
        ("fields", ctypes.c_uint8 * 64),
        ("frame_id", ctypes.c_uint8 * 64),
    ]


def _header(type_name):
    # Same layout for every output; only the iceoryx2 type name differs.
    return type(
        type_name,
        (OutputMeta,),
        {"type_name": staticmethod(lambda: type_name)},
    )


HEADERS = {
    "points": _header("Dept3rPointsHeader"),
    "motion": _header("Dept3rMotionHeader"),
    "depth": _header("Dept3rDepthHeader"),
    "tracks": _header("Dept3rTracksHeader"),
}

assert ctypes.sizeof(OutputMeta) == 192 and ctypes.alignment(OutputMeta) == 8


def text(arr):
    return bytes(arr).split(b"\0", 1)[0].decode("utf-8", "replace")


def fnv1a(data: bytes) -> int:
    """`ipc::payload_digest`: FNV-1a 64 over the little-endian bytes."""
    h = 0xCBF29CE484222325
    for b in data:
        h ^= b
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def open_output(node, service):
    output = service.rstrip("/").rsplit("/", 1)[-1]
    header = HEADERS.get(output)
    if header is None:
        raise SystemExit(f"service {service!r} must end in one of {sorted(HEADERS)}")
    name = iox2.ServiceName.new(service)
    svc = (
        node.service_builder(name)
        .publish_subscribe(iox2.Slice[ctypes.c_float])
        .user_header(header)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .history_size(HISTORY_SIZE)
        .subscriber_max_buffer_size(SUBSCRIBER_MAX_BUFFER_SIZE)
        .subscriber_max_borrowed_samples(SUBSCRIBER_MAX_BORROWED_SAMPLES)
        .enable_safe_overflow(SAFE_OVERFLOW)
        .open_or_create()
    )
    event = (
        node.service_builder(name)
        .event()
        .max_notifiers(MAX_NOTIFIERS)
        .max_listeners(MAX_LISTENERS)
        .max_nodes(MAX_NODES)
        .event_id_max_value(EVENT_DEAD)
        .notifier_created_event(iox2.EventId.new(EVENT_CREATED))
        .notifier_dropped_event(iox2.EventId.new(EVENT_DROPPED))
        .notifier_dead_event(iox2.EventId.new(EVENT_DEAD))
        .open_or_create()
    )
    return svc, event


def view(sample):
    """The sample's floats as a (height, width, floats_per_point) array, zero-copy.

    Works around the slice-length bug: element count from the header, address from payload_ptr.
    """
    meta = sample.user_header().contents
    n = sample.header.number_of_elements
    want = meta.width * meta.height * meta.floats_per_point
    if n != want:
        raise ValueError(
            f"header says {meta.width}x{meta.height}x{meta.floats_per_point} = {want} floats, "
            f"payload holds {n}"
        )
    flat = np.frombuffer(
        (ctypes.c_float * n).from_address(sample.payload_ptr), dtype=np.float32
    )
    return meta, flat.reshape(meta.height, meta.width, meta.floats_per_point)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--service", required=True)
    ap.add_argument("--count", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=10.0, help="seconds without a sample")
    ap.add_argument("--deadline-ms", type=int, default=500)
    args = ap.parse_args()

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    svc, event = open_output(node, args.service)
    sub = svc.subscriber_builder().create()
    listener = event.listener_builder().create()
    ws = iox2.WaitSetBuilder.new().create(iox2.ServiceType.Ipc)
    guard = ws.attach_deadline(listener, iox2.Duration.from_millis(args.deadline_ms))
    print(f"ready {args.service}", file=sys.stderr, flush=True)

    got, last = 0, time.monotonic()
    while got < args.count:
        sample = sub.receive()
        if sample is None:
            if time.monotonic() - last > args.timeout:
                print(f"timed out after {got} samples", file=sys.stderr)
                sys.exit(2)
            ids, _ = ws.wait_and_process_with_timeout(iox2.Duration.from_millis(args.deadline_ms))
            for i in ids:
                if i.has_event_from(guard):
                    listener.try_wait()  # consume, else the WaitSet wakes again at once
            continue
        meta, arr = view(sample)
        now = time.time_ns()
        rec = {
            "sequence": meta.sequence,
            "window_index": meta.window_index,
            "stamp": [meta.stamp_sec, meta.stamp_nanosec],
            "shape": list(arr.shape),
            "fields": text(meta.fields),
            "frame_id": text(meta.frame_id),
            "layout_version": meta.layout_version,
            "scale_convention": meta.scale_convention,
            "nan": int(np.isnan(arr).sum()),
            "digest": format(fnv1a(arr.tobytes()), "016x"),
            "first_valid": [float(v) for v in arr.reshape(-1, arr.shape[-1])[~np.isnan(arr.reshape(-1, arr.shape[-1])).any(axis=1)][0]]
            if arr.size and not np.isnan(arr).all()
            else [],
            "transport_us": (now - meta.publish_time_ns) / 1e3,
        }
        del arr
        sample.delete()  # hand the shared memory back now, not at garbage collection
        print(json.dumps(rec), flush=True)
        got += 1
        last = time.monotonic()
    del guard


if __name__ == "__main__":
    main()
