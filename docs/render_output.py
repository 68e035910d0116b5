"""Render one run of a `dept3r replay` output bag as a PNG: the input frame, the ground-truth
depth (when the input bag has `/ground_truth/depth`, as `dept3r synth --bag` writes it), the
predicted depth, the predicted point cloud seen from a camera moved to the side, and the point
tracks drawn over the input frame.

usage: python3 docs/render_output.py OUT.mcap PICTURE.png [--input IN.mcap] [--namespace /dept3r]
           [--run N] [--yaw DEG] [--trail RUNS] [--zoom K]

Reads `<namespace>/points` (x y z rgb confidence, organized, query camera frame),
`<namespace>/depth` (32FC1), `<namespace>/window_state` (the model-input intrinsics) and
`<namespace>/tracks` (dept3r_msgs/TrackArray).
Each depth panel is coloured over its own 2nd-98th percentile range, because the model's scale
is only known up to a factor. NaN pixels (under the confidence threshold) are black.

The tracks panel draws trails over time rather than one run's 3D displacement: a track id lasts
across runs for as long as the point is followed, and its anchor pixel in each run's oldest
frame is where the point was at that frame, so the trail through the earlier runs' anchors
(at most `--trail` runs back), then this run's anchor, then its position at the query time
projected into the query camera shows each followed point's path through the frames the
window slid over, ending on the frame shown. One run's own displacement spans a single
window and, for a model whose motion head predicts little motion, is too short to see.
Static points trace the camera's motion, points on moving objects their own. Trails are
coloured by track id; a dot marks the query-time position. The trails are in input-image
pixels, so this panel needs the input at the model's resolution (as `dept3r synth` writes it).

Needs numpy, mcap and mcap-ros2-support, and opencv-python-headless for drawing the trails
(all in tests/requirements.txt); the PNG is written with the standard library.
"""

import argparse
import struct
import sys
import zlib

import numpy as np
from mcap_ros2.reader import read_ros2_messages

# A dark-blue -> cyan -> yellow -> red ramp: near is blue, far is red.
RAMP = np.array(
    [[0.10, 0.10, 0.45], [0.10, 0.45, 0.85], [0.20, 0.80, 0.80], [0.55, 0.90, 0.35],
     [0.98, 0.85, 0.20], [0.95, 0.45, 0.10], [0.70, 0.08, 0.08]]
)


def colour(values):
    """Maps values (any shape, NaN allowed) to RGB uint8 over their 2nd-98th percentiles."""
    ok = np.isfinite(values)
    out = np.zeros(values.shape + (3,), np.uint8)
    if not ok.any():
        return out
    lo, hi = np.percentile(values[ok], [2, 98])
    t = np.clip((values - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    x = np.where(ok, t, 0.0) * (len(RAMP) - 1)
    i = np.minimum(x.astype(int), len(RAMP) - 2)
    f = (x - i)[..., None]
    rgb = RAMP[i] * (1.0 - f) + RAMP[i + 1] * f
    out[ok] = (rgb[ok] * 255.0 + 0.5).astype(np.uint8)
    return out


def side_view(points, rgb, k, yaw_deg):
    """Splat the cloud (H, W, 3, query camera frame) into a camera turned by yaw_deg about the
    vertical axis through the cloud's median point, with the query camera's intrinsics."""
    h, w, _ = points.shape
    ok = np.isfinite(points).all(axis=2)
    p, c = points[ok], rgb[ok]
    img = np.full((h, w, 3), 24, np.uint8)
    if len(p) == 0:
        return img
    pivot = np.median(p, axis=0)
    a = np.radians(yaw_deg)
    rot = np.array([[np.cos(a), 0.0, -np.sin(a)], [0.0, 1.0, 0.0], [np.sin(a), 0.0, np.cos(a)]])
    # Turn about the pivot, then step back so that the whole cloud stays in view.
    q = (p - pivot) @ rot.T + pivot
    q[:, 2] += 0.35 * pivot[2]
    front = q[:, 2] > 1e-6
    q, c = q[front], c[front]
    u = np.round(k[0, 0] * q[:, 0] / q[:, 2] + k[0, 2]).astype(int)
    v = np.round(k[1, 1] * q[:, 1] / q[:, 2] + k[1, 2]).astype(int)
    zbuf = np.full((h, w), np.inf)
    order = np.argsort(-q[:, 2])  # far first, so near points overwrite them
    for du in (0, 1):
        for dv in (0, 1):
            uu, vv = u[order] + du, v[order] + dv
            inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            for x, y, z, col in zip(uu[inside], vv[inside], q[order][inside, 2], c[order][inside]):
                if z < zbuf[y, x]:
                    zbuf[y, x] = z
                    img[y, x] = col
    return img


def track_colour(track_id):
    """A bright, stable colour per track id (golden-ratio hues)."""
    h = (track_id * 0.6180339887) % 1.0
    rgb = np.clip(np.abs(((h * 6.0 + np.array([0.0, 4.0, 2.0])) % 6.0) - 3.0) - 1.0, 0.0, 1.0)
    return tuple(int(40 + 215 * c) for c in rgb)


def tracks_view(frame, arrays, run, k, trail_runs):
    """Trails of the tracks of arrays[run] drawn over `frame` (the query frame, H x W x 3):
    for each track id, its anchor pixels in the earlier runs (at most trail_runs back), its
    anchor in this run, and its query-time position projected with the query intrinsics k."""
    import cv2  # only this panel needs it

    img = (frame.astype(np.float32) * 0.55).astype(np.uint8)
    scale = 4  # sub-pixel positions for cv2's integer coordinates (shift bits: 2)
    earlier = {}
    for r in range(max(0, run - trail_runs), run):
        for t in arrays[r].tracks:
            earlier.setdefault(t.id, []).append((t.u, t.v))
    drawn = 0
    for t in arrays[run].tracks:
        p = t.positions[-1]
        if not p.z > 1e-6:
            continue
        query = (k[0, 0] * p.x / p.z + k[0, 2], k[1, 1] * p.y / p.z + k[1, 2])
        path = earlier.get(t.id, []) + [(t.u, t.v), query]
        pts = np.round(np.array(path) * scale).astype(np.int32).reshape(-1, 1, 2)
        col = track_colour(t.id)
        cv2.polylines(img, [pts], False, col, 1, cv2.LINE_AA, 2)
        cv2.circle(img, tuple(int(c) for c in pts[-1, 0]), 2 * scale, col, -1, cv2.LINE_AA, 2)
        drawn += 1
    return img, drawn


def write_png(path, img):
    """An 8-bit RGB PNG with zlib (no image library needed)."""
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(tag, data):
        body = tag + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n")
        f.write(chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)))
        f.write(chunk(b"IDAT", zlib.compress(raw, 9)))
        f.write(chunk(b"IEND", b""))


def stamp_ns(header):
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("output_bag")
    ap.add_argument("picture")
    ap.add_argument("--input", help="input bag with /ground_truth/depth (optional)")
    ap.add_argument("--namespace", default="/dept3r")
    ap.add_argument("--run", type=int, default=-1, help="which model run (default: the last)")
    ap.add_argument("--yaw", type=float, default=30.0, help="side view's turn in degrees")
    ap.add_argument("--zoom", type=int, default=2, help="nearest-neighbour upscaling")
    ap.add_argument("--trail", type=int, default=12,
                    help="runs back that the track trails reach (0: this run only)")
    a = ap.parse_args()

    ns = a.namespace.rstrip("/")
    msgs = {}
    for m in read_ros2_messages(a.output_bag):
        msgs.setdefault(m.channel.topic, []).append(m.ros_msg)
    for t in ("/points", "/depth", "/window_state", "/tracks"):
        if not msgs.get(ns + t):
            sys.exit("%s has no %s%s messages" % (a.output_bag, ns, t))
    cloud = msgs[ns + "/points"][a.run]
    depth = msgs[ns + "/depth"][a.run]
    state = msgs[ns + "/window_state"][a.run]
    runs = len(msgs[ns + "/points"])
    run = a.run % runs
    tracks = msgs[ns + "/tracks"]
    if len(tracks) != runs or stamp_ns(tracks[run].header) != stamp_ns(cloud.header):
        sys.exit("%s: the tracks do not match the clouds run for run (%d against %d)"
                 % (a.output_bag, len(tracks), runs))
    h, w = cloud.height, cloud.width

    rec = np.frombuffer(bytes(cloud.data), dtype="<f4").reshape(h, w, 5)
    packed = rec[:, :, 3].copy().view("<u4")
    rgb = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=2).astype(np.uint8)
    points = rec[:, :, :3]
    pred_depth = np.frombuffer(bytes(depth.data), dtype="<f4").reshape(h, w)
    q = state.query_index
    k = np.array(state.intrinsics[9 * q: 9 * q + 9]).reshape(3, 3)

    panels = [rgb]
    if a.input:
        want = stamp_ns(cloud.header)
        gt = [m.ros_msg for m in read_ros2_messages(a.input, topics=["/ground_truth/depth"])
              if stamp_ns(m.ros_msg.header) == want]
        if not gt:
            sys.exit("%s has no /ground_truth/depth at the run's stamp" % a.input)
        g = gt[0]
        gd = np.frombuffer(bytes(g.data), dtype="<f4").reshape(g.height, g.width)
        if gd.shape != (h, w):
            sys.exit("ground-truth depth is %dx%d, the output %dx%d: the input was resized"
                     % (g.width, g.height, w, h))
        panels.append(colour(gd))
    panels.append(colour(pred_depth))
    panels.append(side_view(points, rgb, k, a.yaw))
    trails, drawn = tracks_view(rgb, tracks, run, k, max(a.trail, 0))
    panels.append(trails)

    gap = np.full((h, 4, 3), 255, np.uint8)
    row = np.concatenate(sum(([p, gap] for p in panels), [])[:-1], axis=1)
    row = row.repeat(a.zoom, axis=0).repeat(a.zoom, axis=1)
    write_png(a.picture, row)
    kept = np.isfinite(points).all(axis=2)
    conf = rec[:, :, 4][kept]
    spread = ", confidence %.3f to %.3f" % (conf.min(), conf.max()) if conf.size else ""
    print("%s: run %d of %d, %dx%d, %d of %d points above the confidence threshold%s, %d tracks"
          % (a.picture, run, runs, w, h, int(kept.sum()), h * w, spread, drawn))


if __name__ == "__main__":
    main()
