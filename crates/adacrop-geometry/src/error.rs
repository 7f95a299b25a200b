//! Typed errors of the geometric computations (degenerate configurations are errors, never NaN).

use thiserror::Error;

/// A geometric computation that has no finite answer for the given input.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GeometryError {
    /// The row direction points away from the camera, so its vanishing point is behind the image plane.
    #[error(
        "the vanishing point lies behind the camera (row direction has camera z = {z_cam:.3e} <= 0)"
    )]
    VanishingPointBehindCamera {
        /// The z component of the unit row direction in camera coordinates.
        z_cam: f64,
    },
    /// An image line is (nearly) parallel to the image row it should be intersected with.
    #[error("the {what} image line is parallel to the row v = {row_v} and never meets it")]
    LineParallelToRow {
        /// Which line (e.g. "left crop row").
        what: &'static str,
        /// The image row.
        row_v: f64,
    },
    /// A point maps to infinity under a projective transform (homogeneous w ~ 0).
    #[error("{what} maps to a point at infinity (w = {w:.3e})")]
    PointAtInfinity {
        /// What was being mapped.
        what: &'static str,
        /// The homogeneous scale.
        w: f64,
    },
    /// A numeric input was NaN or infinite.
    #[error("non-finite input: {what}")]
    NonFinite {
        /// Which input.
        what: &'static str,
    },
    /// A vanishing point and roll do not correspond to any pose with |heading| < 90 degrees.
    #[error("cannot recover a pose from the vanishing point: {reason}")]
    PoseRecovery {
        /// Why.
        reason: &'static str,
    },
    /// The bottom image row does not see the ground (it looks at or above the horizon).
    #[error(
        "the bottom image row does not meet the ground (sin(tilt) + t cos(tilt) = {denominator:.3e} <= 0)"
    )]
    BottomRowMissesGround {
        /// `sin(tilt) + t cos(tilt)` with `t = (v_bottom - cy) / fy`; must be positive.
        denominator: f64,
    },
    /// In a posed view the bottom image row lies at or above the vanishing point, i.e. at or
    /// above the horizon along the rows: the row lines' intercepts there are not on the ground
    /// in front of the camera (e.g. a camera pitched far up).
    #[error(
        "the bottom image row v = {bottom_v} is not below the vanishing point (v = {vp_v:.3}): it does not see the ground along the rows"
    )]
    BottomRowAboveVanishingPoint {
        /// The vanishing point's v.
        vp_v: f64,
        /// The bottom row's v.
        bottom_v: f64,
    },
    /// A row line crosses the bottom image row only beyond the horizon: the ray through that
    /// pixel points at or above the horizontal, so the "intercept" is no ground point of the
    /// row (far outside the image, with a rolled or turned camera and widely spaced rows).
    #[error(
        "the {what} crosses the bottom image row at u = {u:.1}, beyond the horizon (the ray there does not point down to the ground)"
    )]
    InterceptBeyondHorizon {
        /// Which row line.
        what: &'static str,
        /// The crossing's u.
        u: f64,
    },
    /// A camera's optical centre is at or below the ground, so the ground is not below it.
    #[error("the {what} optical centre is not above the ground (height {height_m:.4} m)")]
    CameraNotAboveGround {
        /// Which camera.
        what: &'static str,
        /// Its height above the ground, metres.
        height_m: f64,
    },
    /// The right camera was asked for on a monocular rig.
    #[error("the rig is monocular (camera.baseline_m is null): it has no right camera")]
    NoRightCamera,
    /// A pseudo-label tolerance is negative or not finite.
    #[error("pseudo-label tolerance `{field}` must be finite and >= 0, got {value}")]
    InvalidTolerance {
        /// The tolerance's field name.
        field: &'static str,
        /// Its value.
        value: f64,
    },
}
