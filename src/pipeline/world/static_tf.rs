//! The static transforms a robot publishes on `/tf_static` (its URDF's fixed joints), as a
//! tree: each frame has at most one parent. The node reads the chain from its `base_frame` to
//! the image's frame off it. Bad input (a frame given a second parent, a transform that would
//! close a loop) is refused with a message naming the frames, and the tree stays as it was.

use crate::msgs::geometry::TransformStamped;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use std::collections::BTreeMap;

/// Transforms refused by [`StaticTree::insert`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TreeError {
    #[error("/tf_static: frame {child:?} already has parent {parent:?}; a second parent {other:?} is ignored")]
    TwoParents {
        child: String,
        parent: String,
        other: String,
    },
    #[error("/tf_static: {parent:?} -> {child:?} would close a loop ({}); ignored", .frames.join(" -> "))]
    Loop {
        parent: String,
        child: String,
        frames: Vec<String>,
    },
    #[error(
        "/tf_static: a transform with an empty frame name ({parent:?} -> {child:?}) is ignored"
    )]
    EmptyName { parent: String, child: String },
    #[error("/tf_static: {parent:?} -> {child:?} is not a finite rigid transform; ignored")]
    NotFinite { parent: String, child: String },
}

impl TreeError {
    /// A short stable key for counting.
    pub fn cause(&self) -> &'static str {
        match self {
            TreeError::TwoParents { .. } => "tf_static frame with two parents",
            TreeError::Loop { .. } => "tf_static loop",
            TreeError::EmptyName { .. } => "tf_static empty frame name",
            TreeError::NotFinite { .. } => "tf_static non-finite transform",
        }
    }
}

/// Why no chain could be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ChainError {
    #[error("no static chain from {base:?} to {frame:?} on /tf_static (from {frame:?} up, the tree reaches {root:?})")]
    Missing {
        base: String,
        frame: String,
        root: String,
    },
}

/// A static tree of frames.
#[derive(Debug, Clone, Default)]
pub struct StaticTree {
    /// child -> (parent, parent_from_child)
    parents: BTreeMap<String, (String, Isometry3<f64>)>,
}

fn isometry(t: &TransformStamped) -> Option<Isometry3<f64>> {
    let r = &t.transform.rotation;
    let v = &t.transform.translation;
    let q = Quaternion::new(r.w, r.x, r.y, r.z);
    let ok = [q.w, q.i, q.j, q.k, v.x, v.y, v.z]
        .iter()
        .all(|x| x.is_finite())
        && q.norm() > 1e-9;
    ok.then(|| {
        Isometry3::from_parts(
            Translation3::new(v.x, v.y, v.z),
            UnitQuaternion::from_quaternion(q),
        )
    })
}

impl StaticTree {
    /// Frames with a parent.
    pub fn len(&self) -> usize {
        self.parents.len()
    }

    pub fn is_empty(&self) -> bool {
        self.parents.is_empty()
    }

    /// Adds (or updates, for the same parent) one transform.
    pub fn insert(&mut self, t: &TransformStamped) -> Result<(), TreeError> {
        let (parent, child) = (t.header.frame_id.clone(), t.child_frame_id.clone());
        if parent.is_empty() || child.is_empty() {
            return Err(TreeError::EmptyName { parent, child });
        }
        let Some(iso) = isometry(t) else {
            return Err(TreeError::NotFinite { parent, child });
        };
        if let Some((p, _)) = self.parents.get(&child) {
            if *p != parent {
                return Err(TreeError::TwoParents {
                    child,
                    parent: p.clone(),
                    other: parent,
                });
            }
        }
        // A loop: walking up from the new parent reaches the child.
        let mut frames = vec![child.clone(), parent.clone()];
        let mut f = parent.clone();
        while let Some((p, _)) = self.parents.get(&f) {
            if *p == child || frames.len() > self.parents.len() + 2 {
                frames.push(p.clone());
                return Err(TreeError::Loop {
                    parent,
                    child,
                    frames,
                });
            }
            frames.push(p.clone());
            f = p.clone();
        }
        if parent == child {
            return Err(TreeError::Loop {
                frames: vec![child.clone(), parent.clone()],
                parent,
                child,
            });
        }
        self.parents.insert(child, (parent, iso));
        Ok(())
    }

    /// `base_from_frame`: the composed transforms from `frame` up to `base`.
    pub fn chain(&self, base: &str, frame: &str) -> Result<Isometry3<f64>, ChainError> {
        let mut pose = Isometry3::identity();
        let mut f = frame.to_string();
        let mut steps = 0;
        while f != base {
            let Some((p, iso)) = self.parents.get(&f) else {
                return Err(ChainError::Missing {
                    base: base.into(),
                    frame: frame.into(),
                    root: f,
                });
            };
            pose = iso * pose;
            f = p.clone();
            steps += 1;
            if steps > self.parents.len() {
                break;
            }
        }
        Ok(pose)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::geometry::{Quaternion as Q, Transform, Vector3 as V};
    use crate::msgs::Header;

    fn tf(parent: &str, child: &str, x: f64) -> TransformStamped {
        TransformStamped {
            header: Header {
                frame_id: parent.into(),
                ..Default::default()
            },
            child_frame_id: child.into(),
            transform: Transform {
                translation: V { x, y: 0.0, z: 0.0 },
                rotation: Q::default(),
            },
        }
    }

    #[test]
    fn chains_compose_from_the_frame_up_to_the_base() {
        let mut t = StaticTree::default();
        t.insert(&tf("base_link", "camera_link", 0.5)).unwrap();
        t.insert(&tf("camera_link", "camera_optical", 0.25))
            .unwrap();
        // Re-sent by a restarted publisher: an update, not a second parent.
        t.insert(&tf("camera_link", "camera_optical", 0.125))
            .unwrap();
        let c = t.chain("base_link", "camera_optical").unwrap();
        assert!((c.translation.x - 0.625).abs() < 1e-12);
        assert_eq!(
            t.chain("camera_optical", "camera_optical").unwrap(),
            Isometry3::identity()
        );
        let e = t.chain("odom", "camera_optical").unwrap_err();
        assert!(e.to_string().contains("\"base_link\""), "{e}");
    }

    #[test]
    fn loops_and_second_parents_are_refused_naming_the_frames() {
        let mut t = StaticTree::default();
        t.insert(&tf("a", "b", 1.0)).unwrap();
        t.insert(&tf("b", "c", 1.0)).unwrap();
        let e = t.insert(&tf("c", "a", 1.0)).unwrap_err();
        assert!(matches!(e, TreeError::Loop { .. }), "{e}");
        assert!(e.to_string().contains("a -> c -> b -> a"), "{e}");
        let e = t.insert(&tf("x", "c", 1.0)).unwrap_err();
        assert!(
            e.to_string().contains("\"c\" already has parent \"b\""),
            "{e}"
        );
        assert!(t.insert(&tf("a", "a", 1.0)).is_err());
        assert!(t.insert(&tf("", "q", 1.0)).is_err());
        let mut bad = tf("a", "q", 1.0);
        bad.transform.rotation.w = 0.0;
        assert!(matches!(t.insert(&bad), Err(TreeError::NotFinite { .. })));
        // The tree is as it was.
        assert_eq!(t.len(), 2);
        assert!((t.chain("a", "c").unwrap().translation.x - 2.0).abs() < 1e-12);
    }
}
