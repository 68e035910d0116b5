//! Seeded procedural scene generation. Everything random is drawn here, in a fixed order, from
//! one ChaCha8 stream seeded by the user's seed, so a seed names one scene on every machine.

use super::scene::{look_at, CameraPath, Object, Room, Scene, Shape};
use super::texture::Texture;
use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Scene families.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// 3 to 6 objects, at least one non-rigid, one leaving the view; moving camera.
    Default,
    /// 6 to 8 faster objects: more occlusion.
    Busy,
    /// Objects frozen in place; only the camera moves (the static baseline is exact here).
    Frozen,
}

impl Preset {
    pub fn name(self) -> &'static str {
        match self {
            Preset::Default => "default",
            Preset::Busy => "busy",
            Preset::Frozen => "frozen",
        }
    }
}

/// What to render.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SynthConfig {
    pub seed: u64,
    pub frames: usize,
    pub width: usize,
    pub height: usize,
    pub preset: Preset,
    /// Horizontal field of view, degrees.
    pub fov_x_deg: f64,
}

impl Default for SynthConfig {
    /// 8 frames of 224x168 (both multiples of the model's 14-pixel patch).
    fn default() -> Self {
        Self {
            seed: 0,
            frames: 8,
            width: 224,
            height: 168,
            preset: Preset::Default,
            fov_x_deg: 65.0,
        }
    }
}

fn texture(rng: &mut ChaCha8Rng, scale: f64) -> Texture {
    let color = |rng: &mut ChaCha8Rng| -> [f64; 3] { [0, 1, 2].map(|_| rng.gen_range(0.05..0.95)) };
    let color_a = color(rng);
    let mut color_b = color(rng);
    // Keep the two colours apart so the pattern has contrast.
    if (0..3).map(|i| (color_a[i] - color_b[i]).abs()).sum::<f64>() < 0.6 {
        color_b = color_a.map(|c| 1.0 - c);
    }
    Texture {
        color_a,
        color_b,
        noise_freq: rng.gen_range(2.0..5.0) / scale,
        checker: rng.gen_range(0.3..0.8) * scale,
        salt: rng.gen(),
    }
}

fn unit(rng: &mut ChaCha8Rng) -> Unit<Vector3<f64>> {
    loop {
        let v = Vector3::new(
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
        );
        let n = v.norm();
        if n > 0.1 && n <= 1.0 {
            return Unit::new_normalize(v);
        }
    }
}

fn sign(rng: &mut ChaCha8Rng) -> f64 {
    if rng.gen_bool(0.5) {
        1.0
    } else {
        -1.0
    }
}

/// Builds the scene of a configuration. Errors on an empty or absurd size.
pub fn build_scene(cfg: &SynthConfig) -> anyhow::Result<Scene> {
    anyhow::ensure!(cfg.frames >= 1, "frames must be at least 1");
    anyhow::ensure!(
        cfg.width >= 2 && cfg.height >= 2 && cfg.width * cfg.height <= 1 << 26,
        "image size {}x{} is out of range",
        cfg.width,
        cfg.height
    );
    anyhow::ensure!(
        cfg.fov_x_deg > 1.0 && cfg.fov_x_deg < 170.0,
        "field of view {} is out of range",
        cfg.fov_x_deg
    );
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let room = Room {
        min: Vector3::new(
            -rng.gen_range(3.5..5.0),
            -rng.gen_range(2.4..3.2),
            -rng.gen_range(2.5..3.5),
        ),
        max: Vector3::new(
            rng.gen_range(3.5..5.0),
            rng.gen_range(1.3..1.6),
            rng.gen_range(7.5..10.0),
        ),
        textures: std::array::from_fn(|_| texture(&mut rng, 1.0)),
    };

    // Camera: smooth drift and sway of the centre, a swaying look-at target, a little roll,
    // then per-frame jitter (hand-held feel). Time unit = one frame.
    let c0 = Vector3::new(
        rng.gen_range(-0.5..0.5),
        rng.gen_range(-0.4..0.0),
        rng.gen_range(-0.5..0.3),
    );
    let drift = Vector3::new(
        rng.gen_range(-0.08..0.08),
        rng.gen_range(-0.02..0.02),
        rng.gen_range(-0.03..0.06),
    );
    let sway = Vector3::new(rng.gen_range(0.1..0.3), rng.gen_range(0.02..0.1), 0.1);
    let (w_c, ph_c) = (
        rng.gen_range(0.2..0.5),
        rng.gen_range(0.0..std::f64::consts::TAU),
    );
    let target0 = Vector3::new(rng.gen_range(-0.5..0.5), rng.gen_range(-0.2..0.3), 4.5);
    let target_sway = Vector3::new(rng.gen_range(0.3..0.8), rng.gen_range(0.05..0.2), 0.0);
    let (w_t, ph_t) = (
        rng.gen_range(0.15..0.4),
        rng.gen_range(0.0..std::f64::consts::TAU),
    );
    let roll_amp = rng.gen_range(0.0..0.06);
    let mut centers = Vec::with_capacity(cfg.frames);
    let mut rotations = Vec::with_capacity(cfg.frames);
    for k in 0..cfg.frames {
        let t = k as f64;
        let jitter_c = Vector3::new(
            rng.gen_range(-0.01..0.01),
            rng.gen_range(-0.01..0.01),
            rng.gen_range(-0.01..0.01),
        );
        let jitter_axis = unit(&mut rng);
        let jitter_angle = rng.gen_range(-0.006..0.006);
        let s = (w_c * t + ph_c).sin();
        let c = c0
            + drift * t
            + Vector3::new(sway.x * s, sway.y * (1.3 * w_c * t).sin(), sway.z * s)
            + jitter_c;
        // Long sequences would drift out of the room: keep the centre 0.3 m inside the walls
        // (rays are cast from inside the room only).
        let c = Vector3::from_fn(|i, _| c[i].clamp(room.min[i] + 0.3, room.max[i] - 0.3));
        let target = target0 + target_sway * (w_t * t + ph_t).sin();
        let r = look_at(&c, &target, roll_amp * (0.5 * t).sin());
        centers.push(c);
        rotations.push(Rotation3::from_axis_angle(&jitter_axis, jitter_angle) * r);
    }

    let count = match cfg.preset {
        Preset::Default | Preset::Frozen => rng.gen_range(3..=6),
        Preset::Busy => rng.gen_range(6..=8),
    };
    let speed = if cfg.preset == Preset::Busy { 1.5 } else { 1.0 };
    let floor = room.max.y;
    let mut objects = Vec::with_capacity(count);
    for i in 0..count {
        let shape = if rng.gen_bool(0.5) {
            Shape::Ellipsoid
        } else {
            Shape::Cuboid
        };
        let half = Vector3::new(
            rng.gen_range(0.3..0.7),
            rng.gen_range(0.3..0.7),
            rng.gen_range(0.3..0.7),
        );
        // Object 0 always deforms; about a third of the others do too.
        let non_rigid = i == 0 || rng.gen_bool(0.35);
        let pulse = if non_rigid {
            Vector3::new(
                sign(&mut rng) * rng.gen_range(0.15..0.35),
                sign(&mut rng) * rng.gen_range(0.15..0.35),
                sign(&mut rng) * rng.gen_range(0.0..0.2),
            )
        } else {
            Vector3::zeros()
        };
        let mut center0 = Vector3::new(
            rng.gen_range(-1.8..1.8),
            rng.gen_range(-1.0..(floor - 0.8)),
            rng.gen_range(2.5..6.0),
        );
        let mut velocity = Vector3::new(
            sign(&mut rng) * rng.gen_range(0.08..0.22),
            rng.gen_range(-0.03..0.03),
            rng.gen_range(-0.08..0.08),
        ) * speed;
        // Object 1 starts near an edge and heads out of the view.
        if i == 1 {
            let side = sign(&mut rng);
            center0.x = side * rng.gen_range(1.2..1.7);
            center0.z = rng.gen_range(3.0..4.5);
            velocity.x = side * rng.gen_range(0.25..0.35) * speed;
        }
        let sway = Vector3::new(
            rng.gen_range(0.0..0.25),
            rng.gen_range(0.0..0.15),
            rng.gen_range(0.0..0.2),
        );
        let sway_freq = rng.gen_range(0.3..0.9);
        let sway_phase = rng.gen_range(0.0..std::f64::consts::TAU);
        let rot0 =
            Rotation3::from_axis_angle(&unit(&mut rng), rng.gen_range(0.0..std::f64::consts::PI));
        let spin_axis = unit(&mut rng);
        let spin_rate = sign(&mut rng) * rng.gen_range(0.05..0.2) * speed;
        let pulse_freq = rng.gen_range(0.4..0.9);
        let pulse_phase = rng.gen_range(0.0..std::f64::consts::TAU);
        let tex = texture(&mut rng, half.mean());
        let mut obj = Object {
            shape,
            half,
            pulse,
            pulse_freq,
            pulse_phase,
            center0,
            velocity,
            sway,
            sway_freq,
            sway_phase,
            rot0,
            spin_axis,
            spin_rate,
            texture: tex,
        };
        if cfg.preset == Preset::Frozen {
            obj.velocity = Vector3::zeros();
            obj.sway = Vector3::zeros();
            obj.spin_rate = 0.0;
            obj.pulse = Vector3::zeros();
        }
        objects.push(obj);
    }

    let (w, h) = (cfg.width as f64, cfg.height as f64);
    let f = (w / 2.0) / (cfg.fov_x_deg.to_radians() / 2.0).tan();
    let intrinsics = Matrix3::new(f, 0.0, w / 2.0, 0.0, f, h / 2.0, 0.0, 0.0, 1.0);
    let light = Vector3::new(
        rng.gen_range(-0.6..0.6),
        -rng.gen_range(0.6..1.0),
        -rng.gen_range(0.2..0.8),
    )
    .normalize();
    Ok(Scene {
        room,
        objects,
        camera: CameraPath { centers, rotations },
        intrinsics,
        width: cfg.width,
        height: cfg.height,
        light,
    })
}
