//! The lens distortion models of `sensor_msgs/CameraInfo`, as OpenCV defines them (image_proc
//! and image_geometry undistort with OpenCV, so a calibration means the same thing here).
//!
//! - `plumb_bob`: D = (k1, k2, p1, p2, k3), radial and tangential.
//! - `rational_polynomial`: D = (k1, k2, p1, p2, k3, k4, k5, k6), the radial term a ratio.
//! - `equidistant`: D = (k1, k2, k3, k4), OpenCV's fisheye model on the angle θ from the axis.
//!
//! Coefficients that are all zero (or none at all) are no distortion under any model, so such a
//! CameraInfo is accepted whatever its model name. Otherwise the model must be one of the three
//! and D must have exactly its number of coefficients, all finite.

/// `sensor_msgs::distortion_models` names.
pub const PLUMB_BOB: &str = "plumb_bob";
pub const RATIONAL_POLYNOMIAL: &str = "rational_polynomial";
pub const EQUIDISTANT: &str = "equidistant";

/// A distortion model with its coefficients.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Distortion {
    /// Every coefficient zero (or D empty).
    None,
    /// `plumb_bob` and `rational_polynomial`: (k1, k2, p1, p2, k3, k4, k5, k6); plumb_bob has
    /// k4 = k5 = k6 = 0, which makes the two formulas the same.
    Polynomial([f64; 8]),
    /// `equidistant`: (k1, k2, k3, k4).
    Equidistant([f64; 4]),
}

/// Why a CameraInfo's distortion cannot be used; each names the offending value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DistortionError {
    #[error(
        "unknown distortion model {0:?} with non-zero coefficients (supported: plumb_bob, \
         rational_polynomial, equidistant)"
    )]
    UnknownModel(String),
    #[error("distortion model {model} takes {expected} coefficients, D has {got}: {d:?}")]
    Count {
        model: String,
        expected: usize,
        got: usize,
        d: Vec<f64>,
    },
    #[error("distortion coefficients D = {0:?} are not finite")]
    NotFinite(Vec<f64>),
}

impl DistortionError {
    /// The stable drop-counter key.
    pub fn cause(&self) -> &'static str {
        match self {
            DistortionError::UnknownModel(_) => "unknown distortion model",
            DistortionError::Count { .. } => "wrong distortion coefficient count",
            DistortionError::NotFinite(_) => "distortion coefficients not finite",
        }
    }
}

impl Distortion {
    /// The distortion a CameraInfo's `distortion_model` and `d` describe.
    pub fn from_camera_info(model: &str, d: &[f64]) -> Result<Self, DistortionError> {
        if d.iter().any(|v| !v.is_finite()) {
            return Err(DistortionError::NotFinite(d.to_vec()));
        }
        if d.iter().all(|v| *v == 0.0) {
            return Ok(Distortion::None);
        }
        let expected = match model {
            PLUMB_BOB => 5,
            RATIONAL_POLYNOMIAL => 8,
            EQUIDISTANT => 4,
            other => return Err(DistortionError::UnknownModel(other.to_string())),
        };
        if d.len() != expected {
            return Err(DistortionError::Count {
                model: model.to_string(),
                expected,
                got: d.len(),
                d: d.to_vec(),
            });
        }
        Ok(if model == EQUIDISTANT {
            Distortion::Equidistant([d[0], d[1], d[2], d[3]])
        } else {
            let mut k = [0.0; 8];
            k[..d.len()].copy_from_slice(d);
            Distortion::Polynomial(k)
        })
    }

    /// Whether the model changes any point.
    pub fn is_none(&self) -> bool {
        matches!(self, Distortion::None)
    }

    /// The distorted normalized image coordinates of the ray `(x, y, 1)` (what the lens makes
    /// of the undistorted point `(x, y)`), as OpenCV's `projectPoints` and
    /// `fisheye::projectPoints` compute them.
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        match *self {
            Distortion::None => (x, y),
            Distortion::Polynomial([k1, k2, p1, p2, k3, k4, k5, k6]) => {
                let r2 = x * x + y * y;
                let r4 = r2 * r2;
                let r6 = r4 * r2;
                let radial =
                    (1.0 + k1 * r2 + k2 * r4 + k3 * r6) / (1.0 + k4 * r2 + k5 * r4 + k6 * r6);
                (
                    x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                    y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
                )
            }
            Distortion::Equidistant([k1, k2, k3, k4]) => {
                let r = (x * x + y * y).sqrt();
                let theta = r.atan();
                let t2 = theta * theta;
                let theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))));
                let scale = if r == 0.0 { 1.0 } else { theta_d / r };
                (x * scale, y * scale)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn models_parse_with_their_counts() {
        let pb = Distortion::from_camera_info(PLUMB_BOB, &[0.1, -0.2, 0.001, 0.002, 0.03]);
        assert_eq!(
            pb.unwrap(),
            Distortion::Polynomial([0.1, -0.2, 0.001, 0.002, 0.03, 0.0, 0.0, 0.0])
        );
        let rp = Distortion::from_camera_info(RATIONAL_POLYNOMIAL, &[0.1; 8]).unwrap();
        assert_eq!(rp, Distortion::Polynomial([0.1; 8]));
        let eq = Distortion::from_camera_info(EQUIDISTANT, &[0.1, 0.2, 0.3, 0.4]).unwrap();
        assert_eq!(eq, Distortion::Equidistant([0.1, 0.2, 0.3, 0.4]));
        // Zero coefficients are no distortion, whatever the model says.
        for (model, d) in [("", vec![]), ("pinhole", vec![0.0; 3]), (PLUMB_BOB, vec![])] {
            assert!(Distortion::from_camera_info(model, &d).unwrap().is_none());
        }
    }

    #[test]
    fn bad_coefficients_name_the_value() {
        let e = Distortion::from_camera_info("kannala_brandt", &[0.1]).unwrap_err();
        assert_eq!(e.cause(), "unknown distortion model");
        assert!(e.to_string().contains("\"kannala_brandt\""), "{e}");
        let e = Distortion::from_camera_info(PLUMB_BOB, &[0.1, 0.2, 0.0, 0.0]).unwrap_err();
        assert_eq!(e.cause(), "wrong distortion coefficient count");
        assert!(
            e.to_string().contains("takes 5") && e.to_string().contains("has 4"),
            "{e}"
        );
        let e = Distortion::from_camera_info(EQUIDISTANT, &[0.1; 8]).unwrap_err();
        assert!(e.to_string().contains("takes 4"), "{e}");
        let e = Distortion::from_camera_info(PLUMB_BOB, &[f64::NAN, 0.0, 0.0, 0.0, 0.0]);
        let e = e.unwrap_err();
        assert_eq!(e.cause(), "distortion coefficients not finite");
        assert!(e.to_string().contains("NaN"), "{e}");
    }

    #[test]
    fn distortion_matches_hand_computed_values() {
        // plumb_bob at (0.3, -0.2): r² = 0.13.
        let d = Distortion::Polynomial([0.1, 0.01, 0.001, 0.002, 0.0, 0.0, 0.0, 0.0]);
        let (x, y) = d.distort(0.3, -0.2);
        let radial = 1.0 + 0.1 * 0.13 + 0.01 * 0.13 * 0.13;
        let want_x = 0.3 * radial + 2.0 * 0.001 * 0.3 * -0.2 + 0.002 * (0.13 + 2.0 * 0.09);
        let want_y = -0.2 * radial + 0.001 * (0.13 + 2.0 * 0.04) + 2.0 * 0.002 * 0.3 * -0.2;
        assert!((x - want_x).abs() < 1e-15 && (y - want_y).abs() < 1e-15);
        // Equidistant with zero coefficients is the ideal fisheye: radius atan(r).
        let f = Distortion::Equidistant([0.0; 4]);
        let (x, y) = f.distort(3.0, 4.0);
        assert!((x.hypot(y) - 5f64.atan()).abs() < 1e-12);
        assert_eq!(f.distort(0.0, 0.0), (0.0, 0.0));
    }
}
