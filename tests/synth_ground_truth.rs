//! Ground-truth consistency of the synthetic renderer: depth, points, motion, visibility and
//! cameras must agree with each other exactly (up to f32 rounding).

use dept3r::geometry::{
    extri_intri_to_pose_encoding, pose_encoding_to_extri_intri, project, unproject_depth,
};
use dept3r::synth::{Preset, Sequence, SynthConfig};
use nalgebra::Vector3;

fn render(seed: u64, preset: Preset) -> Sequence {
    Sequence::render(&SynthConfig {
        seed,
        preset,
        ..Default::default()
    })
    .unwrap()
}

fn v(p: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

#[test]
fn unprojected_depth_gives_the_world_points() {
    let seq = render(1, Preset::Default);
    let (h, w) = (seq.height(), seq.width());
    for (k, f) in seq.frames.iter().enumerate() {
        assert!(
            f.depth.iter().all(|d| *d > 0.0),
            "closed room: all depths valid"
        );
        let u =
            unproject_depth(&f.depth, h, w, &seq.extrinsics()[k], &seq.intrinsics()[k]).unwrap();
        let mut worst = 0.0f64;
        for (a, b) in u.points.iter().zip(&f.points) {
            worst = worst.max((v(a) - v(b)).norm() / v(b).norm().max(1.0));
        }
        assert!(worst < 1e-5, "frame {k}: worst relative error {worst}");
    }
}

#[test]
fn motion_is_exact_and_zero_on_the_static_room() {
    let seq = render(2, Preset::Default);
    let (t, q) = (1, 6);
    let m = seq.motion_map(t, q);
    let f = &seq.frames[t];
    let mut moving = 0;
    for i in 0..f.points.len() {
        let p = v(&f.points[i]) + v(&m.motion[i]);
        let truth = seq.scene.position(&f.surfaces[i], q as f64);
        assert!((p - truth).norm() < 1e-4, "pixel {i}");
        if f.object_id[i] == 0 {
            assert_eq!(m.motion[i], [0.0; 3]);
        } else if v(&m.motion[i]).norm() > 0.05 {
            moving += 1;
        }
    }
    assert!(
        moving > 500,
        "the objects must really move ({moving} pixels)"
    );
    // M_{q->q} = 0.
    assert!(seq.motion_map(q, q).motion.iter().all(|m| *m == [0.0; 3]));
}

#[test]
fn rigid_objects_keep_distances_and_a_non_rigid_one_exists() {
    let seq = render(5, Preset::Default);
    let f = &seq.frames[0];
    let m = seq.motion_map(0, 5);
    for (index, obj) in seq.scene.objects.iter().enumerate() {
        let px: Vec<usize> = (0..f.points.len())
            .filter(|&i| f.object_id[i] as usize == index + 1)
            .collect();
        if px.len() < 20 {
            continue;
        }
        let (a, b) = (px[0], px[px.len() - 1]);
        let d0 = (v(&f.points[a]) - v(&f.points[b])).norm();
        let d1 = (v(&f.points[a]) + v(&m.motion[a]) - v(&f.points[b]) - v(&m.motion[b])).norm();
        if obj.is_rigid() {
            assert!(
                (d0 - d1).abs() < 1e-4,
                "object {index} is rigid: {d0} vs {d1}"
            );
        }
    }
    assert!(seq.scene.objects.iter().any(|o| !o.is_rigid()));
}

#[test]
fn visible_points_project_to_a_pixel_of_agreeing_depth() {
    let seq = render(3, Preset::Busy);
    let (h, w) = (seq.height(), seq.width());
    let (t, q) = (0, 7);
    let m = seq.motion_map(t, q);
    let (ext, k) = (seq.extrinsics()[q], seq.intrinsics()[q]);
    let f = &seq.frames[t];
    let (mut visible, mut agree, mut hidden) = (0usize, 0usize, 0usize);
    for i in 0..f.points.len() {
        let p = v(&f.points[i]) + v(&m.motion[i]);
        if !m.visible[i] {
            hidden += 1;
            continue;
        }
        visible += 1;
        let (u, vv, z) = project(&k, &ext, &p).expect("visible points are in front");
        let (ui, vi) = (u.round() as usize, vv.round() as usize);
        assert!(ui < w && vi < h, "visible point projects outside the image");
        let d = seq.frames[q].depth[vi * w + ui] as f64;
        if (d - z).abs() < 0.02 * z {
            agree += 1;
        }
    }
    // Exact agreement except at silhouettes, where the rounded pixel may see another surface.
    assert!(
        visible > 1000 && agree as f64 > 0.97 * visible as f64,
        "{agree}/{visible}"
    );
    assert!(
        hidden > 100,
        "the busy preset must occlude or lose some points ({hidden})"
    );
}

#[test]
fn some_object_leaves_the_view() {
    // Object 1 is sent out of the view: over the sequence some of its frame-0 points leave.
    let mut left = 0;
    for seed in 0..4 {
        let seq = render(seed, Preset::Default);
        let f = &seq.frames[0];
        let last = seq.len() - 1;
        let (ext, k) = (seq.extrinsics()[last], seq.intrinsics()[last]);
        for (i, s) in f.surfaces.iter().enumerate() {
            if f.object_id[i] != 2 {
                continue;
            }
            let p = seq.scene.position(s, last as f64);
            let out = match project(&k, &ext, &p) {
                Some((u, vv, _)) => {
                    u < -0.5
                        || vv < -0.5
                        || u >= seq.width() as f64 - 0.5
                        || vv >= seq.height() as f64 - 0.5
                }
                None => true,
            };
            if out {
                left += 1;
                assert!(!seq.scene.locate(s, last).1);
            }
        }
    }
    assert!(left > 0);
}

#[test]
fn cameras_round_trip_through_the_pose_encoding() {
    let seq = render(4, Preset::Default);
    let (h, w) = (seq.height(), seq.width());
    for (e, k) in seq.extrinsics().iter().zip(seq.intrinsics()) {
        let r = e.rotation.to_rotation_matrix().into_inner();
        assert!((r.transpose() * r - nalgebra::Matrix3::identity()).norm() < 1e-9);
        let enc = extri_intri_to_pose_encoding(e, &k, h, w);
        let (e2, k2) = pose_encoding_to_extri_intri(&enc, h, w);
        assert!((e.to_homogeneous() - e2.to_homogeneous()).norm() < 1e-9);
        assert!((k - k2).norm() < 1e-9);
    }
}

#[test]
fn same_seed_is_bit_identical_and_seeds_differ() {
    let a = render(11, Preset::Default);
    let b = render(11, Preset::Default);
    let c = render(12, Preset::Default);
    for (fa, fb) in a.frames.iter().zip(&b.frames) {
        assert_eq!(fa.rgb, fb.rgb);
        let bits =
            |f: &dept3r::synth::Frame| f.depth.iter().map(|d| d.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(fa), bits(fb));
    }
    assert_ne!(a.frames[0].rgb, c.frames[0].rgb);
}

#[test]
fn object_counts_sizes_and_textures() {
    for seed in 0..6 {
        for preset in [Preset::Default, Preset::Busy] {
            let seq = render(seed, preset);
            let n = seq.scene.objects.len();
            assert!((2..=8).contains(&n), "{n} objects");
        }
    }
    let small = Sequence::render(&SynthConfig {
        width: 70,
        height: 42,
        frames: 3,
        ..Default::default()
    })
    .unwrap();
    assert_eq!(small.frames[2].rgb.len(), 70 * 42 * 3);
    // Rich texture: many distinct colours, not flat patches.
    let rgb = render(0, Preset::Default).frames[0].rgb.clone();
    let differ = rgb
        .chunks(3)
        .zip(rgb.chunks(3).skip(1))
        .filter(|(a, b)| a != b)
        .count();
    assert!(
        differ as f64 > 0.8 * (rgb.len() / 3) as f64,
        "flat: {differ}"
    );
    let mut colours: Vec<[u8; 3]> = rgb.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    colours.sort();
    colours.dedup();
    assert!(colours.len() > 1000, "{} colours", colours.len());
    assert!(Sequence::render(&SynthConfig {
        frames: 0,
        ..Default::default()
    })
    .is_err());
}

#[test]
fn normalised_ground_truth_has_unit_mean_distance_and_stays_consistent() {
    let seq = render(6, Preset::Default);
    let n = seq.normalization().unwrap();
    let (h, w) = (seq.height(), seq.width());
    let mut sum = 0.0f64;
    let mut count = 0usize;
    for f in &seq.frames {
        for p in &f.points {
            sum += v(&n.point(p)).norm();
            count += 1;
        }
    }
    assert!((sum / count as f64 - 1.0).abs() < 1e-4);
    // Normalised depth unprojects with normalised extrinsics to the normalised points, and
    // normalised P + M is the normalised position at the query time.
    let k = 3;
    let f = &seq.frames[k];
    let nd: Vec<f32> = f.depth.iter().map(|d| n.depth(*d)).collect();
    let e = n.extrinsic(&seq.extrinsics()[k]);
    let u = unproject_depth(&nd, h, w, &e, &seq.intrinsics()[k]).unwrap();
    let m = seq.motion_map(k, 0);
    for i in (0..f.points.len()).step_by(97) {
        assert!((v(&u.points[i]) - v(&n.point(&f.points[i]))).norm() < 1e-4);
        let moved = v(&n.point(&f.points[i])) + v(&n.vector(&m.motion[i]));
        let truth = seq.scene.position(&f.surfaces[i], 0.0);
        let truth = v(&n.point(&[truth.x as f32, truth.y as f32, truth.z as f32]));
        assert!((moved - truth).norm() < 1e-4);
    }
    let e0 = n.extrinsic(&seq.extrinsics()[0]);
    assert!(e0.translation.vector.norm() < 1e-9);
}

#[test]
fn long_sequences_keep_the_camera_inside_the_room() {
    let seq = Sequence::render(&SynthConfig {
        seed: 9,
        frames: 120,
        width: 14,
        height: 14,
        ..Default::default()
    })
    .unwrap();
    let room = &seq.scene.room;
    for c in &seq.scene.camera.centers {
        for i in 0..3 {
            assert!(c[i] > room.min[i] && c[i] < room.max[i]);
        }
    }
    assert!(seq.frames.iter().all(|f| f.depth.iter().all(|d| *d > 0.0)));
}
