//! Synthetic stereo under-canopy crop-row fields with exact keypoint labels.
//!
//! A domain file ([`Domain`], `datasets/domains/*.json`, documented in `docs/synth.md`) describes a
//! field: rows, plants (corn stalks with arching leaves, orchard trees, or debug markers), clutter,
//! an overhead canopy, the ground texture, light and camera effects. [`Synthesizer`] builds a 3D
//! scene per frame and renders it from the left and the right camera of a rig (z-buffered
//! triangles with supersampling over an analytic textured ground and sky, sun shadows on the
//! ground, haze, exposure and noise), so stereo disparity is physical. Labels come from
//! `adacrop_geometry::projection::stereo_keypoints` with the domain's row spacing, the same
//! geometry that places the plants, so pixels and labels agree.
//!
//! [`generate()`] writes an `adacrop-dataset/1` folder, in parallel and deterministically: frame
//! `i` depends only on `(seed, i)`. [`generate_sequence`] renders a continuous drive instead
//! (trajectory and IMU in [`drive`]): stamped frames and an `imu.jsonl`.
//!
//! [`random_domain`] draws a plausible random field for a seed from the ranges in
//! [`RANDOM_RANGES`] (corn or orchard, growth, senescence, soil, light, sensor).

pub mod color;
pub mod domain;
pub mod drive;
pub mod error;
pub mod generate;
mod math;
pub mod random;
mod render;
mod scene;
pub mod texture;

pub use domain::{Domain, Plant, available_domains, domain_dirs};
pub use drive::{ImuSample, ImuTrace, SequenceTiming, Trajectory};
pub use error::SynthError;
pub use generate::{
    GenerateSpec, IMU_FILE, PoseRanges, RenderOptions, RenderedFrame, SequenceSpec, SplitPlan,
    StereoImages, Synthesizer, frame_seed, generate, generate_sequence,
};
pub use random::{
    ORCHARD_RIG_JSON, RANDOM_RANGES, RandomRanges, needs_orchard_rig, orchard_rig, random_domain,
};
