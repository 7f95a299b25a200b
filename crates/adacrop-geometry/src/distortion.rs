//! Lens distortion of a raw camera, as ROS `sensor_msgs/CameraInfo` names it (`distortion_model`
//! and `D`): distort a normalised image point, and undistort one by iteration.
//!
//! A *normalised* point is `(x, y) = (X / Z, Y / Z)` of a ray `(X, Y, Z)` in the camera frame
//! (`Z` forward); the raw pixel is `K * (x_d, y_d, 1)` of its distorted point `(x_d, y_d)`.
//! Three models, with OpenCV's formulas (`cv::projectPoints` and `cv::fisheye`):
//!
//! - `plumb_bob`, `D = [k1, k2, p1, p2, k3]` (Brown–Conrady), with `r² = x² + y²`:
//!   `x_d = x g + 2 p1 x y + p2 (r² + 2 x²)`, `y_d = y g + p1 (r² + 2 y²) + 2 p2 x y`,
//!   `g = 1 + k1 r² + k2 r⁴ + k3 r⁶`.
//! - `rational_polynomial`, `D = [k1, k2, p1, p2, k3, k4, k5, k6]` (OpenCV's rational model):
//!   as `plumb_bob` with `g = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)`.
//! - `equidistant`, `D = [k1, k2, k3, k4]` (Kannala–Brandt, OpenCV's fisheye module), with
//!   `θ = atan(r)`: `θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)`, `(x_d, y_d) = (θ_d / r) (x, y)`.
//!
//! A `D` shorter than its model's list is padded with zeros (`plumb_bob` with four
//! coefficients has `k3 = 0`); coefficients beyond the list must be zero (OpenCV's thin-prism
//! and tilt terms are not modelled). Each distortion is one-to-one only up to a radius: where
//! its radial profile stops growing (strong barrel distortion folds the periphery back) or the
//! rational denominator reaches zero. [`Distortion::max_radius`] is that radius; beyond it
//! [`Distortion::distort`] and [`Distortion::undistort`] return
//! [`DistortionError::OutsideDomain`] instead of a folded answer.

use thiserror::Error;

/// A distortion model of ROS `CameraInfo.distortion_model`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DistortionModel {
    /// `plumb_bob`: radial `k1 k2 k3` and tangential `p1 p2` (Brown–Conrady).
    PlumbBob,
    /// `rational_polynomial`: OpenCV's rational radial model `k1..k6` with tangential `p1 p2`.
    RationalPolynomial,
    /// `equidistant`: the Kannala–Brandt fisheye model `k1..k4` of OpenCV's fisheye module.
    Equidistant,
}

impl DistortionModel {
    /// Every model, in the order the docs list them.
    pub const ALL: [Self; 3] = [Self::PlumbBob, Self::RationalPolynomial, Self::Equidistant];

    /// The model of a ROS `distortion_model` name.
    ///
    /// Errors: [`DistortionError::UnknownModel`] naming it, for any other name.
    pub fn from_ros_name(name: &str) -> Result<Self, DistortionError> {
        Self::ALL
            .into_iter()
            .find(|m| m.ros_name() == name)
            .ok_or_else(|| DistortionError::UnknownModel {
                model: name.to_string(),
            })
    }

    /// The ROS name: `plumb_bob`, `rational_polynomial` or `equidistant`.
    pub fn ros_name(self) -> &'static str {
        match self {
            Self::PlumbBob => "plumb_bob",
            Self::RationalPolynomial => "rational_polynomial",
            Self::Equidistant => "equidistant",
        }
    }

    /// The names of the coefficients of `D`, in order.
    pub fn coefficient_names(self) -> &'static [&'static str] {
        match self {
            Self::PlumbBob => &["k1", "k2", "p1", "p2", "k3"],
            Self::RationalPolynomial => &["k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"],
            Self::Equidistant => &["k1", "k2", "k3", "k4"],
        }
    }
}

impl std::fmt::Display for DistortionModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.ros_name())
    }
}

/// Why a distortion could not be built, or a point not be distorted or undistorted.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum DistortionError {
    /// A `distortion_model` other than the three modelled.
    #[error(
        "unknown distortion model `{model}` (supported: plumb_bob, rational_polynomial, equidistant)"
    )]
    UnknownModel {
        /// The name found.
        model: String,
    },
    /// `D` has non-zero coefficients beyond the model's list.
    #[error(
        "{model} takes {expected} coefficients ({names}), D has {found} with non-zero ones beyond them"
    )]
    ExtraCoefficients {
        /// The model.
        model: DistortionModel,
        /// How many the model takes.
        expected: usize,
        /// Their names, space-separated.
        names: String,
        /// How many `D` has.
        found: usize,
    },
    /// A coefficient or a point coordinate is NaN or infinite.
    #[error("non-finite {what}")]
    NonFinite {
        /// What (`coefficient`, `point`).
        what: &'static str,
    },
    /// A point lies where the distortion is not one-to-one.
    #[error(
        "the point ({x:.6}, {y:.6}) lies beyond normalised radius {max_radius:.6}, where the {model} distortion stops being one-to-one"
    )]
    OutsideDomain {
        /// The model.
        model: DistortionModel,
        /// The point's x (normalised, distorted or not as given).
        x: f64,
        /// Its y.
        y: f64,
        /// The radius of the one-to-one domain, in the same (distorted or undistorted) space.
        max_radius: f64,
    },
    /// Undistortion did not converge.
    #[error("undistorting ({x:.6}, {y:.6}) with {model} did not converge")]
    NoConvergence {
        /// The model.
        model: DistortionModel,
        /// The distorted point's x.
        x: f64,
        /// Its y.
        y: f64,
    },
}

/// A distortion model with its coefficients and its one-to-one domain.
#[derive(Debug, Clone, PartialEq)]
pub struct Distortion {
    model: DistortionModel,
    /// The model's coefficients, in [`DistortionModel::coefficient_names`] order, zero-padded.
    coefficients: [f64; 8],
    /// Undistorted radius where the radial profile stops growing (infinite when it never does).
    max_radius: f64,
    /// The distorted radius there.
    max_distorted_radius: f64,
}

/// Angle steps of the scan for the end of the one-to-one domain (from 0 to nearly 90 deg).
const DOMAIN_SCAN_STEPS: usize = 4096;
/// Largest angle of the scan, radians (89.9 deg).
const DOMAIN_SCAN_MAX_ANGLE: f64 = 1.567_305;
/// Most Newton iterations of an undistortion.
const MAX_ITERATIONS: usize = 100;

impl Distortion {
    /// A distortion of `model` with `coefficients` (`D`): zero-padded to the model's count,
    /// extra coefficients must be zero.
    ///
    /// Errors: non-zero coefficients beyond the model's count, a non-finite coefficient.
    pub fn new(model: DistortionModel, coefficients: &[f64]) -> Result<Self, DistortionError> {
        let names = model.coefficient_names();
        if coefficients.iter().any(|c| !c.is_finite()) {
            return Err(DistortionError::NonFinite {
                what: "coefficient",
            });
        }
        if coefficients.iter().skip(names.len()).any(|&c| c != 0.0) {
            return Err(DistortionError::ExtraCoefficients {
                model,
                expected: names.len(),
                names: names.join(" "),
                found: coefficients.len(),
            });
        }
        let mut c = [0.0; 8];
        for (slot, value) in c.iter_mut().zip(coefficients.iter().take(names.len())) {
            *slot = *value;
        }
        let mut distortion = Self {
            model,
            coefficients: c,
            max_radius: f64::INFINITY,
            max_distorted_radius: f64::INFINITY,
        };
        distortion.max_radius = distortion.find_max_radius();
        distortion.max_distorted_radius = if distortion.max_radius.is_finite() {
            distortion.radial_profile(distortion.max_radius).0
        } else {
            f64::INFINITY
        };
        Ok(distortion)
    }

    /// The distortion of a ROS `distortion_model` name and `D`.
    ///
    /// Errors: an unknown model (naming it), and those of [`Distortion::new`].
    pub fn from_ros(model: &str, d: &[f64]) -> Result<Self, DistortionError> {
        Self::new(DistortionModel::from_ros_name(model)?, d)
    }

    /// The model.
    pub fn model(&self) -> DistortionModel {
        self.model
    }

    /// The coefficients, as many as the model takes.
    pub fn coefficients(&self) -> &[f64] {
        &self.coefficients[..self.model.coefficient_names().len()]
    }

    /// The normalised (undistorted) radius up to which the distortion is one-to-one, ignoring
    /// the tangential terms: where the radial profile stops growing, or the rational
    /// denominator reaches zero; infinite when that happens nowhere up to 89.9 deg off axis.
    pub fn max_radius(&self) -> f64 {
        self.max_radius
    }

    /// The distorted point of the normalised point `p = (x, y)` (formulas in the module docs).
    ///
    /// Errors: a non-finite coordinate; a point at or beyond [`Distortion::max_radius`].
    pub fn distort(&self, p: [f64; 2]) -> Result<[f64; 2], DistortionError> {
        if !p.iter().all(|v| v.is_finite()) {
            return Err(DistortionError::NonFinite { what: "point" });
        }
        let r = p[0].hypot(p[1]);
        if r >= self.max_radius {
            return Err(DistortionError::OutsideDomain {
                model: self.model,
                x: p[0],
                y: p[1],
                max_radius: self.max_radius,
            });
        }
        Ok(self.distort_with_jacobian(p).0)
    }

    /// The normalised point whose distorted point is `p`, by Newton's method (a safeguarded 1-D
    /// solve of the radial profile, then 2-D Newton steps with the exact Jacobian, to machine
    /// precision).
    ///
    /// Errors: a non-finite coordinate; a point beyond the distorted radius of
    /// [`Distortion::max_radius`]; no convergence (tangential terms too strong for the point).
    pub fn undistort(&self, p: [f64; 2]) -> Result<[f64; 2], DistortionError> {
        if !p.iter().all(|v| v.is_finite()) {
            return Err(DistortionError::NonFinite { what: "point" });
        }
        let rd = p[0].hypot(p[1]);
        if rd == 0.0 {
            // Every model fixes the principal point.
            return Ok([0.0, 0.0]);
        }
        if rd >= self.max_distorted_radius {
            return Err(DistortionError::OutsideDomain {
                model: self.model,
                x: p[0],
                y: p[1],
                max_radius: self.max_distorted_radius,
            });
        }
        let no_convergence = || DistortionError::NoConvergence {
            model: self.model,
            x: p[0],
            y: p[1],
        };
        // The radial profile alone (exact for the equidistant model and for p1 = p2 = 0).
        let r = self.invert_radial_profile(rd).ok_or_else(no_convergence)?;
        let mut q = [p[0] * r / rd, p[1] * r / rd];
        if self.has_tangential() {
            // Newton steps; keep the point of least residual (rounding ends the progress).
            let mut best = (f64::INFINITY, q);
            for _ in 0..MAX_ITERATIONS {
                let (d, j) = self.distort_with_jacobian(q);
                let (ex, ey) = (d[0] - p[0], d[1] - p[1]);
                let residual = ex.hypot(ey);
                if residual < best.0 {
                    best = (residual, q);
                }
                if residual <= 1e-16 * rd.max(1.0) {
                    break;
                }
                let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
                if !(det.abs() > 0.0) || !det.is_finite() {
                    return Err(no_convergence());
                }
                let dx = (j[1][1] * ex - j[0][1] * ey) / det;
                let dy = (j[0][0] * ey - j[1][0] * ex) / det;
                q = [q[0] - dx, q[1] - dy];
                if !q.iter().all(|v| v.is_finite()) {
                    return Err(no_convergence());
                }
            }
            q = best.1;
            if !(q[0].hypot(q[1]) < self.max_radius) {
                return Err(no_convergence());
            }
        }
        let d = self.distort_with_jacobian(q).0;
        if !((d[0] - p[0]).hypot(d[1] - p[1]) <= 1e-12 * rd.max(1.0)) {
            return Err(no_convergence());
        }
        Ok(q)
    }

    /// The distorted point of `p` and the Jacobian `∂(x_d, y_d) / ∂(x, y)` (row-major), with no
    /// domain check.
    pub fn distort_with_jacobian(&self, p: [f64; 2]) -> ([f64; 2], [[f64; 2]; 2]) {
        let [x, y] = p;
        let c = &self.coefficients;
        match self.model {
            DistortionModel::PlumbBob | DistortionModel::RationalPolynomial => {
                let (p1, p2) = (c[2], c[3]);
                let s = x * x + y * y;
                let (g, dg) = self.radial_gain(s);
                let xd = x * g + 2.0 * p1 * x * y + p2 * (s + 2.0 * x * x);
                let yd = y * g + p1 * (s + 2.0 * y * y) + 2.0 * p2 * x * y;
                // ∂s/∂x = 2x, ∂s/∂y = 2y.
                let jxx = g + 2.0 * x * x * dg + 2.0 * p1 * y + 6.0 * p2 * x;
                let jxy = 2.0 * x * y * dg + 2.0 * p1 * x + 2.0 * p2 * y;
                let jyy = g + 2.0 * y * y * dg + 6.0 * p1 * y + 2.0 * p2 * x;
                ([xd, yd], [[jxx, jxy], [jxy, jyy]])
            }
            DistortionModel::Equidistant => {
                let r = x.hypot(y);
                if r < 1e-12 {
                    // θ_d / r -> 1 at the axis; its derivative vanishes there.
                    return ([x, y], [[1.0, 0.0], [0.0, 1.0]]);
                }
                let theta = r.atan();
                let (td, dtd) = self.theta_profile(theta);
                let scale = td / r;
                // d(θ_d / r)/dr = (θ_d'(θ) / (1 + r²) - scale) / r.
                let dscale = (dtd / (1.0 + r * r) - scale) / r;
                let (ux, uy) = (x / r, y / r);
                let jxx = scale + x * dscale * ux;
                let jxy = x * dscale * uy;
                let jyx = y * dscale * ux;
                let jyy = scale + y * dscale * uy;
                ([x * scale, y * scale], [[jxx, jxy], [jyx, jyy]])
            }
        }
    }

    fn has_tangential(&self) -> bool {
        matches!(
            self.model,
            DistortionModel::PlumbBob | DistortionModel::RationalPolynomial
        ) && (self.coefficients[2] != 0.0 || self.coefficients[3] != 0.0)
    }

    /// The radial gain `g(s)` of the radial-tangential models at `s = r²`, and `dg/ds`.
    fn radial_gain(&self, s: f64) -> (f64, f64) {
        let c = &self.coefficients;
        let (k1, k2, k3) = (c[0], c[1], c[4]);
        let (k4, k5, k6) = (c[5], c[6], c[7]);
        let a = 1.0 + s * (k1 + s * (k2 + s * k3));
        let da = k1 + s * (2.0 * k2 + s * 3.0 * k3);
        let b = 1.0 + s * (k4 + s * (k5 + s * k6));
        let db = k4 + s * (2.0 * k5 + s * 3.0 * k6);
        (a / b, (da * b - a * db) / (b * b))
    }

    /// The rational denominator at `s = r²` (1 for the other models).
    fn denominator(&self, s: f64) -> f64 {
        let c = &self.coefficients;
        match self.model {
            DistortionModel::RationalPolynomial => 1.0 + s * (c[5] + s * (c[6] + s * c[7])),
            _ => 1.0,
        }
    }

    /// `θ_d(θ)` of the equidistant model and its derivative.
    fn theta_profile(&self, theta: f64) -> (f64, f64) {
        let c = &self.coefficients;
        let t2 = theta * theta;
        let poly = 1.0 + t2 * (c[0] + t2 * (c[1] + t2 * (c[2] + t2 * c[3])));
        let dpoly =
            1.0 + t2 * (3.0 * c[0] + t2 * (5.0 * c[1] + t2 * (7.0 * c[2] + t2 * 9.0 * c[3])));
        (theta * poly, dpoly)
    }

    /// The distorted radius of undistorted radius `r` (tangential terms left out), and its
    /// derivative in `r`.
    fn radial_profile(&self, r: f64) -> (f64, f64) {
        match self.model {
            DistortionModel::Equidistant => {
                let theta = r.atan();
                let (td, dtd) = self.theta_profile(theta);
                (td, dtd / (1.0 + r * r))
            }
            _ => {
                let s = r * r;
                let (g, dg) = self.radial_gain(s);
                (r * g, g + 2.0 * s * dg)
            }
        }
    }

    /// Whether the radial profile is still one-to-one at undistorted radius `r`.
    fn grows_at(&self, r: f64) -> bool {
        let (rho, drho) = self.radial_profile(r);
        drho > 0.0 && rho.is_finite() && self.denominator(r * r) > 0.0
    }

    /// The first radius (scanned by angle off axis, then bisected) where the profile stops
    /// growing; infinite when it grows up to [`DOMAIN_SCAN_MAX_ANGLE`].
    fn find_max_radius(&self) -> f64 {
        let mut inside = 0.0;
        for i in 1..=DOMAIN_SCAN_STEPS {
            let r = (DOMAIN_SCAN_MAX_ANGLE * i as f64 / DOMAIN_SCAN_STEPS as f64).tan();
            if !self.grows_at(r) {
                let mut outside = r;
                for _ in 0..200 {
                    let mid = 0.5 * (inside + outside);
                    if mid <= inside || mid >= outside {
                        break;
                    }
                    if self.grows_at(mid) {
                        inside = mid;
                    } else {
                        outside = mid;
                    }
                }
                return outside;
            }
            inside = r;
        }
        f64::INFINITY
    }

    /// The undistorted radius whose distorted radius is `rd` (0 < `rd` < the distorted radius
    /// of [`Distortion::max_radius`]): Newton steps kept inside a shrinking bracket.
    fn invert_radial_profile(&self, rd: f64) -> Option<f64> {
        let mut lo = 0.0;
        let mut hi = if self.max_radius.is_finite() {
            self.max_radius
        } else {
            // Grow a bracket; the profile grows without bound or up to the scan's end.
            let mut h = rd.max(1.0);
            while self.radial_profile(h).0 < rd {
                h *= 2.0;
                if !h.is_finite() {
                    return None;
                }
            }
            h
        };
        let mut r = rd.min(0.5 * (lo + hi));
        for _ in 0..MAX_ITERATIONS * 2 {
            let (rho, drho) = self.radial_profile(r);
            let e = rho - rd;
            let step = e / drho;
            if e == 0.0 || step.abs() <= 4e-16 * r {
                return Some(r);
            }
            if e > 0.0 {
                hi = r;
            } else {
                lo = r;
            }
            let newton = r - step;
            r = if newton > lo && newton < hi {
                newton
            } else {
                0.5 * (lo + hi)
            };
            if hi - lo <= 4e-16 * hi {
                return Some(r);
            }
        }
        Some(r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn grid(half: f64, n: i32) -> impl Iterator<Item = [f64; 2]> {
        (-n..=n).flat_map(move |i| {
            (-n..=n).map(move |j| {
                [
                    half * f64::from(i) / f64::from(n),
                    half * f64::from(j) / f64::from(n),
                ]
            })
        })
    }

    fn round_trip(d: &Distortion, half: f64) -> Result<f64, DistortionError> {
        let mut worst: f64 = 0.0;
        for p in grid(half, 20) {
            let q = d.undistort(d.distort(p)?)?;
            worst = worst.max((q[0] - p[0]).hypot(q[1] - p[1]));
        }
        Ok(worst)
    }

    #[test]
    fn plumb_bob_matches_a_hand_computed_point() -> Result<(), DistortionError> {
        // k1 = -0.25, k2 = 0.1, p1 = 0.001, p2 = -0.002, k3 = 0.01 at (0.3, -0.2):
        // r² = 0.13, r⁴ = 0.0169, r⁶ = 0.002197,
        // g = 1 - 0.0325 + 0.00169 + 0.00002197 = 0.96921197;
        // x_d = 0.3 g + 2 p1 x y + p2 (r² + 2x²) = 0.290763591 - 0.00012 - 0.00062 = 0.290023591;
        // y_d = -0.2 g + p1 (r² + 2y²) + 2 p2 x y = -0.193842394 + 0.00021 + 0.00024 = -0.193392394.
        let d = Distortion::from_ros("plumb_bob", &[-0.25, 0.1, 0.001, -0.002, 0.01])?;
        let q = d.distort([0.3, -0.2])?;
        assert_relative_eq!(q[0], 0.290023591, epsilon = 1e-12);
        assert_relative_eq!(q[1], -0.193392394, epsilon = 1e-12);
        let back = d.undistort(q)?;
        assert_relative_eq!(back[0], 0.3, epsilon = 1e-12);
        assert_relative_eq!(back[1], -0.2, epsilon = 1e-12);
        Ok(())
    }

    #[test]
    fn equidistant_and_rational_match_hand_computed_points() -> Result<(), DistortionError> {
        // Equidistant, k = 0: (1, 0) is 45 deg off axis, θ_d = π/4.
        let d = Distortion::from_ros("equidistant", &[0.0; 4])?;
        assert_relative_eq!(
            d.distort([1.0, 0.0])?[0],
            std::f64::consts::FRAC_PI_4,
            epsilon = 1e-15
        );
        // Equidistant, k1 = 0.1 at (0, 1): θ_d = π/4 (1 + 0.1 π²/16).
        let d = Distortion::from_ros("equidistant", &[0.1, 0.0, 0.0, 0.0])?;
        let t = std::f64::consts::FRAC_PI_4;
        let q = d.distort([0.0, 1.0])?;
        assert_relative_eq!(q[1], t * (1.0 + 0.1 * t * t), epsilon = 1e-15);
        assert_relative_eq!(q[0], 0.0, epsilon = 1e-15);
        // Rational, k1 = 0.2, k4 = 0.5 at (0.5, 0): r² = 0.25, g = 1.05 / 1.125.
        let d = Distortion::from_ros(
            "rational_polynomial",
            &[0.2, 0.0, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0],
        )?;
        assert_relative_eq!(
            d.distort([0.5, 0.0])?[0],
            0.5 * 1.05 / 1.125,
            epsilon = 1e-15
        );
        Ok(())
    }

    #[test]
    fn every_model_round_trips_over_a_grid() -> Result<(), DistortionError> {
        let cases: [(&str, &[f64], f64); 6] = [
            ("plumb_bob", &[-0.28, 0.07, 0.0012, -0.0007, 0.0], 0.9),
            ("plumb_bob", &[0.12, -0.03, -0.002, 0.0015, 0.004], 1.0),
            (
                "rational_polynomial",
                &[0.8, -0.05, 0.0009, -0.0011, 0.002, 1.1, 0.12, 0.01],
                1.0,
            ),
            (
                "rational_polynomial",
                &[-0.3, 0.1, 0.0, 0.0, 0.0, 0.05, 0.0, 0.0],
                0.9,
            ),
            ("equidistant", &[-0.012, 0.004, -0.001, 0.0002], 3.0),
            ("equidistant", &[0.05, -0.01, 0.0, 0.0], 2.0),
        ];
        for (model, d, half) in cases {
            let dist = Distortion::from_ros(model, d)?;
            let worst = round_trip(&dist, half)?;
            assert!(worst < 1e-9, "{model} {d:?}: worst round trip {worst:e}");
            // The distortion does something (a round trip of the identity proves nothing).
            let q = dist.distort([0.6, 0.4])?;
            assert!((q[0] - 0.6).abs() + (q[1] - 0.4).abs() > 1e-3, "{model}");
        }
        Ok(())
    }

    #[test]
    fn the_jacobian_matches_finite_differences() -> Result<(), DistortionError> {
        for (model, d) in [
            ("plumb_bob", &[-0.28, 0.07, 0.0012, -0.0007, 0.01][..]),
            (
                "rational_polynomial",
                &[0.8, -0.05, 0.0009, -0.0011, 0.002, 1.1, 0.12, 0.01],
            ),
            ("equidistant", &[-0.012, 0.004, -0.001, 0.0002]),
        ] {
            let dist = Distortion::from_ros(model, d)?;
            for p in [[0.3, -0.45], [-0.7, 0.2], [0.05, 0.01]] {
                let (_, j) = dist.distort_with_jacobian(p);
                let h = 1e-6;
                for (axis, col) in [(0, 0), (1, 1)] {
                    let mut a = p;
                    let mut b = p;
                    a[axis] += h;
                    b[axis] -= h;
                    let (da, db) = (
                        dist.distort_with_jacobian(a).0,
                        dist.distort_with_jacobian(b).0,
                    );
                    for row in 0..2 {
                        let fd = (da[row] - db[row]) / (2.0 * h);
                        assert_relative_eq!(j[row][col], fd, epsilon = 1e-7);
                    }
                }
            }
        }
        Ok(())
    }

    #[test]
    fn strong_barrel_distortion_has_a_bounded_domain() -> Result<(), DistortionError> {
        // r (1 - 0.5 r²) stops growing at r = sqrt(2/3).
        let d = Distortion::from_ros("plumb_bob", &[-0.5, 0.0, 0.0, 0.0, 0.0])?;
        assert_relative_eq!(d.max_radius(), (2.0f64 / 3.0).sqrt(), epsilon = 1e-9);
        assert!(matches!(
            d.distort([0.9, 0.0]),
            Err(DistortionError::OutsideDomain { .. })
        ));
        // The peak's distorted radius: nothing is undistorted beyond it.
        assert!(matches!(
            d.undistort([0.6, 0.0]),
            Err(DistortionError::OutsideDomain { .. })
        ));
        assert_relative_eq!(d.undistort(d.distort([0.8, 0.0])?)?[0], 0.8, epsilon = 1e-9);
        // Mild distortion: no bound up to 89.9 deg.
        let mild = Distortion::from_ros("plumb_bob", &[0.1, 0.0, 0.0, 0.0, 0.0])?;
        assert!(mild.max_radius().is_infinite());
        Ok(())
    }

    #[test]
    fn names_and_coefficient_counts_are_checked() {
        let e = Distortion::from_ros("fov", &[0.9])
            .err()
            .map(|e| e.to_string());
        assert_eq!(
            e.as_deref(),
            Some(
                "unknown distortion model `fov` (supported: plumb_bob, rational_polynomial, equidistant)"
            )
        );
        let e = Distortion::from_ros("plumb_bob", &[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            e.contains("plumb_bob takes 5 coefficients (k1 k2 p1 p2 k3)"),
            "{e}"
        );
        // Trailing zeros and short lists are accepted.
        assert!(Distortion::from_ros("equidistant", &[0.1, 0.0, 0.0, 0.0, 0.0, 0.0]).is_ok());
        let short = Distortion::from_ros("plumb_bob", &[0.1, 0.0, 0.0, 0.0]);
        assert_eq!(
            short.map(|d| d.coefficients().to_vec()).ok(),
            Some(vec![0.1, 0.0, 0.0, 0.0, 0.0])
        );
        assert!(Distortion::from_ros("plumb_bob", &[f64::NAN]).is_err());
    }
}
