//! One persistent world for every run: runs are chained into the odometry frame
//! (`odom_frame`, REP-103 axes at the first camera, [`chain`]), the newest camera's pose goes
//! out as odometry and a bounded path, static points gather in a voxel map ([`map`]), and
//! TF is published so that the robot's own tree stays a tree: `<image frame> -> odom_frame`
//! by default, `odom_frame -> base_frame` (REP-105) once the static chain from `base_frame` to
//! the image frame is known ([`static_tf`]).
//!
//! Units are the model's, carried from the first run of the chain (or metres where each
//! run's scale is fixed to metres and the chain holds the scale at one, `fix_scale`).

pub mod chain;
pub mod map;
pub mod static_tf;

use crate::geometry::align::Sim3;
use crate::msgs::geometry::{PoseStamped, PoseWithCovariance, TransformStamped};
use crate::msgs::nav::{Odometry, Path};
use crate::msgs::sensor::PointCloud2;
use crate::msgs::tf2::TFMessage;
use crate::msgs::{Header, Time};
use chain::{Chain, Link, RunGeometry};
use map::VoxelMap;
use nalgebra::{Isometry3, Point3};
use std::collections::VecDeque;

/// Settings of the persistent world (node parameters `odom_frame`, `base_frame`,
/// `path.max_poses`, `map.*`; the replay's `--odom-frame`, `--path-max-poses`, `--map-*`).
#[derive(Debug, Clone, PartialEq)]
pub struct WorldConfig {
    pub odom_frame: String,
    /// Empty: publish `<image frame> -> odom_frame`. Set: `odom_frame -> base_frame`, once
    /// the static chain `base_frame -> <image frame>` is known.
    pub base_frame: String,
    /// Chain with rigid fits (scale 1), for runs already in metres.
    pub fix_scale: bool,
    pub path_max_poses: usize,
    /// Voxel edge of the map, in odom units.
    pub map_voxel_size: f64,
    pub map_max_points: usize,
    /// Largest map publication rate, Hz (in stamp time).
    pub map_rate: f64,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            odom_frame: "dept3r_odom".into(),
            base_frame: String::new(),
            fix_scale: false,
            path_max_poses: 10_000,
            map_voxel_size: 0.02,
            map_max_points: 200_000,
            map_rate: 1.0,
        }
    }
}

/// The static transform from the base frame to the image's frame, as read off `/tf_static`.
#[derive(Debug, Clone, PartialEq)]
pub struct BaseChain {
    /// The image frame the chain ends at.
    pub image_frame: String,
    pub base_from_camera: Isometry3<f64>,
}

/// A run's place in the world.
#[derive(Debug, Clone)]
pub struct Placement {
    /// This run's world (window frame 0) to odom.
    pub odom_from_world: Sim3,
    pub link: Link,
    /// The newest camera in odom.
    pub odom_from_camera: Isometry3<f64>,
}

/// A run's outputs in the odometry frame.
pub struct RunOutputs {
    pub placement: Placement,
    pub tf: Option<TFMessage>,
    pub odom: Option<Odometry>,
    pub path: Option<Path>,
    pub map: Option<PointCloud2>,
}

/// The world's state across runs (it outlives an engine rebuilt for new settings).
pub struct World {
    pub cfg: WorldConfig,
    chain: Chain,
    map: VoxelMap,
    path: VecDeque<PoseStamped>,
    base: Option<BaseChain>,
}

impl World {
    pub fn new(cfg: WorldConfig) -> Self {
        World {
            chain: Chain::new(cfg.fix_scale),
            map: VoxelMap::new(cfg.map_voxel_size, cfg.map_max_points),
            path: VecDeque::new(),
            base: None,
            cfg,
        }
    }

    /// Takes new settings, keeping the chain, path and map (rebuilt where their bounds changed).
    pub fn reconfigure(&mut self, cfg: WorldConfig) {
        if cfg == self.cfg {
            return;
        }
        self.chain.opts.fix_scale = cfg.fix_scale;
        if (cfg.map_voxel_size, cfg.map_max_points)
            != (self.cfg.map_voxel_size, self.cfg.map_max_points)
        {
            self.map = VoxelMap::new(cfg.map_voxel_size, cfg.map_max_points);
        }
        if cfg.base_frame != self.cfg.base_frame {
            self.base = None;
        }
        self.cfg = cfg;
        while self.path.len() > self.cfg.path_max_poses {
            self.path.pop_front();
        }
    }

    /// Sets (or clears) the static chain from `base_frame` to the image frame.
    pub fn set_base(&mut self, base: Option<BaseChain>) {
        self.base = base;
    }

    pub fn base(&self) -> Option<&BaseChain> {
        self.base.as_ref()
    }

    /// Segments started so far.
    pub fn segments(&self) -> u32 {
        self.chain.segments()
    }

    /// Points in the map.
    pub fn map_len(&self) -> usize {
        self.map.len()
    }

    /// Says whether the next runs are in metres (scaled by measured depth): then the chain fits
    /// rigid transforms and holds its scale at one, so the metric scale carries along the
    /// chain instead of drifting; otherwise it fits similarities unless `fix_scale` is set.
    pub fn set_metric(&mut self, metric: bool) {
        self.chain.opts.fix_scale = self.cfg.fix_scale || metric;
    }

    /// Chains a run (whose query image has `query`'s stamp and frame, and whose oldest frame
    /// has the colours `oldest_rgb`) and builds what it publishes in odom: `[tf, odom, path,
    /// map]` say which. The path and the map grow whether or not they are published.
    pub fn run(
        &mut self,
        g: &RunGeometry,
        query: &Header,
        oldest_rgb: &[u8],
        [tf, odom, path, map]: [bool; 4],
    ) -> RunOutputs {
        let placement = self.place(g);
        let (stamp, image_frame) = (query.stamp, query.frame_id.as_str());
        self.extend_path(&placement, stamp, image_frame);
        let map = if map {
            let points = chain::static_points(g, 0, oldest_rgb);
            self.add_to_map(&placement, points.into_iter());
            self.map_message(stamp)
        } else {
            None
        };
        RunOutputs {
            tf: if tf {
                self.tf(&placement, stamp, image_frame)
            } else {
                None
            },
            odom: odom.then(|| self.odometry(&placement, stamp, image_frame)),
            path: path.then(|| self.path_message(stamp)),
            map,
            placement,
        }
    }

    /// Chains a run.
    pub fn place(&mut self, g: &RunGeometry) -> Placement {
        let (odom_from_world, link) = self.chain.link(g);
        let newest = g
            .world_from_cam
            .last()
            .copied()
            .unwrap_or_else(Isometry3::identity);
        Placement {
            odom_from_camera: odom_from_world.map_pose(&newest),
            odom_from_world,
            link,
        }
    }

    /// The base chain when it ends at `image_frame` and a base frame is set.
    fn base_for(&self, image_frame: &str) -> Option<&BaseChain> {
        self.base
            .as_ref()
            .filter(|b| !self.cfg.base_frame.is_empty() && b.image_frame == image_frame)
    }

    /// The frame odometry reports the pose of, and that pose in odom: the base once its chain
    /// is known, the camera otherwise.
    pub fn child(&self, p: &Placement, image_frame: &str) -> (String, Isometry3<f64>) {
        match self.base_for(image_frame) {
            Some(b) => (
                self.cfg.base_frame.clone(),
                p.odom_from_camera * b.base_from_camera.inverse(),
            ),
            None => (image_frame.to_string(), p.odom_from_camera),
        }
    }

    /// TF for a run: `<image frame> -> odom` without a base frame, `odom -> base` with one
    /// whose chain is known, nothing while it is not (waiting for `/tf_static`).
    pub fn tf(&self, p: &Placement, stamp: Time, image_frame: &str) -> Option<TFMessage> {
        let (parent, child, iso) = if self.cfg.base_frame.is_empty() {
            (
                image_frame.to_string(),
                self.cfg.odom_frame.clone(),
                p.odom_from_camera.inverse(),
            )
        } else {
            self.base_for(image_frame)?;
            let (base, pose) = self.child(p, image_frame);
            (self.cfg.odom_frame.clone(), base, pose)
        };
        Some(TFMessage {
            transforms: vec![TransformStamped {
                header: Header {
                    stamp,
                    frame_id: parent,
                },
                child_frame_id: child,
                transform: (&iso).into(),
            }],
        })
    }

    fn odom_header(&self, stamp: Time) -> Header {
        Header {
            stamp,
            frame_id: self.cfg.odom_frame.clone(),
        }
    }

    /// Adds the run's pose to the path (bounded by `path_max_poses`).
    pub fn extend_path(&mut self, p: &Placement, stamp: Time, image_frame: &str) {
        let (_, pose) = self.child(p, image_frame);
        self.path.push_back(PoseStamped {
            header: self.odom_header(stamp),
            pose: (&pose).into(),
        });
        while self.path.len() > self.cfg.path_max_poses.max(1) {
            self.path.pop_front();
        }
    }

    /// `nav_msgs/Odometry` of the run's newest camera (or base). The twist is not estimated:
    /// zero with an unknown (-1) covariance diagonal.
    pub fn odometry(&self, p: &Placement, stamp: Time, image_frame: &str) -> Odometry {
        let (child, pose) = self.child(p, image_frame);
        let mut o = Odometry {
            header: self.odom_header(stamp),
            child_frame_id: child,
            pose: PoseWithCovariance {
                pose: (&pose).into(),
                ..Default::default()
            },
            ..Default::default()
        };
        for i in 0..6 {
            o.twist.covariance.0[7 * i] = -1.0;
        }
        o
    }

    pub fn path_message(&self, stamp: Time) -> Path {
        Path {
            header: self.odom_header(stamp),
            poses: self.path.iter().cloned().collect(),
        }
    }

    /// Adds points of the run's world (with their colour) to the map.
    pub fn add_to_map(&mut self, p: &Placement, points: impl Iterator<Item = ([f32; 3], [u8; 3])>) {
        for (q, rgb) in points {
            let q = Point3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            self.map.insert(p.odom_from_world.apply(&q.coords), rgb);
        }
    }

    /// The map, when one is due at `map_rate`.
    pub fn map_message(&mut self, stamp: Time) -> Option<PointCloud2> {
        self.map
            .due(stamp, self.cfg.map_rate)
            .then(|| self.map.cloud(self.odom_header(stamp)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn placement(world: &mut World) -> Placement {
        let stamps = [Time { sec: 1, nanosec: 0 }, Time { sec: 2, nanosec: 0 }];
        let poses = [
            Isometry3::identity(),
            Isometry3::from_parts(Translation3::new(0.0, 0.0, 1.0), UnitQuaternion::identity()),
        ];
        world.place(&RunGeometry {
            stamps: &stamps,
            world_from_cam: &poses,
            points: &[],
            conf: &[],
            motion: None,
            height: 0,
            width: 0,
            conf_threshold: crate::pipeline::ConfidenceFilter::Absolute(1.5),
            reset: false,
        })
    }

    #[test]
    fn tf_never_parents_the_image_frame() {
        let mut w = World::new(WorldConfig::default());
        let p = placement(&mut w);
        // Optical z forward is odom x forward.
        assert!(
            (p.odom_from_camera.translation.vector - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12
        );
        let stamp = Time { sec: 2, nanosec: 0 };
        let tf = w.tf(&p, stamp, "cam_optical").unwrap();
        let t = &tf.transforms[0];
        assert_eq!(
            (t.header.frame_id.as_str(), t.child_frame_id.as_str()),
            ("cam_optical", "dept3r_odom")
        );
        // With a base frame: nothing until the chain is known, then odom -> base.
        w.reconfigure(WorldConfig {
            base_frame: "base_link".into(),
            ..WorldConfig::default()
        });
        assert!(w.tf(&p, stamp, "cam_optical").is_none());
        w.set_base(Some(BaseChain {
            image_frame: "cam_optical".into(),
            base_from_camera: Isometry3::from_parts(
                Translation3::new(0.0, 0.0, 0.5),
                UnitQuaternion::identity(),
            ),
        }));
        let tf = w.tf(&p, stamp, "cam_optical").unwrap();
        let t = &tf.transforms[0];
        assert_eq!(
            (t.header.frame_id.as_str(), t.child_frame_id.as_str()),
            ("dept3r_odom", "base_link")
        );
        // The base is 0.5 behind the camera along its optical z, i.e. odom x 0.5.
        assert!((t.transform.translation.x - 0.5).abs() < 1e-12, "{t:?}");
        let o = w.odometry(&p, stamp, "cam_optical");
        assert_eq!(o.child_frame_id, "base_link");
        assert_eq!(o.twist.covariance.0[0], -1.0);
        // Another image frame has no chain.
        assert!(w.tf(&p, stamp, "other").is_none());
    }

    #[test]
    fn the_path_is_bounded() {
        let mut w = World::new(WorldConfig {
            path_max_poses: 2,
            ..WorldConfig::default()
        });
        for s in 0..5 {
            let p = placement(&mut w);
            w.extend_path(&p, Time { sec: s, nanosec: 0 }, "cam");
        }
        let path = w.path_message(Time { sec: 5, nanosec: 0 });
        assert_eq!(path.poses.len(), 2);
        assert_eq!(path.poses[0].header.stamp.sec, 3);
        assert_eq!(path.header.frame_id, "dept3r_odom");
    }
}
