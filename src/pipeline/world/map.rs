//! The accumulated map: static points in odom, averaged per voxel, bounded in size (the
//! voxels first filled are dropped first, so the map follows the camera).

use crate::msgs::sensor::{PointCloud2, PointField};
use crate::msgs::{Header, Time};
use crate::pipeline::output::pack_rgb;
use nalgebra::Vector3;
use std::collections::{HashMap, VecDeque};

/// Fields of one map point, in order (all f32).
pub const MAP_FIELDS: [&str; 4] = ["x", "y", "z", "rgb"];

#[derive(Debug, Clone)]
struct Cell {
    sum: Vector3<f64>,
    rgb: [u64; 3],
    n: u64,
}

/// A voxel grid of points.
#[derive(Debug, Clone)]
pub struct VoxelMap {
    voxel: f64,
    max_points: usize,
    cells: HashMap<[i64; 3], Cell>,
    order: VecDeque<[i64; 3]>,
    last_published: Option<Time>,
}

impl VoxelMap {
    /// `voxel` > 0 in odom units; `max_points` >= 1.
    pub fn new(voxel: f64, max_points: usize) -> Self {
        VoxelMap {
            voxel: voxel.max(f64::MIN_POSITIVE),
            max_points: max_points.max(1),
            cells: HashMap::new(),
            order: VecDeque::new(),
            last_published: None,
        }
    }

    pub fn len(&self) -> usize {
        self.cells.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// Adds a point; a non-finite one is ignored.
    pub fn insert(&mut self, p: Vector3<f64>, rgb: [u8; 3]) {
        let key = p.map(|v| (v / self.voxel).floor());
        if !key.iter().all(|v| v.is_finite() && v.abs() < 1e15) {
            return;
        }
        let key = [key.x as i64, key.y as i64, key.z as i64];
        if let Some(c) = self.cells.get_mut(&key) {
            c.sum += p;
            for (s, v) in c.rgb.iter_mut().zip(rgb) {
                *s += v as u64;
            }
            c.n += 1;
            return;
        }
        while self.cells.len() >= self.max_points {
            match self.order.pop_front() {
                Some(old) => {
                    self.cells.remove(&old);
                }
                None => break,
            }
        }
        self.cells.insert(
            key,
            Cell {
                sum: p,
                rgb: rgb.map(u64::from),
                n: 1,
            },
        );
        self.order.push_back(key);
    }

    /// Whether a map stamped `stamp` is due at `rate` Hz (stamps, so a replay is the same
    /// whatever its speed); marks it published when it is.
    pub fn due(&mut self, stamp: Time, rate: f64) -> bool {
        let period = (1e9 / rate.max(1e-9)) as i64;
        let due = self
            .last_published
            .is_none_or(|t| stamp.to_nanos() - t.to_nanos() >= period || stamp < t);
        if due {
            self.last_published = Some(stamp);
        }
        due
    }

    /// The voxels' mean points as an unorganized `x y z rgb` cloud, oldest voxel first.
    pub fn cloud(&self, header: Header) -> PointCloud2 {
        let mut data = Vec::with_capacity(self.cells.len() * 16);
        for key in &self.order {
            let Some(c) = self.cells.get(key) else {
                continue;
            };
            let m = c.sum / c.n as f64;
            let rgb = c.rgb.map(|v| (v / c.n) as u8);
            for v in [m.x as f32, m.y as f32, m.z as f32, pack_rgb(rgb)] {
                data.extend_from_slice(&v.to_le_bytes());
            }
        }
        let n = (data.len() / 16) as u32;
        PointCloud2 {
            header,
            height: 1,
            width: n,
            fields: MAP_FIELDS
                .iter()
                .enumerate()
                .map(|(i, f)| PointField::f32(f, 4 * i as u32))
                .collect(),
            is_bigendian: false,
            point_step: 16,
            row_step: 16 * n,
            data,
            is_dense: true,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_average_per_voxel_and_the_oldest_voxels_go_first() {
        let mut m = VoxelMap::new(0.1, 2);
        m.insert(Vector3::new(0.01, 0.01, 0.01), [10, 0, 0]);
        m.insert(Vector3::new(0.03, 0.05, 0.07), [20, 0, 0]);
        assert_eq!(m.len(), 1);
        m.insert(Vector3::new(1.0, 0.0, 0.0), [0, 0, 0]);
        m.insert(Vector3::new(f64::NAN, 0.0, 0.0), [0, 0, 0]);
        assert_eq!(m.len(), 2);
        let c = m.cloud(Header::default());
        assert_eq!(
            (c.width, c.height, c.point_step, c.data.len()),
            (2, 1, 16, 32)
        );
        let x0 = f32::from_le_bytes(c.data[0..4].try_into().unwrap());
        assert!((x0 - 0.02).abs() < 1e-6, "{x0}");
        assert_eq!(
            f32::from_le_bytes(c.data[12..16].try_into().unwrap()),
            pack_rgb([15, 0, 0])
        );
        // A third voxel evicts the first.
        m.insert(Vector3::new(2.0, 0.0, 0.0), [0, 0, 0]);
        let c = m.cloud(Header::default());
        assert_eq!(c.width, 2);
        assert_eq!(f32::from_le_bytes(c.data[0..4].try_into().unwrap()), 1.0);
    }

    #[test]
    fn publication_follows_the_rate_in_stamp_time() {
        let mut m = VoxelMap::new(0.1, 10);
        let t = |ms: i64| Time::from_nanos(ms * 1_000_000);
        assert!(m.due(t(0), 2.0));
        assert!(!m.due(t(400), 2.0));
        assert!(m.due(t(500), 2.0));
        assert!(!m.due(t(900), 2.0));
        // A stamp going back (a replayed bag looping) publishes again.
        assert!(m.due(t(100), 2.0));
    }
}
