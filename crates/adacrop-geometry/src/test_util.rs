//! Shared helpers of the unit tests: seeded random poses inside the sweep ranges of
//! docs/geometry.md.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::pose::Pose;

/// A random pose with |o| <= 0.22 m, |heading| <= 20 deg, |pitch| <= 5 deg, |roll| <= 8 deg.
pub(crate) fn random_pose(rng: &mut ChaCha8Rng) -> Pose {
    Pose::from_degrees(
        rng.random_range(-0.22..=0.22),
        rng.random_range(-20.0..=20.0),
        rng.random_range(-5.0..=5.0),
        rng.random_range(-8.0..=8.0),
    )
}
