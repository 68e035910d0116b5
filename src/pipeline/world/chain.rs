//! Chaining runs into one persistent frame: each run's window-frame-0 world is placed in the
//! odometry frame by a similarity fitted on the frames it shares with the previous run (their
//! confident, static points and camera centres), composed with the previous run's placement.

use crate::geometry::align::{median, Sim3};
use crate::geometry::robust_fit::{robust_fit, RobustFitOptions};
use crate::msgs::Time;
use crate::pipeline::ConfidenceFilter;
use nalgebra::{Isometry3, Matrix3, Vector3};

/// Points sampled per frame for the fit, about: enough for a robust fit, few enough that a
/// run keeps its shared frames' samples cheaply.
const SAMPLES_PER_FRAME: usize = 1500;

/// A point whose predicted motion to the query is under this fraction of its frame's median
/// camera distance counts as static.
pub const STATIC_MOTION_FRACTION: f64 = 0.02;

/// The rotation from the first camera's optical axes (x right, y down, z forward) to REP-103
/// axes (x forward, y left, z up): odom x is optical z, odom y is optical -x, odom z is
/// optical -y.
pub fn rep103_from_optical() -> Matrix3<f64> {
    Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0)
}

/// One run's geometry as the chain needs it, in the run's world (window frame 0's camera).
pub struct RunGeometry<'a> {
    /// Stamps of the window's frames, oldest first.
    pub stamps: &'a [Time],
    /// World-from-camera pose of each frame.
    pub world_from_cam: &'a [Isometry3<f64>],
    /// `[S, H, W, 3]` point maps.
    pub points: &'a [f32],
    /// `[S, H, W]` point confidences.
    pub conf: &'a [f32],
    /// `[S, H, W, 3]` motion to the query time, with a motion head.
    pub motion: Option<&'a [f32]>,
    pub height: usize,
    pub width: usize,
    /// Which points are confident enough to fit and map (per frame).
    pub conf_threshold: ConfidenceFilter,
    /// The window restarted before this run (camera change, `~/reset`, new settings).
    pub reset: bool,
}

/// How a run was linked to the chain.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Link {
    /// Segments since start, this one included (counted from 1).
    pub segment: u32,
    pub new_segment: bool,
    /// Why a new segment started.
    pub reason: Option<String>,
    pub correspondences: u32,
    pub inliers: u32,
    /// RMS residual of the fit's inliers in odom units.
    pub rms: f64,
    /// Frames shared with the previous run.
    pub shared: u32,
}

/// One frame's samples: the grid points (None where not confident or not finite) and whether
/// each is static.
struct Samples {
    stamp: Time,
    centre: Vector3<f64>,
    points: Vec<Option<(Vector3<f64>, bool)>>,
}

struct Record {
    odom_from_world: Sim3,
    shape: (usize, usize),
    frames: Vec<Samples>,
}

/// The chain's state between runs.
pub struct Chain {
    prev: Option<Record>,
    segments: u32,
    /// The newest camera's pose in odom and the scale of the run it came from, where a new
    /// segment goes on from.
    last: Option<(Isometry3<f64>, f64)>,
    pub opts: RobustFitOptions,
}

impl Chain {
    pub fn new(fix_scale: bool) -> Self {
        Chain {
            prev: None,
            segments: 0,
            last: None,
            opts: RobustFitOptions {
                fix_scale,
                ..Default::default()
            },
        }
    }

    /// Segments started so far.
    pub fn segments(&self) -> u32 {
        self.segments
    }

    /// Places a run in odom: returns its world's similarity to odom and how it was linked.
    pub fn link(&mut self, g: &RunGeometry) -> (Sim3, Link) {
        let frames = sample(g);
        let shape = (g.height, g.width);
        let mut link = Link::default();
        let fitted = match (&self.prev, g.reset) {
            (None, _) => Err("first run".to_string()),
            (Some(_), true) => Err("window reset".to_string()),
            (Some(p), false) if p.shape != shape => Err(format!(
                "model input changed from {}x{} to {}x{}",
                p.shape.1, p.shape.0, shape.1, shape.0
            )),
            (Some(p), false) => self.fit(p, &frames, &mut link),
        };
        let odom_from_world = match fitted {
            Ok(s) => s,
            Err(reason) => {
                self.segments += 1;
                link.new_segment = true;
                link.reason = Some(reason);
                match &self.last {
                    // Go on from the last camera: this run's world is its window-frame-0
                    // camera, put where the last camera was, at the last run's scale.
                    Some((pose, scale)) => Sim3 {
                        scale: *scale,
                        rotation: *pose.rotation.to_rotation_matrix().matrix(),
                        translation: pose.translation.vector,
                    },
                    None => Sim3 {
                        scale: 1.0,
                        rotation: rep103_from_optical(),
                        translation: Vector3::zeros(),
                    },
                }
            }
        };
        link.segment = self.segments;
        if let Some(newest) = g.world_from_cam.last() {
            self.last = Some((odom_from_world.map_pose(newest), odom_from_world.scale));
        }
        self.prev = Some(Record {
            odom_from_world: odom_from_world.clone(),
            shape,
            frames,
        });
        (odom_from_world, link)
    }

    /// The similarity of the new run's world to odom through the previous run, or why not.
    fn fit(&self, prev: &Record, frames: &[Samples], link: &mut Link) -> Result<Sim3, String> {
        let mut all = (Vec::new(), Vec::new());
        let mut still = (Vec::new(), Vec::new());
        for f in frames {
            let Some(p) = prev.frames.iter().find(|p| p.stamp == f.stamp) else {
                continue;
            };
            link.shared += 1;
            all.0.push(f.centre);
            all.1.push(p.centre);
            still.0.push(f.centre);
            still.1.push(p.centre);
            for (a, b) in f.points.iter().zip(&p.points) {
                if let (Some((a, sa)), Some((b, sb))) = (a, b) {
                    all.0.push(*a);
                    all.1.push(*b);
                    if *sa && *sb {
                        still.0.push(*a);
                        still.1.push(*b);
                    }
                }
            }
        }
        if link.shared == 0 {
            return Err("no frame shared with the previous run".into());
        }
        // The motion head's static points where enough of them are left; otherwise every
        // confident point, and the robust fit's trimming keeps moving ones out.
        let (src, dst) = if still.0.len() >= self.opts.min_inliers {
            still
        } else {
            all
        };
        link.correspondences = src.len() as u32;
        match robust_fit(&src, &dst, &self.opts) {
            Ok(fit) => {
                link.inliers = fit.inliers as u32;
                link.rms = fit.rms * prev.odom_from_world.scale;
                Ok(prev.odom_from_world.compose(&fit.sim3))
            }
            Err(e) => Err(format!("fit to the previous run failed: {e}")),
        }
    }
}

/// The grid step that gives about [`SAMPLES_PER_FRAME`] samples.
fn grid_step(h: usize, w: usize) -> usize {
    (((h * w) as f64 / SAMPLES_PER_FRAME as f64).sqrt().ceil() as usize).max(1)
}

fn sample(g: &RunGeometry) -> Vec<Samples> {
    let (h, w) = (g.height, g.width);
    let hw = h * w;
    let step = grid_step(h, w);
    let pixels: Vec<usize> = (step / 2..h)
        .step_by(step)
        .flat_map(|y| (step / 2..w).step_by(step).map(move |x| y * w + x))
        .collect();
    let v3 = |buf: &[f32], k: usize| {
        Vector3::new(
            buf[3 * k] as f64,
            buf[3 * k + 1] as f64,
            buf[3 * k + 2] as f64,
        )
    };
    g.stamps
        .iter()
        .enumerate()
        .map(|(t, &stamp)| {
            let cut = g
                .conf_threshold
                .cut(g.conf.get(t * hw..(t + 1) * hw).unwrap_or(&[]));
            let centre = g
                .world_from_cam
                .get(t)
                .map(|p| p.translation.vector)
                .unwrap_or_else(Vector3::zeros);
            let pts: Vec<Option<Vector3<f64>>> = pixels
                .iter()
                .map(|&i| {
                    let k = t * hw + i;
                    let ok = g.conf.get(k).is_some_and(|c| *c >= cut);
                    let p = (3 * k + 2 < g.points.len()).then(|| v3(g.points, k));
                    p.filter(|p| ok && p.iter().all(|v| v.is_finite()))
                })
                .collect();
            let mut dist: Vec<f64> = pts.iter().flatten().map(|p| (p - centre).norm()).collect();
            let limit = STATIC_MOTION_FRACTION * median(&mut dist).unwrap_or(0.0);
            let points = pts
                .into_iter()
                .zip(&pixels)
                .map(|(p, &i)| {
                    p.map(|p| {
                        let k = t * hw + i;
                        let still = match g.motion {
                            Some(m) if 3 * k + 2 < m.len() => v3(m, k).norm() <= limit,
                            _ => true,
                        };
                        (p, still)
                    })
                })
                .collect();
            Samples {
                stamp,
                centre,
                points,
            }
        })
        .collect()
}

/// The confident, static points of window frame `t` (all confident ones without a motion
/// head) in the run's world, with their colour from `rgb` (`[H, W, 3]`): what the map gathers.
pub fn static_points(g: &RunGeometry, t: usize, rgb: &[u8]) -> Vec<([f32; 3], [u8; 3])> {
    let hw = g.height * g.width;
    let (Some(points), Some(conf)) = (
        g.points.get(3 * t * hw..3 * (t + 1) * hw),
        g.conf.get(t * hw..(t + 1) * hw),
    ) else {
        return Vec::new();
    };
    let centre = g
        .world_from_cam
        .get(t)
        .map(|p| p.translation.vector)
        .unwrap_or_else(Vector3::zeros);
    let at = |i: usize| [points[3 * i], points[3 * i + 1], points[3 * i + 2]];
    let cut = g.conf_threshold.cut(conf);
    let ok = |i: usize| conf[i] >= cut && at(i).iter().all(|v| v.is_finite());
    let motion = g.motion.and_then(|m| m.get(3 * t * hw..3 * (t + 1) * hw));
    let limit = motion.map(|_| {
        let mut d: Vec<f64> = (0..hw)
            .filter(|&i| ok(i))
            .map(|i| (Vector3::from(at(i).map(f64::from)) - centre).norm())
            .collect();
        STATIC_MOTION_FRACTION * median(&mut d).unwrap_or(0.0)
    });
    (0..hw)
        .filter(|&i| ok(i))
        .filter(|&i| match (motion, limit) {
            (Some(m), Some(l)) => {
                Vector3::new(m[3 * i], m[3 * i + 1], m[3 * i + 2]).norm() as f64 <= l
            }
            _ => true,
        })
        .map(|i| {
            let c = rgb.get(3 * i..3 * i + 3).unwrap_or(&[0, 0, 0]);
            (at(i), [c[0], c[1], c[2]])
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Translation3, UnitQuaternion};

    /// A static scene (a wavy wall) seen by a camera moving along x: the run of window frames
    /// `first..first + n` at scale `scale`, in the world of its own first frame.
    struct Scene {
        h: usize,
        w: usize,
    }

    impl Scene {
        fn cam(&self, t: usize) -> Isometry3<f64> {
            Isometry3::from_parts(
                Translation3::new(0.1 * t as f64, 0.0, 0.02 * t as f64),
                UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.01 * t as f64),
            )
        }

        fn run(
            &self,
            first: usize,
            n: usize,
            scale: f64,
        ) -> (Vec<Time>, Vec<Isometry3<f64>>, Vec<f32>) {
            let (h, w) = (self.h, self.w);
            let world_from_first = self.cam(first);
            let first_from_scene = world_from_first.inverse();
            let mut stamps = Vec::new();
            let mut poses = Vec::new();
            let mut points = Vec::new();
            for t in first..first + n {
                stamps.push(Time {
                    sec: t as i32,
                    nanosec: 0,
                });
                let scene_from_cam = self.cam(t);
                let mut p = first_from_scene * scene_from_cam;
                p.translation.vector *= scale;
                poses.push(p);
                for y in 0..h {
                    for x in 0..w {
                        // The camera's ray through (x, y) meets the wall z = 3 + 0.3 sin(x).
                        let d =
                            Vector3::new(x as f64 / w as f64 - 0.5, y as f64 / h as f64 - 0.5, 1.0);
                        let c = scene_from_cam.translation.vector;
                        let dir = scene_from_cam.rotation * d;
                        let mut s = (3.0 - c.z) / dir.z;
                        for _ in 0..5 {
                            let q = c + dir * s;
                            s = (3.0 + 0.3 * (2.0 * q.x).sin() - c.z) / dir.z;
                        }
                        let q = first_from_scene * nalgebra::Point3::from(c + dir * s);
                        points.extend([q.x * scale, q.y * scale, q.z * scale].map(|v| v as f32));
                    }
                }
            }
            (stamps, poses, points)
        }
    }

    fn geometry<'a>(
        r: &'a (Vec<Time>, Vec<Isometry3<f64>>, Vec<f32>),
        conf: &'a [f32],
        s: &Scene,
    ) -> RunGeometry<'a> {
        RunGeometry {
            stamps: &r.0,
            world_from_cam: &r.1,
            points: &r.2,
            conf,
            motion: None,
            height: s.h,
            width: s.w,
            conf_threshold: ConfidenceFilter::Absolute(1.5),
            reset: false,
        }
    }

    #[test]
    fn runs_chain_to_the_true_trajectory_whatever_their_scale() {
        let s = Scene { h: 24, w: 32 };
        let conf = vec![2.0; 8 * s.h * s.w];
        let mut chain = Chain::new(false);
        let mut newest = Vec::new();
        for (k, first) in [0usize, 2, 4, 6].iter().enumerate() {
            let r = s.run(*first, 8, 1.0 + 0.25 * k as f64);
            let (sim, link) = chain.link(&geometry(&r, &conf, &s));
            assert_eq!(link.new_segment, k == 0, "{link:?}");
            if k > 0 {
                assert_eq!(link.shared, 6);
                assert!(link.inliers as usize > 3000, "{link:?}");
                assert!(link.rms < 1e-6, "{link:?}");
            }
            newest.push(sim.map_pose(r.1.last().unwrap()));
        }
        assert_eq!(chain.segments(), 1);
        // In odom the newest cameras are the true ones (frames 7, 9, 11, 13) seen from frame
        // 0 with REP-103 axes, at the first run's scale.
        let r0 = rep103_from_optical();
        for (k, pose) in newest.iter().enumerate() {
            let truth = r0 * s.cam(7 + 2 * k).translation.vector;
            assert!(
                (pose.translation.vector - truth).norm() < 1e-6,
                "{k}: {pose} vs {truth}"
            );
        }
        // The first camera looks along odom +x.
        let axis = Rotation3::from_matrix_unchecked(r0) * Vector3::z();
        assert!((axis - Vector3::x()).norm() < 1e-12);
    }

    #[test]
    fn no_overlap_and_a_failed_fit_start_new_segments_that_go_on_from_the_last_pose() {
        let s = Scene { h: 24, w: 32 };
        let conf = vec![2.0; 8 * s.h * s.w];
        let mut chain = Chain::new(false);
        let r = s.run(0, 8, 1.0);
        chain.link(&geometry(&r, &conf, &s));
        let last = chain.last.unwrap().0;
        // No stamp in common.
        let r2 = s.run(8, 8, 1.0);
        let (sim, link) = chain.link(&geometry(&r2, &conf, &s));
        assert!(link.new_segment, "{link:?}");
        assert_eq!(
            link.reason.as_deref(),
            Some("no frame shared with the previous run")
        );
        assert_eq!((link.segment, link.shared), (2, 0));
        assert!((sim.translation - last.translation.vector).norm() < 1e-12);
        // Shared frames whose points are all unconfident: too few correspondences.
        let r3 = s.run(10, 8, 1.0);
        let low = vec![1.0; conf.len()];
        let (_, link) = chain.link(&geometry(&r3, &low, &s));
        assert!(link.new_segment);
        let reason = link.reason.unwrap();
        assert!(
            reason.contains("6 correspondences, at least 50 needed"),
            "{reason}"
        );
        let mut g = geometry(&r3, &conf, &s);
        g.reset = true;
        let (_, link) = chain.link(&g);
        assert_eq!(link.reason.as_deref(), Some("window reset"));
        assert_eq!(chain.segments(), 4);
    }

    #[test]
    fn the_scale_can_be_held_at_one() {
        let s = Scene { h: 24, w: 32 };
        let conf = vec![2.0; 8 * s.h * s.w];
        let mut chain = Chain::new(true);
        let r = s.run(0, 8, 1.0);
        chain.link(&geometry(&r, &conf, &s));
        let r2 = s.run(2, 8, 1.0);
        let (sim, link) = chain.link(&geometry(&r2, &conf, &s));
        assert!(!link.new_segment, "{link:?}");
        assert_eq!(sim.scale, 1.0);
    }
}
