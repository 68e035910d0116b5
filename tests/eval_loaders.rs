//! Each dataset loader on small files in its format, written here (a hand-made `.npy` writer
//! so the tests exercise numpy's real headers: `<f4`, `<f8`, `|b1`, `|u1`, compressed zips).

use dept3r::eval::spec::SequenceRef;
use dept3r::eval::{evaluate_sequence, LoadOptions, OraclePredictor};
use std::io::Write;
use std::path::Path;

enum Arr<'a> {
    F4(&'a [f32]),
    F8(&'a [f64]),
    B1(&'a [bool]),
    U1(&'a [u8]),
}

/// One `.npy` file (format version 1.0) as numpy writes it.
fn npy(arr: &Arr, shape: &[usize]) -> Vec<u8> {
    let (descr, data): (&str, Vec<u8>) = match arr {
        Arr::F4(v) => ("<f4", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        Arr::F8(v) => ("<f8", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        Arr::B1(v) => ("|b1", v.iter().map(|b| *b as u8).collect()),
        Arr::U1(v) => ("|u1", v.to_vec()),
    };
    let shape_s = match shape.len() {
        1 => format!("({},)", shape[0]),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|s| s.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_s}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((header.len() as u16).to_le_bytes());
    out.extend(header.as_bytes());
    out.extend(data);
    out
}

fn npz(path: &Path, arrays: &[(&str, Arr, Vec<usize>)]) {
    let mut z = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    for (name, arr, shape) in arrays {
        z.start_file(format!("{name}.npy"), opts).unwrap();
        z.write_all(&npy(arr, shape)).unwrap();
    }
    z.finish().unwrap();
}

fn opts(width: usize) -> LoadOptions {
    LoadOptions {
        frames: 8,
        stride: 1,
        width,
        ..Default::default()
    }
}

fn err_text<T>(r: anyhow::Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => format!("{e:#}"),
    }
}

// ------------------------------------------------------------------------------ TAPVid-3D

fn tapvid_arrays() -> (Vec<f32>, Vec<bool>) {
    // T = 3, N = 4: track 3 is hidden in frame 0 and must be dropped.
    let mut xyz = Vec::new();
    for t in 0..3 {
        for i in 0..4 {
            xyz.extend([0.1 * i as f32 - 0.1, 0.05 * t as f32, 2.0 + 0.1 * t as f32]);
        }
    }
    let vis = vec![
        true, true, true, false, //
        true, false, true, true, //
        true, true, false, true,
    ];
    (xyz, vis)
}

#[test]
fn tapvid3d_reads_tracks_video_and_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    let (xyz, vis) = tapvid_arrays();
    let video = vec![128u8; 3 * 28 * 28 * 3];
    let path = dir.path().join("seq.npz");
    npz(
        &path,
        &[
            ("tracks_XYZ", Arr::F4(&xyz), vec![3, 4, 3]),
            ("visibility", Arr::B1(&vis), vec![3, 4]),
            ("fx_fy_cx_cy", Arr::F8(&[20.0, 20.0, 14.0, 14.0]), vec![4]),
            ("queries_xyt", Arr::F4(&[0.0; 12]), vec![4, 3]),
            ("video", Arr::U1(&video), vec![3, 28, 28, 3]),
        ],
    );
    let seq = SequenceRef::TapVid3d(path).load(&opts(28)).unwrap();
    assert_eq!((seq.frames, seq.width, seq.height), (3, 28, 28));
    let t = seq.tracks.as_ref().unwrap();
    assert_eq!(t.count, 3);
    // Track 0 at frame 0: (-0.1, 0, 2) -> u = 20 * -0.05 + 14 = 13, v = 14.
    assert!((t.pixels[0][0] - 13.0).abs() < 1e-5 && (t.pixels[0][1] - 14.0).abs() < 1e-5);
    assert_eq!(t.positions[2 * 3 + 1], [0.0, 0.1, 2.2]);
    assert!(!t.visible[3 + 1]);
    assert!(seq.points.is_none());
    assert!((seq.images[0] - 128.0 / 255.0).abs() < 1e-6);
    // The whole protocol runs on it; the oracle is exact.
    let r = evaluate_sequence(&OraclePredictor::new(&seq, 1.0, 0.0, 0), &seq).unwrap();
    assert!(r.tracking_model.unwrap().apd > 99.999);
    assert!(r.reconstruction_model.is_none());
}

#[test]
fn tapvid3d_bad_files_name_the_file_and_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let (xyz, vis) = tapvid_arrays();
    let p = dir.path().join("missing_vis.npz");
    npz(&p, &[("tracks_XYZ", Arr::F4(&xyz), vec![3, 4, 3])]);
    let e = err_text(SequenceRef::TapVid3d(p).load(&opts(28)));
    assert!(
        e.contains("missing_vis.npz") && e.contains("visibility"),
        "{e}"
    );

    let p = dir.path().join("pickled.npz");
    npz(
        &p,
        &[
            ("tracks_XYZ", Arr::F4(&xyz), vec![3, 4, 3]),
            ("visibility", Arr::B1(&vis), vec![3, 4]),
            ("fx_fy_cx_cy", Arr::F8(&[20.0, 20.0, 14.0, 14.0]), vec![4]),
            ("images_jpeg_bytes", Arr::U1(&[0; 3]), vec![3]),
        ],
    );
    let e = err_text(SequenceRef::TapVid3d(p).load(&opts(28)));
    assert!(
        e.contains("pickled.npz") && e.contains("images_jpeg_bytes"),
        "{e}"
    );

    let p = dir.path().join("shape.npz");
    npz(
        &p,
        &[
            ("tracks_XYZ", Arr::F4(&xyz), vec![3, 4, 3]),
            ("visibility", Arr::B1(&vis[..8]), vec![2, 4]),
        ],
    );
    let e = err_text(SequenceRef::TapVid3d(p).load(&opts(28)));
    assert!(
        e.contains("shape.npz") && e.contains("visibility has shape"),
        "{e}"
    );

    let p = dir.path().join("garbage.npz");
    std::fs::write(&p, b"not a zip").unwrap();
    let e = err_text(SequenceRef::TapVid3d(p).load(&opts(28)));
    assert!(e.contains("garbage.npz"), "{e}");

    let e = err_text(dept3r::eval::tapvid3d::list(&dir.path().join("nope")));
    assert!(e.contains("nope"), "{e}");
}

// ------------------------------------------------------------------------------------ TUM

fn write_tum(dir: &Path, bad_gt: bool) {
    std::fs::create_dir_all(dir.join("rgb")).unwrap();
    std::fs::create_dir_all(dir.join("depth")).unwrap();
    let (w, h) = (64u32, 48u32);
    let mut rgb_txt = String::from("# color images\n# file: 'x.bag'\n# timestamp filename\n");
    let mut depth_txt = String::from("# depth maps\n");
    let mut gt_txt = String::from("# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n");
    for k in 0..3 {
        let ts = 100.0 + k as f64 * 0.1;
        rgb_txt.push_str(&format!("{ts:.6} rgb/{ts:.6}.png\n"));
        depth_txt.push_str(&format!("{:.6} depth/{:.6}.png\n", ts + 0.005, ts + 0.005));
        gt_txt.push_str(&format!(
            "{:.4} {} 0 0 0 0 0 1\n",
            ts - 0.003,
            0.1 * k as f64
        ));
        image::RgbImage::from_pixel(w, h, image::Rgb([10, 200, 30]))
            .save(dir.join(format!("rgb/{ts:.6}.png")))
            .unwrap();
        // 2 m everywhere (10000 / 5000), one hole, one pixel beyond the 5 m cut.
        let mut d = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(
            w,
            h,
            image::Luma([10000]),
        );
        d.put_pixel(0, 0, image::Luma([0]));
        d.put_pixel(63, 47, image::Luma([30000]));
        d.save(dir.join(format!("depth/{:.6}.png", ts + 0.005)))
            .unwrap();
    }
    if bad_gt {
        gt_txt.push_str("100.5 1 2 3\n");
    }
    std::fs::write(dir.join("rgb.txt"), rgb_txt).unwrap();
    std::fs::write(dir.join("depth.txt"), depth_txt).unwrap();
    std::fs::write(dir.join("groundtruth.txt"), gt_txt).unwrap();
}

#[test]
fn tum_associates_frames_unprojects_depth_and_applies_poses() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("rgbd_dataset_test");
    write_tum(&dir, false);
    let seq = SequenceRef::Tum(dir.clone()).load(&opts(64)).unwrap();
    assert_eq!((seq.frames, seq.width, seq.height), (3, 64, 42));
    let k = seq.intrinsics.as_ref().unwrap()[0];
    assert!(
        (k[(0, 0)] - 525.0).abs() < 1e-9,
        "default intrinsics for an unnamed sequence"
    );
    assert!((k[(1, 1)] - 525.0 * 42.0 / 48.0).abs() < 1e-9);
    let p = seq.points.as_ref().unwrap();
    let hw = 64 * 42;
    assert!(!p.valid[0], "zero depth is invalid");
    assert!(!p.valid[hw - 1], "depth beyond 5 m is cut");
    assert_eq!(p.valid.iter().filter(|v| !**v).count(), 6);
    // Frame 2 sits 0.2 m to the right of frame 0 (world-from-camera translation, identity
    // rotation): its points are shifted by +0.2 in frame-0 coordinates.
    let i = 20 * 64 + 30;
    let (a, b) = (p.points[i], p.points[2 * hw + i]);
    assert!((a[2] - 2.0).abs() < 1e-6 && (b[2] - 2.0).abs() < 1e-6);
    assert!((b[0] - a[0] - 0.2).abs() < 1e-5, "{a:?} {b:?}");
    // Colour is resized, not garbled.
    assert!((seq.images[hw + 5] - 200.0 / 255.0).abs() < 1e-3);
    assert!(seq.tracks.is_none());
    let named = root.path().join("rgbd_dataset_freiburg1_xyz");
    assert_eq!(
        dept3r::eval::tum::intrinsics_for(&named),
        [517.3, 516.5, 318.6, 255.3]
    );
}

#[test]
fn tum_bad_files_name_the_file_and_line() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("seq");
    write_tum(&dir, true);
    let e = err_text(SequenceRef::Tum(dir.clone()).load(&opts(64)));
    assert!(
        e.contains("groundtruth.txt:6") && e.contains("expected 8 fields"),
        "{e}"
    );
    std::fs::remove_file(dir.join("depth.txt")).unwrap();
    let e = err_text(SequenceRef::Tum(dir.clone()).load(&opts(64)));
    assert!(e.contains("depth.txt"), "{e}");
    // A depth file that is not a 16-bit PNG.
    let dir2 = root.path().join("seq2");
    write_tum(&dir2, false);
    let first_depth = std::fs::read_to_string(dir2.join("depth.txt")).unwrap();
    let name = first_depth
        .lines()
        .nth(1)
        .unwrap()
        .split_whitespace()
        .nth(1)
        .unwrap()
        .to_string();
    image::RgbImage::new(64, 48).save(dir2.join(&name)).unwrap();
    let e = err_text(SequenceRef::Tum(dir2).load(&opts(64)));
    assert!(e.contains(&name) && e.contains("16-bit"), "{e}");
}

// --------------------------------------------------------------------------- PointOdyssey

fn write_po(dir: &Path) {
    std::fs::create_dir_all(dir.join("rgbs")).unwrap();
    std::fs::create_dir_all(dir.join("depths")).unwrap();
    let (w, h, t, n) = (56u32, 28u32, 2usize, 3usize);
    for k in 0..t {
        image::RgbImage::from_pixel(w, h, image::Rgb([90, 90, 90]))
            .save(dir.join(format!("rgbs/rgb_{k:05}.jpg")))
            .unwrap();
        // 65535 / 1000 per metre: 131 -> 2.0 m (approximately).
        let mut d =
            image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(w, h, image::Luma([131]));
        d.put_pixel(1, 1, image::Luma([u16::MAX]));
        d.save(dir.join(format!("depths/depth_{k:05}.png")))
            .unwrap();
    }
    let k = [50.0f32, 0.0, 27.5, 0.0, 50.0, 13.5, 0.0, 0.0, 1.0];
    let intr: Vec<f32> = (0..t).flat_map(|_| k).collect();
    // Frame 0: camera-from-world translates the world by (0, 0, 1); frame 1 identity.
    let e0 = [
        1.0f32, 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 1., 0., 0., 0., 1.,
    ];
    let e1 = [
        1.0f32, 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
    ];
    let extr: Vec<f32> = e0.iter().chain(&e1).copied().collect();
    let t3: Vec<f32> = vec![
        0.0, 0.0, 1.0, 0.5, 0.0, 1.0, 0.0, 0.2, 1.0, // frame 0
        0.1, 0.0, 1.0, 0.5, 0.1, 1.0, 0.0, 0.2, 1.0, // frame 1
    ];
    let t2: Vec<f32> = vec![
        27.5, 13.5, 40.0, 13.5, 27.5, 18.5, 30.0, 13.5, 40.0, 16.0, 27.5, 18.5,
    ];
    let vis = [true, true, false, true, false, true];
    let valids = [true, true, true, true, true, false];
    npz(
        &dir.join("anno.npz"),
        &[
            ("trajs_2d", Arr::F4(&t2), vec![t, n, 2]),
            ("trajs_3d", Arr::F4(&t3), vec![t, n, 3]),
            ("visibs", Arr::B1(&vis), vec![t, n]),
            ("valids", Arr::B1(&valids), vec![t, n]),
            ("intrinsics", Arr::F4(&intr), vec![t, 3, 3]),
            ("extrinsics", Arr::F4(&extr), vec![t, 4, 4]),
        ],
    );
}

#[test]
fn pointodyssey_reads_annotations_depth_and_cameras() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("ani");
    write_po(&dir);
    let seq = SequenceRef::PointOdyssey(dir.clone())
        .load(&opts(28))
        .unwrap();
    assert_eq!((seq.frames, seq.width, seq.height), (2, 28, 14));
    let t = seq.tracks.as_ref().unwrap();
    assert_eq!(t.count, 2, "track 2 is not visible in frame 0");
    // Pixel (27.5, 13.5) of a 56x28 image is (13.5, 6.5) in the 28x14 input (centre convention).
    assert!((t.pixels[0][0] - 13.5).abs() < 1e-9 && (t.pixels[0][1] - 6.5).abs() < 1e-9);
    // Frame-0 camera coordinates: world + (0, 0, 1).
    assert_eq!(t.positions[0], [0.0, 0.0, 2.0]);
    assert_eq!(t.positions[2], [0.1, 0.0, 2.0]);
    assert!(t.valid[2] && t.valid[3]);
    let p = seq.points.as_ref().unwrap();
    assert!(
        p.valid.iter().filter(|v| !**v).count() >= 1,
        "saturated depth is invalid"
    );
    let z0 = p.points[7 * 28 + 14][2];
    let z1 = p.points[14 * 28 + 7 * 28 + 14][2];
    // Frame 0 depth 2.0 m is 2.0 in its own camera; frame 1 (world = its camera) is 1 m closer
    // to the world origin, so its points are at 2.0 + 1.0 in frame-0 coordinates.
    assert!((z0 - 131.0 / 65535.0 * 1000.0).abs() < 1e-4, "{z0}");
    assert!((z1 - z0 - 1.0).abs() < 1e-4, "{z0} {z1}");
    let r = evaluate_sequence(&OraclePredictor::new(&seq, 3.0, 0.0, 0), &seq).unwrap();
    assert!(r.reconstruction_model.unwrap().apd > 99.999);
    assert!(r.tracking_static.is_some());
}

#[test]
fn pointodyssey_missing_annotation_is_named() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("ani");
    write_po(&dir);
    std::fs::remove_file(dir.join("anno.npz")).unwrap();
    let e = err_text(SequenceRef::PointOdyssey(dir.clone()).load(&opts(28)));
    assert!(e.contains("anno.npz") && e.contains("not found"), "{e}");
    let e = err_text(SequenceRef::PointOdyssey(root.path().join("none")).load(&opts(28)));
    assert!(e.contains("none") && e.contains("not a folder"), "{e}");
}
