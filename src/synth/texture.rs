//! Procedural solid textures: hashed value noise plus a checker, so that every surface has
//! matchable detail at several scales (flat colours would make correspondence ill-posed).
//! Everything is a pure function of the point and the parameters: the renderer stays
//! deterministic whatever order rayon visits pixels in.

use nalgebra::Vector3;

/// A texture: two colours mixed by a pattern of noise and checks.
#[derive(Debug, Clone, PartialEq)]
pub struct Texture {
    pub color_a: [f64; 3],
    pub color_b: [f64; 3],
    /// Spatial frequency of the noise (cycles per unit of the texture coordinates).
    pub noise_freq: f64,
    /// Size of a checker cell, texture units.
    pub checker: f64,
    /// Seed of the noise lattice.
    pub salt: u32,
}

fn hash3(x: i64, y: i64, z: i64, salt: u32) -> f64 {
    // A 64-bit integer mix (splitmix-style finaliser) of the lattice coordinates.
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9)
        ^ (salt as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93);
    h ^= h >> 30;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 27;
    h = h.wrapping_mul(0x94D0_49BB_1331_11EB);
    h ^= h >> 31;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smoothly interpolated lattice noise in [0, 1].
pub fn value_noise(p: &Vector3<f64>, salt: u32) -> f64 {
    let f = p.map(f64::floor);
    let r = p - f;
    let s = r.map(|x| x * x * (3.0 - 2.0 * x));
    let (ix, iy, iz) = (f.x as i64, f.y as i64, f.z as i64);
    let mut acc = 0.0;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let w = (if dx == 1 { s.x } else { 1.0 - s.x })
                    * (if dy == 1 { s.y } else { 1.0 - s.y })
                    * (if dz == 1 { s.z } else { 1.0 - s.z });
                acc += w * hash3(ix + dx, iy + dy, iz + dz, salt);
            }
        }
    }
    acc
}

impl Texture {
    /// Albedo in [0, 1] at texture coordinates `p`.
    pub fn albedo(&self, p: &Vector3<f64>) -> [f64; 3] {
        let q = p * self.noise_freq;
        let n = 0.55 * value_noise(&q, self.salt)
            + 0.3 * value_noise(&(q * 2.7), self.salt ^ 0x55)
            + 0.15 * value_noise(&(q * 7.3), self.salt ^ 0xAA);
        let c = (p / self.checker).map(f64::floor);
        let checker = ((c.x + c.y + c.z) as i64).rem_euclid(2) as f64;
        let m = (0.65 * n + 0.35 * checker).clamp(0.0, 1.0);
        [0, 1, 2].map(|i| self.color_a[i] * (1.0 - m) + self.color_b[i] * m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_continuous_and_varied() {
        let mut lo = f64::MAX;
        let mut hi = f64::MIN;
        for i in 0..400 {
            let p = Vector3::new(i as f64 * 0.173, i as f64 * 0.071, -(i as f64) * 0.05);
            let v = value_noise(&p, 7);
            assert!((0.0..=1.0).contains(&v));
            lo = lo.min(v);
            hi = hi.max(v);
            let near = value_noise(&(p + Vector3::new(1e-6, 0.0, 0.0)), 7);
            assert!((v - near).abs() < 1e-4);
        }
        assert!(hi - lo > 0.5, "noise too flat: {lo}..{hi}");
        assert_ne!(
            value_noise(&Vector3::new(0.5, 0.5, 0.5), 1),
            value_noise(&Vector3::new(0.5, 0.5, 0.5), 2)
        );
    }
}
