//! Scene description and analytic ray casting.
//!
//! World axes follow OpenCV's camera axes (x right, y **down**, z forward) so that an
//! identity-rotation camera looks along +z with the floor below it (`y = floor_y > 0`).
//! Every dynamic object is a canonical shape (unit sphere or the cube `[-1, 1]^3`) mapped to the
//! world by `X(t) = c(t) + R(t) (a(t) ⊙ p)`: `c` a smooth path, `R` a spin, `a(t)` the semi-axes.
//! Rigid objects keep `a` constant; non-rigid ones let it pulse per axis (squash and stretch).
//! A surface point is identified by its canonical coordinates `p`, so its position at any other
//! time is exact: that is where motion maps and 3D tracks come from.

use super::texture::Texture;
use nalgebra::{Isometry3, Matrix3, Rotation3, Unit, UnitQuaternion, Vector3};

/// Canonical shape of an object.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Shape {
    Ellipsoid,
    Cuboid,
}

/// A moving object. Time is in frames (frame `k` is at `t = k`).
#[derive(Debug, Clone)]
pub struct Object {
    pub shape: Shape,
    /// Semi-axes at rest.
    pub half: Vector3<f64>,
    /// Relative per-axis pulse amplitude; zero for a rigid object.
    pub pulse: Vector3<f64>,
    pub pulse_freq: f64,
    pub pulse_phase: f64,
    pub center0: Vector3<f64>,
    /// Linear velocity, metres per frame.
    pub velocity: Vector3<f64>,
    /// Sinusoidal sway added to the linear path.
    pub sway: Vector3<f64>,
    pub sway_freq: f64,
    pub sway_phase: f64,
    pub rot0: Rotation3<f64>,
    pub spin_axis: Unit<Vector3<f64>>,
    /// Radians per frame.
    pub spin_rate: f64,
    pub texture: Texture,
}

impl Object {
    /// Whether the shape deforms (non-rigid).
    pub fn is_rigid(&self) -> bool {
        self.pulse == Vector3::zeros()
    }

    pub fn center(&self, t: f64) -> Vector3<f64> {
        self.center0 + self.velocity * t + self.sway * (self.sway_freq * t + self.sway_phase).sin()
    }

    pub fn rotation(&self, t: f64) -> Rotation3<f64> {
        Rotation3::from_axis_angle(&self.spin_axis, self.spin_rate * t) * self.rot0
    }

    pub fn semi_axes(&self, t: f64) -> Vector3<f64> {
        let s = (self.pulse_freq * t + self.pulse_phase).sin();
        self.half
            .component_mul(&(Vector3::repeat(1.0) + self.pulse * s))
    }

    /// World position at time `t` of the canonical point `p`.
    pub fn world(&self, p: &Vector3<f64>, t: f64) -> Vector3<f64> {
        self.center(t) + self.rotation(t) * self.semi_axes(t).component_mul(p)
    }

    /// First intersection with `t_ray > t_min` of the ray `o + t d` at time `t`: the ray
    /// parameter, the canonical point and the world normal (unit, unoriented).
    pub fn intersect(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        t: f64,
        t_min: f64,
    ) -> Option<(f64, Vector3<f64>, Vector3<f64>)> {
        let rot = self.rotation(t);
        let a = self.semi_axes(t);
        let rt = rot.inverse();
        // The affine map to canonical space keeps the ray parameter.
        let oc = (rt * (o - self.center(t))).component_div(&a);
        let dc = (rt * d).component_div(&a);
        let (tr, normal_c) = match self.shape {
            Shape::Ellipsoid => {
                let qa = dc.norm_squared();
                let qb = 2.0 * oc.dot(&dc);
                let qc = oc.norm_squared() - 1.0;
                let disc = qb * qb - 4.0 * qa * qc;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                let t0 = (-qb - sq) / (2.0 * qa);
                let t1 = (-qb + sq) / (2.0 * qa);
                let tr = if t0 > t_min {
                    t0
                } else if t1 > t_min {
                    t1
                } else {
                    return None;
                };
                (tr, oc + dc * tr)
            }
            Shape::Cuboid => {
                let mut t_near = f64::NEG_INFINITY;
                let mut t_far = f64::INFINITY;
                let (mut ax_near, mut ax_far) = (0usize, 0usize);
                for i in 0..3 {
                    if dc[i].abs() < 1e-15 {
                        if oc[i].abs() > 1.0 {
                            return None;
                        }
                        continue;
                    }
                    let mut ta = (-1.0 - oc[i]) / dc[i];
                    let mut tb = (1.0 - oc[i]) / dc[i];
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                    }
                    if ta > t_near {
                        t_near = ta;
                        ax_near = i;
                    }
                    if tb < t_far {
                        t_far = tb;
                        ax_far = i;
                    }
                }
                if t_near > t_far {
                    return None;
                }
                let (tr, ax) = if t_near > t_min {
                    (t_near, ax_near)
                } else if t_far > t_min {
                    (t_far, ax_far)
                } else {
                    return None;
                };
                let p = oc + dc * tr;
                let mut n = Vector3::zeros();
                n[ax] = p[ax].signum();
                (tr, n)
            }
        };
        let p = oc + dc * tr;
        // Normals transform with the inverse transpose of `R diag(a)`: `R (n / a)`.
        let n = (rot * normal_c.component_div(&a)).normalize();
        Some((tr, p, n))
    }
}

/// The static environment: the inside of an axis-aligned room (floor, ceiling, four walls),
/// each face with its own texture. Rays from inside always hit it, so every pixel has depth.
#[derive(Debug, Clone)]
pub struct Room {
    pub min: Vector3<f64>,
    pub max: Vector3<f64>,
    /// One texture per face: -x, +x, -y (ceiling), +y (floor), -z, +z.
    pub textures: [Texture; 6],
}

impl Room {
    /// Exit distance of a ray starting inside the room and the face index it leaves through.
    pub fn intersect(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<(f64, usize)> {
        let mut best = (f64::INFINITY, 0usize);
        for i in 0..3 {
            let (t, face) = if d[i] > 0.0 {
                ((self.max[i] - o[i]) / d[i], 2 * i + 1)
            } else if d[i] < 0.0 {
                ((self.min[i] - o[i]) / d[i], 2 * i)
            } else {
                continue;
            };
            if t > 0.0 && t < best.0 {
                best = (t, face);
            }
        }
        best.0.is_finite().then_some(best)
    }

    /// Inward unit normal of a face.
    pub fn normal(face: usize) -> Vector3<f64> {
        let mut n = Vector3::zeros();
        n[face / 2] = if face.is_multiple_of(2) { 1.0 } else { -1.0 };
        n
    }
}

/// A camera path: look-at from a smoothly moving centre towards a smoothly moving target,
/// plus a small seeded per-frame jitter of position and orientation.
#[derive(Debug, Clone)]
pub struct CameraPath {
    /// World-from-camera centres and rotations, one per frame (jitter included).
    pub centers: Vec<Vector3<f64>>,
    pub rotations: Vec<Rotation3<f64>>,
}

impl CameraPath {
    /// Camera-from-world extrinsic of frame `k` (OpenCV): `R = R_wc^T`, `t = -R C`. The path's
    /// rotations are exact, so the isometry holds them without projection.
    pub fn extrinsic(&self, k: usize) -> Isometry3<f64> {
        let r = self.rotations[k].inverse();
        let t = -(r * self.centers[k]);
        Isometry3::from_parts(t.into(), UnitQuaternion::from_rotation_matrix(&r))
    }
}

/// World-from-camera rotation of a camera at `from` looking at `to` with a roll angle; columns
/// are the camera's x (right), y (down), z (forward) axes in world coordinates.
pub fn look_at(from: &Vector3<f64>, to: &Vector3<f64>, roll: f64) -> Rotation3<f64> {
    let z = (to - from).normalize();
    let down = Vector3::new(0.0, 1.0, 0.0);
    let x = down.cross(&z).normalize();
    let y = z.cross(&x);
    let base = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    base * Rotation3::from_axis_angle(&Vector3::z_axis(), roll)
}

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SurfaceRef {
    /// The room, at a fixed world point (static).
    Room { face: usize, point: Vector3<f64> },
    /// Object `index` (0-based) at canonical coordinates `local`.
    Object { index: usize, local: Vector3<f64> },
}

/// A ray hit: distance along the (unnormalised) ray, the surface and its unit normal.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f64,
    pub surface: SurfaceRef,
    pub normal: Vector3<f64>,
}

/// The full scene.
#[derive(Debug, Clone)]
pub struct Scene {
    pub room: Room,
    pub objects: Vec<Object>,
    pub camera: CameraPath,
    /// Shared intrinsics (principal point at the image centre, as VGGT assumes).
    pub intrinsics: Matrix3<f64>,
    pub width: usize,
    pub height: usize,
    /// Direction *towards* the light (unit).
    pub light: Vector3<f64>,
}

impl Scene {
    pub fn frames(&self) -> usize {
        self.camera.centers.len()
    }

    /// Nearest hit at time `t` of the ray `o + s d`, `s > 0`.
    pub fn cast(&self, o: &Vector3<f64>, d: &Vector3<f64>, t: f64) -> Option<Hit> {
        let mut best = self.room.intersect(o, d).map(|(s, face)| Hit {
            t: s,
            surface: SurfaceRef::Room {
                face,
                point: o + d * s,
            },
            normal: Room::normal(face),
        });
        for (index, obj) in self.objects.iter().enumerate() {
            if let Some((s, local, normal)) = obj.intersect(o, d, t, 1e-9) {
                if best.as_ref().is_none_or(|b| s < b.t) {
                    best = Some(Hit {
                        t: s,
                        surface: SurfaceRef::Object { index, local },
                        normal,
                    });
                }
            }
        }
        best
    }

    /// World position at time `t` of a surface point.
    pub fn position(&self, s: &SurfaceRef, t: f64) -> Vector3<f64> {
        match s {
            SurfaceRef::Room { point, .. } => *point,
            SurfaceRef::Object { index, local } => self.objects[*index].world(local, t),
        }
    }

    /// Albedo of a surface point (textures live in world coordinates for the room and in
    /// canonical coordinates for objects, so they move and deform with the surface).
    pub fn albedo(&self, s: &SurfaceRef) -> [f64; 3] {
        match s {
            SurfaceRef::Room { face, point } => self.room.textures[*face].albedo(point),
            SurfaceRef::Object { index, local } => self.objects[*index].texture.albedo(local),
        }
    }

    /// Object id as stored in the ground truth: 0 for the room, `index + 1` for objects.
    pub fn object_id(s: &SurfaceRef) -> u8 {
        match s {
            SurfaceRef::Room { .. } => 0,
            SurfaceRef::Object { index, .. } => (*index + 1) as u8,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tex() -> Texture {
        Texture {
            color_a: [0.2; 3],
            color_b: [0.8; 3],
            noise_freq: 2.0,
            checker: 0.5,
            salt: 1,
        }
    }

    fn object(shape: Shape) -> Object {
        Object {
            shape,
            half: Vector3::new(1.0, 0.5, 2.0),
            pulse: Vector3::zeros(),
            pulse_freq: 0.0,
            pulse_phase: 0.0,
            center0: Vector3::new(0.0, 0.0, 5.0),
            velocity: Vector3::zeros(),
            sway: Vector3::zeros(),
            sway_freq: 0.0,
            sway_phase: 0.0,
            rot0: Rotation3::identity(),
            spin_axis: Vector3::y_axis(),
            spin_rate: 0.0,
            texture: tex(),
        }
    }

    #[test]
    fn ellipsoid_and_cuboid_hits_by_hand() {
        let o = Vector3::zeros();
        let d = Vector3::new(0.0, 0.0, 1.0);
        // Semi-axis 2 along z, centre at z = 5: the front surface is at z = 3.
        for shape in [Shape::Ellipsoid, Shape::Cuboid] {
            let (t, p, n) = object(shape).intersect(&o, &d, 0.0, 1e-9).unwrap();
            assert!((t - 3.0).abs() < 1e-12, "{shape:?}");
            assert!((p - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
            assert!((n - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
        }
        // A ray that passes beside the ellipsoid misses it but hits the cuboid's corner region.
        let d2 = Vector3::new(0.19, 0.09, 1.0);
        assert!(object(Shape::Ellipsoid)
            .intersect(&o, &d2, 0.0, 1e-9)
            .is_none());
        assert!(object(Shape::Cuboid)
            .intersect(&o, &d2, 0.0, 1e-9)
            .is_some());
    }

    #[test]
    fn hit_point_maps_back_to_the_world_point() {
        let mut obj = object(Shape::Ellipsoid);
        obj.spin_rate = 0.3;
        obj.pulse = Vector3::new(0.2, 0.0, -0.1);
        obj.pulse_freq = 0.7;
        obj.velocity = Vector3::new(0.1, 0.0, 0.05);
        let o = Vector3::new(0.1, -0.2, 0.0);
        let d = Vector3::new(0.05, 0.02, 1.0);
        for t in [0.0, 1.0, 2.5] {
            let (s, p, _) = obj.intersect(&o, &d, t, 1e-9).unwrap();
            assert!((obj.world(&p, t) - (o + d * s)).norm() < 1e-9);
            assert!((p.norm() - 1.0).abs() < 1e-9);
        }
        assert!(!obj.is_rigid());
    }

    #[test]
    fn room_exit_and_camera_axes() {
        let room = Room {
            min: Vector3::new(-1.0, -1.0, -1.0),
            max: Vector3::new(2.0, 1.0, 4.0),
            textures: std::array::from_fn(|_| tex()),
        };
        let (t, face) = room
            .intersect(&Vector3::zeros(), &Vector3::new(0.0, 0.0, 1.0))
            .unwrap();
        assert_eq!((t, face), (4.0, 5));
        let (t, face) = room
            .intersect(&Vector3::zeros(), &Vector3::new(0.0, 1.0, 0.0))
            .unwrap();
        assert_eq!((t, face), (1.0, 3));
        let r = look_at(&Vector3::zeros(), &Vector3::new(0.0, 0.0, 3.0), 0.0);
        assert!((r.matrix() - Matrix3::identity()).norm() < 1e-12);
    }
}
