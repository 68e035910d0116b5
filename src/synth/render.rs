//! Per-pixel analytic ray casting (rayon over rows) and the exact ground truth derived from it.

use super::generate::{build_scene, SynthConfig};
use super::scene::{Scene, SurfaceRef};
use nalgebra::{Isometry3, Matrix3, Vector3};
use rayon::prelude::*;

/// One rendered frame, all buffers row-major over `H x W`.
#[derive(Debug, Clone)]
pub struct Frame {
    /// RGB, 3 bytes a pixel.
    pub rgb: Vec<u8>,
    /// Camera z of the hit (not the ray length), > 0 everywhere (the room is closed).
    pub depth: Vec<f32>,
    /// World point of each pixel at this frame's time.
    pub points: Vec<[f32; 3]>,
    /// 0 = static room, k = object k-1.
    pub object_id: Vec<u8>,
    /// The exact surface point of each pixel, to follow it to other times.
    pub surfaces: Vec<SurfaceRef>,
}

/// Positions of some surface points at every frame and their visibility there.
#[derive(Debug, Clone)]
pub struct Tracks {
    /// `[S][N]` world positions.
    pub positions: Vec<Vec<[f32; 3]>>,
    /// `[S][N]`: the point is in view and unoccluded in that frame.
    pub visible: Vec<Vec<bool>>,
}

/// Motion of every pixel of one frame to a query frame.
#[derive(Debug, Clone)]
pub struct MotionMap {
    /// `M_{t->q}` in world coordinates: position at `q` minus position at `t`.
    pub motion: Vec<[f32; 3]>,
    /// Whether the point is visible in frame `q`.
    pub visible: Vec<bool>,
}

/// A rendered sequence with its scene (kept so ground truth can be queried for any time).
#[derive(Debug, Clone)]
pub struct Sequence {
    pub config: SynthConfig,
    pub scene: Scene,
    pub frames: Vec<Frame>,
}

fn to3(v: &Vector3<f64>) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

/// Relative tolerance on the ray parameter when deciding that nothing lies in front of a point.
const VISIBILITY_TOL: f64 = 1e-6;

/// One shaded pixel: r, g, b, depth, world point, object id, surface.
type Pixel = (u8, u8, u8, f32, [f32; 3], u8, SurfaceRef);

impl Scene {
    /// Renders frame `k`.
    pub fn render_frame(&self, k: usize) -> Frame {
        let (w, h) = (self.width, self.height);
        let k_inv = (self.intrinsics[(0, 0)], self.intrinsics[(1, 1)]);
        let (cx, cy) = (self.intrinsics[(0, 2)], self.intrinsics[(1, 2)]);
        let rot = self.camera.rotations[k];
        let o = self.camera.centers[k];
        let t = k as f64;
        let rows: Vec<Vec<Pixel>> = (0..h)
            .into_par_iter()
            .map(|v| {
                (0..w)
                    .map(|u| {
                        // Camera-z of the ray direction is 1, so the ray parameter is the depth.
                        let dc =
                            Vector3::new((u as f64 - cx) / k_inv.0, (v as f64 - cy) / k_inv.1, 1.0);
                        let d = rot * dc;
                        match self.cast(&o, &d, t) {
                            Some(hit) => {
                                let mut n = hit.normal;
                                if n.dot(&d) > 0.0 {
                                    n = -n;
                                }
                                let albedo = self.albedo(&hit.surface);
                                let shade = 0.35 + 0.65 * n.dot(&self.light).max(0.0);
                                let c = albedo
                                    .map(|a| (a * shade * 255.0).round().clamp(0.0, 255.0) as u8);
                                let p = o + d * hit.t;
                                (
                                    c[0],
                                    c[1],
                                    c[2],
                                    hit.t as f32,
                                    to3(&p),
                                    Scene::object_id(&hit.surface),
                                    hit.surface,
                                )
                            }
                            // Unreachable from inside the closed room; kept total anyway.
                            None => (
                                0,
                                0,
                                0,
                                0.0,
                                [0.0; 3],
                                0,
                                SurfaceRef::Room {
                                    face: 0,
                                    point: Vector3::zeros(),
                                },
                            ),
                        }
                    })
                    .collect()
            })
            .collect();
        let n = w * h;
        let mut f = Frame {
            rgb: Vec::with_capacity(3 * n),
            depth: Vec::with_capacity(n),
            points: Vec::with_capacity(n),
            object_id: Vec::with_capacity(n),
            surfaces: Vec::with_capacity(n),
        };
        for (r, g, b, d, p, id, s) in rows.into_iter().flatten() {
            f.rgb.extend([r, g, b]);
            f.depth.push(d);
            f.points.push(p);
            f.object_id.push(id);
            f.surfaces.push(s);
        }
        f
    }

    /// Position at frame `q` of a surface point and whether it is visible there: it projects
    /// inside the image (to a pixel whose rounded coordinates are in range), lies in front of
    /// the camera, and the ray from camera `q` to it hits nothing closer.
    pub fn locate(&self, s: &SurfaceRef, q: usize) -> (Vector3<f64>, bool) {
        let p = self.position(s, q as f64);
        let ext = self.camera.extrinsic(q);
        let vis = match crate::geometry::project(&self.intrinsics, &ext, &p) {
            Some((u, v, _)) => {
                let inside = u >= -0.5
                    && u < self.width as f64 - 0.5
                    && v >= -0.5
                    && v < self.height as f64 - 0.5;
                inside && {
                    let o = self.camera.centers[q];
                    match self.cast(&o, &(p - o), q as f64) {
                        Some(hit) => hit.t >= 1.0 - VISIBILITY_TOL,
                        None => true,
                    }
                }
            }
            None => false,
        };
        (p, vis)
    }

    pub fn extrinsics(&self) -> Vec<Isometry3<f64>> {
        (0..self.frames())
            .map(|k| self.camera.extrinsic(k))
            .collect()
    }
}

impl Sequence {
    /// Builds and renders a configuration.
    pub fn render(cfg: &SynthConfig) -> anyhow::Result<Self> {
        let scene = build_scene(cfg)?;
        let frames = (0..cfg.frames).map(|k| scene.render_frame(k)).collect();
        Ok(Self {
            config: cfg.clone(),
            scene,
            frames,
        })
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    pub fn width(&self) -> usize {
        self.scene.width
    }

    pub fn height(&self) -> usize {
        self.scene.height
    }

    /// Camera-from-world extrinsics, OpenCV convention, one per frame.
    pub fn extrinsics(&self) -> Vec<Isometry3<f64>> {
        self.scene.extrinsics()
    }

    /// Intrinsics, one per frame (all equal).
    pub fn intrinsics(&self) -> Vec<Matrix3<f64>> {
        vec![self.scene.intrinsics; self.len()]
    }

    /// The ground-truth normalisation of docs/conventions.md#ground-truth-normalisation for this sequence (frame 0's
    /// camera as the origin, mean distance of all frames' points = 1): training targets are
    /// `norm.point`, `norm.vector` (motion), `norm.depth` and `norm.extrinsic` of the GT here.
    pub fn normalization(&self) -> anyhow::Result<crate::geometry::GtNormalization> {
        let points: Vec<[f32; 3]> = self
            .frames
            .iter()
            .flat_map(|f| f.points.iter().copied())
            .collect();
        let valid: Vec<bool> = self
            .frames
            .iter()
            .flat_map(|f| f.depth.iter().map(|d| *d > crate::geometry::DEPTH_EPS))
            .collect();
        Ok(crate::geometry::GtNormalization::fit(
            &self.extrinsics()[0],
            &points,
            &valid,
        )?)
    }

    /// `M_{t->q}` for every pixel of frame `t`, and visibility of those points in frame `q`.
    pub fn motion_map(&self, t: usize, q: usize) -> MotionMap {
        let frame = &self.frames[t];
        let out: Vec<([f32; 3], bool)> = frame
            .surfaces
            .par_iter()
            .zip(frame.points.par_iter())
            .map(|(s, p0)| {
                let (p, vis) = self.scene.locate(s, q);
                let p = to3(&p);
                ([p[0] - p0[0], p[1] - p0[1], p[2] - p0[2]], vis)
            })
            .collect();
        let (motion, visible) = out.into_iter().unzip();
        MotionMap { motion, visible }
    }

    /// Tracks of the given pixels (row-major indices) of frame `t` over the whole sequence.
    pub fn tracks(&self, t: usize, pixels: &[usize]) -> Tracks {
        let frame = &self.frames[t];
        let mut positions = Vec::with_capacity(self.len());
        let mut visible = Vec::with_capacity(self.len());
        for q in 0..self.len() {
            let (p, v): (Vec<[f32; 3]>, Vec<bool>) = pixels
                .par_iter()
                .map(|&i| {
                    let (p, vis) = self.scene.locate(&frame.surfaces[i], q);
                    (to3(&p), vis)
                })
                .unzip();
            positions.push(p);
            visible.push(v);
        }
        Tracks { positions, visible }
    }
}
