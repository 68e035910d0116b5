"""OpenCV references of tests/camera_input.rs.

`encodings OUT`: one image in each raw encoding dept3r reads, and its RGB8 conversion by
cv2.cvtColor with the code cv_bridge uses for that encoding (16-bit values scaled to 8 bits as
cv_bridge's convertTo(CV_8U, 255/65535) does).

`rectify OUT`: an image and a CameraInfo per distortion model (plumb_bob, rational_polynomial,
equidistant, and plumb_bob with R, binning and an ROI), with the undistorted image of
cv2.undistort / cv2.fisheye.undistortImage / initUndistortRectifyMap + remap, the mask of
pixels whose source lies inside the raw image, and the rectified K.

Each writes OUT/manifest.json and the binary files it names; the Rust test decodes the same
inputs with dept3r and compares.
"""

import json
import os
import sys

from common import require

require("numpy", "cv2")

import cv2  # noqa: E402
import numpy as np  # noqa: E402


def textured(rng, h, w, channels):
    """Smooth structure plus fine noise, so a shifted or mis-scaled sample shows."""
    coarse = rng.integers(0, 256, size=(h // 8 + 2, w // 8 + 2, channels)).astype(np.float32)
    big = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC).reshape(h, w, channels)
    noise = rng.normal(0, 12, size=(h, w, channels))
    return np.clip(big + noise, 0, 255).astype(np.uint8)


def rows(plane, step):
    """The rows of a 2-D uint8 plane, each padded to `step` bytes."""
    h, row = plane.shape
    out = np.full((h, step), 0xA5, dtype=np.uint8)
    out[:, :row] = plane
    return out.tobytes()


class Writer:
    def __init__(self, out):
        self.out = out
        self.cases = []

    def blob(self, name, data):
        with open(os.path.join(self.out, name), "wb") as f:
            f.write(bytes(data))
        return name

    def finish(self):
        with open(os.path.join(self.out, "manifest.json"), "w") as f:
            json.dump(self.cases, f, indent=1)


def encodings(out):
    rng = np.random.default_rng(19)
    wr = Writer(out)
    w, h = 64, 48

    def add(encoding, step, data, reference, is_bigendian=0, width=w, height=h, label=None):
        name = label or encoding
        assert reference.shape == (height, width, 3) and reference.dtype == np.uint8
        wr.cases.append(
            dict(
                name=name,
                encoding=encoding,
                width=width,
                height=height,
                step=step,
                is_bigendian=is_bigendian,
                data=wr.blob(name + ".raw", data),
                reference=wr.blob(name + ".rgb", reference.tobytes()),
            )
        )

    rgb = textured(rng, h, w, 3)
    add("rgb8", 3 * w + 5, rows(rgb.reshape(h, -1), 3 * w + 5), rgb.copy())
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    add("bgr8", 3 * w, rows(bgr.reshape(h, -1), 3 * w), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    alpha = rng.integers(0, 256, size=(h, w, 1), dtype=np.uint8)
    rgba = np.concatenate([rgb, alpha], axis=2)
    add("rgba8", 4 * w + 4, rows(rgba.reshape(h, -1), 4 * w + 4), cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB))
    bgra = np.concatenate([bgr, alpha], axis=2)
    add("bgra8", 4 * w, rows(bgra.reshape(h, -1), 4 * w), cv2.cvtColor(bgra, cv2.COLOR_BGRA2RGB))
    grey = textured(rng, h, w, 1).reshape(h, w)
    add("mono8", w + 3, rows(grey, w + 3), cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB))

    # 16 bit: every value class (0, ties-adjacent 128/129, the maximum) and random ones.
    to8 = 255.0 / 65535.0
    mono16 = rng.integers(0, 65536, size=(h, w), dtype=np.uint16)
    mono16.flat[:4] = [0, 128, 129, 65535]
    ref = cv2.convertScaleAbs(cv2.cvtColor(mono16, cv2.COLOR_GRAY2RGB), alpha=to8)
    for big, label in [(0, "mono16"), (1, "mono16_bigendian")]:
        dt = ">u2" if big else "<u2"
        data = rows(mono16.astype(dt).view(np.uint8).reshape(h, -1), 2 * w + 6)
        add("mono16", 2 * w + 6, data, ref, is_bigendian=big, label=label)
    c16 = rng.integers(0, 65536, size=(h, w, 3), dtype=np.uint16)
    for big, label in [(0, "rgb16"), (1, "rgb16_bigendian")]:
        dt = ">u2" if big else "<u2"
        data = rows(c16.astype(dt).view(np.uint8).reshape(h, -1), 6 * w + 2)
        add("rgb16", 6 * w + 2, data, cv2.convertScaleAbs(c16, alpha=to8), is_bigendian=big, label=label)
    data = rows(c16.astype("<u2").view(np.uint8).reshape(h, -1), 6 * w)
    ref = cv2.convertScaleAbs(cv2.cvtColor(c16, cv2.COLOR_BGR2RGB), alpha=to8)
    add("bgr16", 6 * w, data, ref)

    # 4:2:2 packed: random bytes, Y below 16 and chroma at the extremes included.
    packed = rng.integers(0, 256, size=(h, w, 2), dtype=np.uint8)
    for enc, code in [
        ("yuv422", cv2.COLOR_YUV2RGB_UYVY),
        ("uyvy", cv2.COLOR_YUV2RGB_UYVY),
        ("yuv422_yuy2", cv2.COLOR_YUV2RGB_YUY2),
        ("yuyv", cv2.COLOR_YUV2RGB_YUY2),
    ]:
        add(enc, 2 * w + 8, rows(packed.reshape(h, -1), 2 * w + 8), cv2.cvtColor(packed, code))

    # nv21: a Y plane and a half-resolution V U plane, rows of the same step.
    y = rng.integers(0, 256, size=(h, w), dtype=np.uint8)
    vu = rng.integers(0, 256, size=(h // 2, w), dtype=np.uint8)
    nv21 = np.vstack([y, vu])
    add("nv21", w + 4, rows(nv21, w + 4), cv2.cvtColor(nv21, cv2.COLOR_YUV2RGB_NV21))

    # nv24: a Y plane and a full-resolution U V plane whose rows are twice the step. OpenCV has
    # no NV24 code: the reference is its NV12 conversion of the image twice the size with each
    # Y sample repeated 2x2, whose chroma plane is exactly our full-resolution U V plane.
    uv = rng.integers(0, 256, size=(h, w, 2), dtype=np.uint8)
    step = w + 3
    data = rows(y, step) + rows(uv.reshape(h, 2 * w), 2 * step)
    y2 = np.repeat(np.repeat(y, 2, axis=0), 2, axis=1)
    nv12 = np.vstack([y2, uv.reshape(h, 2 * w)])
    ref = cv2.cvtColor(nv12, cv2.COLOR_YUV2RGB_NV12)[::2, ::2].copy()
    add("nv24", step, data, ref)

    # Bayer, with cv_bridge's codes (OpenCV names a pattern by its second row).
    mosaic = textured(rng, h, w, 1).reshape(h, w)
    for enc, code in [
        ("bayer_rggb8", cv2.COLOR_BayerBG2RGB),
        ("bayer_bggr8", cv2.COLOR_BayerRG2RGB),
        ("bayer_gbrg8", cv2.COLOR_BayerGR2RGB),
        ("bayer_grbg8", cv2.COLOR_BayerGB2RGB),
    ]:
        add(enc, w + 2, rows(mosaic, w + 2), cv2.cvtColor(mosaic, code))
    wr.finish()


def rectify(out):
    rng = np.random.default_rng(91)
    wr = Writer(out)

    def add(name, info, image, reference, valid, k):
        h, w = image.shape[:2]
        assert reference.shape == image.shape and valid.shape == (h, w)
        info = dict(info)
        info.update(
            name=name,
            image_width=w,
            image_height=h,
            image=wr.blob(name + ".rgb", image.tobytes()),
            reference=wr.blob(name + ".ref", reference.tobytes()),
            valid=wr.blob(name + ".mask", valid.astype(np.uint8).tobytes()),
            k=[float(v) for v in np.asarray(k, dtype=np.float64).ravel()],
        )
        wr.cases.append(info)

    def camera_info(model, d, k, p3, width, height, r=None, tx=0.0, binning=(0, 0), roi=(0, 0, 0, 0)):
        p = np.zeros((3, 4))
        p[:, :3] = p3
        p[0, 3] = tx
        return dict(
            distortion_model=model,
            d=[float(v) for v in d],
            k_in=[float(v) for v in np.asarray(k).ravel()],
            r=[float(v) for v in (np.eye(3) if r is None else r).ravel()],
            p=[float(v) for v in p.ravel()],
            width=width,
            height=height,
            binning_x=binning[0],
            binning_y=binning[1],
            roi=list(roi),
        )

    def inside(mx, my, w, h):
        return (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)

    w, h = 160, 120
    size = (w, h)

    # plumb_bob, barrel, rectified camera a little narrower than K.
    k = np.array([[130.0, 0, 79.3], [0, 128.0, 60.8], [0, 0, 1]])
    d = np.array([-0.28, 0.09, 0.0012, -0.0007, -0.012])
    newk = np.array([[112.0, 0, 81.0], [0, 111.0, 59.0], [0, 0, 1]])
    img = textured(rng, h, w, 3)
    ref = cv2.undistort(img, k, d, None, newk)
    mx, my = cv2.initUndistortRectifyMap(k, d, None, newk, size, cv2.CV_32FC1)
    add("plumb_bob", camera_info("plumb_bob", d, k, newk, w, h), img, ref, inside(mx, my, w, h), newk)

    # rational_polynomial, 8 coefficients (k1 k2 p1 p2 k3 k4 k5 k6).
    k = np.array([[120.0, 0, 80.5], [0, 121.0, 59.5], [0, 0, 1]])
    d = np.array([1.9, 0.6, 0.0009, -0.0011, 0.02, 2.25, 1.1, 0.09])
    newk = np.array([[100.0, 0, 80.0], [0, 100.0, 60.0], [0, 0, 1]])
    img = textured(rng, h, w, 3)
    ref = cv2.undistort(img, k, d, None, newk)
    mx, my = cv2.initUndistortRectifyMap(k, d, None, newk, size, cv2.CV_32FC1)
    add("rational_polynomial", camera_info("rational_polynomial", d, k, newk, w, h), img, ref, inside(mx, my, w, h), newk)

    # equidistant (fisheye).
    k = np.array([[70.0, 0, 79.5], [0, 70.0, 59.5], [0, 0, 1]])
    d = np.array([0.06, -0.025, 0.011, -0.003])
    newk = np.array([[55.0, 0, 80.0], [0, 55.0, 60.0], [0, 0, 1]])
    img = textured(rng, h, w, 3)
    ref = cv2.fisheye.undistortImage(img, k, d, Knew=newk)
    mx, my = cv2.fisheye.initUndistortRectifyMap(k, d, np.eye(3), newk, size, cv2.CV_32FC1)
    add("equidistant", camera_info("equidistant", d, k, newk, w, h), img, ref, inside(mx, my, w, h), newk)

    # plumb_bob with a rectifying rotation, a baseline, 2x2 binning and an ROI, as
    # image_geometry rectifies it: the maps of the binned full image, cut to the ROI and
    # shifted by its (binned) offset.
    full = (320, 240)
    k = np.array([[260.0, 0, 161.0], [0, 258.0, 119.0], [0, 0, 1]])
    d = np.array([-0.25, 0.07, 0.0005, 0.0009, -0.008])
    angle = np.deg2rad(2.0)
    r = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    p3 = np.array([[240.0, 0, 158.0], [0, 240.0, 121.0], [0, 0, 1]])
    tx = -240.0 * 0.06
    roi = (40, 20, 240, 200)
    bx = by = 2
    kb, pb = k.copy(), p3.copy()
    for m in (kb, pb):
        m[0, :] /= bx
        m[1, :] /= by
        m[2, :] = [0, 0, 1]
    binned = (full[0] // bx, full[1] // by)
    ox, oy = roi[0] // bx, roi[1] // by
    rw, rh = roi[2] // bx, roi[3] // by
    img = textured(rng, rh, rw, 3)
    m1, m2 = cv2.initUndistortRectifyMap(kb, d, r, pb, binned, cv2.CV_16SC2)
    m1 = (m1[oy:oy + rh, ox:ox + rw].astype(np.int32) - np.array([ox, oy], dtype=np.int32)).astype(np.int16)
    m2 = m2[oy:oy + rh, ox:ox + rw].copy()
    ref = cv2.remap(img, m1, m2, cv2.INTER_LINEAR)
    mx, my = cv2.initUndistortRectifyMap(kb, d, r, pb, binned, cv2.CV_32FC1)
    valid = inside(mx[oy:oy + rh, ox:ox + rw] - ox, my[oy:oy + rh, ox:ox + rw] - oy, rw, rh)
    newk = pb.copy()
    newk[0, 2] -= ox
    newk[1, 2] -= oy
    info = camera_info("plumb_bob", d, k, p3, full[0], full[1], r=r, tx=tx, binning=(bx, by), roi=roi)
    add("plumb_bob_binned_roi", info, img, ref, valid, newk)
    wr.finish()


if __name__ == "__main__":
    what, out = sys.argv[1], sys.argv[2]
    {"encodings": encodings, "rectify": rectify}[what](out)
