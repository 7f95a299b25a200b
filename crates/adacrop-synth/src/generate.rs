//! Frame generation: pose sampling, rendering both cameras, labels from the geometry crate, the
//! split plan, and writing a dataset folder (PNGs and `dataset.json`, atomically, in parallel).
//!
//! Every frame draws from its own RNG seeded from `(seed, frame index)`, so the output is
//! byte-identical whatever the number of rayon threads.

use std::path::Path;

use adacrop_data::{
    Dataset, FORMAT_VERSION, Frame, FrameKeypoints, PoseRecord, Progress, Split, write_atomic,
};
use adacrop_geometry::projection::stereo_keypoints;
use adacrop_geometry::{Camera, CameraView, GeometryError, Pose, Rig, StereoKeypoints};
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use crate::domain::Domain;
use crate::drive::{ImuTrace, SequenceTiming, T0_NS, Trajectory};
use crate::error::SynthError;
use crate::render::{finish, render_view};
use crate::scene::{Look, build};
use crate::texture::GroundTexture;

/// How many poses [`Synthesizer::render_frame`] draws before it gives up on a frame whose
/// poses never give labels (pose ranges far beyond what the rig can see the rows with).
const MAX_POSE_DRAWS: usize = 100;

/// Rendering quality.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RenderOptions {
    /// Supersampling factor per axis (1 = none, 2 = 4 samples per pixel, the default).
    pub supersample: usize,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self { supersample: 2 }
    }
}

/// Ranges of the per-frame robot pose (uniform within +-each bound) and the IMU noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseRanges {
    /// Largest |lateral offset|, metres; `None` = the physical bound `s/2 - robot_width/2`.
    pub max_offset_m: Option<f64>,
    /// Largest |heading|, degrees.
    pub heading_deg: f64,
    /// Largest |pitch|, degrees.
    pub pitch_deg: f64,
    /// Largest |roll|, degrees.
    pub roll_deg: f64,
    /// Standard deviation of the IMU roll error, degrees.
    pub imu_sigma_deg: f64,
}

impl Default for PoseRanges {
    fn default() -> Self {
        Self {
            max_offset_m: None,
            heading_deg: 15.0,
            pitch_deg: 3.0,
            roll_deg: 6.0,
            imu_sigma_deg: 0.5,
        }
    }
}

impl PoseRanges {
    /// Check the ranges (finite, non-negative, angles below 60 degrees).
    pub fn validate(&self) -> Result<(), SynthError> {
        let checks = [
            ("heading", self.heading_deg, 60.0),
            ("pitch", self.pitch_deg, 30.0),
            ("roll", self.roll_deg, 30.0),
            ("IMU roll sigma", self.imu_sigma_deg, 10.0),
        ];
        for (what, x, max) in checks {
            if !x.is_finite() || !(0.0..=max).contains(&x) {
                return Err(SynthError::Request(format!(
                    "{what} range must lie in [0, {max}] degrees, got {x}"
                )));
            }
        }
        if let Some(o) = self.max_offset_m
            && (!o.is_finite() || o < 0.0)
        {
            return Err(SynthError::Request(format!(
                "lateral offset bound must be >= 0 m, got {o}"
            )));
        }
        Ok(())
    }
}

/// One rendered stereo pair (the right image is `None` on a monocular rig).
#[derive(Debug, Clone)]
pub struct StereoImages {
    /// The left image.
    pub left: RgbImage,
    /// The right image.
    pub right: Option<RgbImage>,
}

/// A rendered frame with its ground truth.
#[derive(Debug, Clone)]
pub struct RenderedFrame {
    /// The true pose.
    pub pose: Pose,
    /// The IMU roll reading, degrees (true roll plus noise).
    pub imu_roll_deg: f64,
    /// Exact labels of both cameras.
    pub keypoints: StereoKeypoints,
    /// The images.
    pub images: StereoImages,
}

/// The per-frame seed: a SplitMix64 mix of the dataset seed and the frame index.
pub fn frame_seed(seed: u64, index: u64) -> u64 {
    let mut z = seed
        ^ index
            .wrapping_mul(0x9e37_79b9_7f4a_7c15)
            .wrapping_add(0x632b_e59b_d9b4_e019);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A renderer for one domain and rig (holds the domain's ground texture; cheap to share).
#[derive(Debug, Clone)]
pub struct Synthesizer {
    domain: Domain,
    rig: Rig,
    texture: GroundTexture,
    options: RenderOptions,
}

impl Synthesizer {
    /// Prepare a domain for a rig. The domain's row-spacing override replaces the rig's
    /// `field.row_spacing_m`, so labels, prior and pixels agree.
    pub fn new(domain: Domain, rig: &Rig, options: RenderOptions) -> Result<Self, SynthError> {
        domain.validate(&domain.name)?;
        let mut rig = *rig;
        if let Some(s) = domain.layout.row_spacing_m {
            rig.field.row_spacing_m = s;
        }
        rig.validate(&format!(
            "rig with the row spacing of domain `{}`",
            domain.name
        ))?;
        if !(1..=4).contains(&options.supersample) {
            return Err(SynthError::Request(format!(
                "supersampling must be 1..=4, got {}",
                options.supersample
            )));
        }
        let texture = GroundTexture::new(&domain.ground);
        Ok(Self {
            domain,
            rig,
            texture,
            options,
        })
    }

    /// The rig the images are rendered for (row spacing already the domain's).
    pub fn rig(&self) -> &Rig {
        &self.rig
    }

    /// The domain.
    pub fn domain(&self) -> &Domain {
        &self.domain
    }

    /// Draw a pose and the IMU roll (degrees) inside `ranges`.
    pub fn sample_pose(&self, ranges: &PoseRanges, rng: &mut ChaCha8Rng) -> (Pose, f64) {
        let phys = self.rig.field.max_lateral_offset_m();
        let o_max = ranges.max_offset_m.map_or(phys, |o| o.min(phys));
        let sym = |rng: &mut ChaCha8Rng, m: f64| {
            if m > 0.0 {
                rng.random_range(-m..=m)
            } else {
                0.0
            }
        };
        let o = sym(rng, o_max);
        let heading = sym(rng, ranges.heading_deg);
        let pitch = sym(rng, ranges.pitch_deg);
        let roll = sym(rng, ranges.roll_deg);
        let noise = Normal::new(0.0, ranges.imu_sigma_deg.max(0.0)).map_or(0.0, |n| n.sample(rng));
        (Pose::from_degrees(o, heading, pitch, roll), roll + noise)
    }

    /// Render both cameras of the rig at `pose`; `seed` drives the scene, light and noise.
    pub fn render_pose(&self, pose: &Pose, seed: u64) -> StereoImages {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let look = Look::draw(&self.domain, &mut rng);
        let scene = build(&self.domain, self.rig.field.row_spacing_m, &look, &mut rng);
        let k = self.options.supersample;
        let render = |camera: Camera, stream: u64| {
            let view = CameraView::new(&self.rig, pose, camera);
            let (w, h, rad) = render_view(&scene, &look, &self.texture, &view, k);
            let mut noise = ChaCha8Rng::seed_from_u64(seed);
            noise.set_stream(stream);
            finish(w, h, &rad, &look, &mut noise)
        };
        let left = render(Camera::Left, 1);
        let right = self
            .rig
            .camera
            .is_stereo()
            .then(|| render(Camera::Right, 2));
        StereoImages { left, right }
    }

    /// Render frame `index` of a dataset with seed `seed`: pose, IMU roll, labels and images.
    pub fn render_frame(
        &self,
        seed: u64,
        index: u64,
        ranges: &PoseRanges,
    ) -> Result<RenderedFrame, SynthError> {
        let fs = frame_seed(seed, index);
        let mut rng = ChaCha8Rng::seed_from_u64(fs);
        // A pose whose bottom image row does not see both rows' ground lines (the camera
        // pitched far up, or widely spaced rows with a large heading or roll) has no labels:
        // it is drawn again from the same stream (so the result stays a function of the seed;
        // the default ranges never need it with each domain's own shipped rig, while the
        // orchard's rows on the default rig do for about 3 % of frames).
        let mut draws = 1;
        let (pose, imu_roll_deg, keypoints) = loop {
            let (pose, imu_roll_deg) = self.sample_pose(ranges, &mut rng);
            match stereo_keypoints(&self.rig, &pose) {
                Ok(keypoints) => break (pose, imu_roll_deg, keypoints),
                Err(
                    GeometryError::BottomRowAboveVanishingPoint { .. }
                    | GeometryError::InterceptBeyondHorizon { .. },
                ) if draws < MAX_POSE_DRAWS => draws += 1,
                Err(source) => {
                    return Err(SynthError::Geometry {
                        frame: index,
                        source,
                    });
                }
            }
        };
        let images = self.render_pose(&pose, rng.random());
        Ok(RenderedFrame {
            pose,
            imu_roll_deg,
            keypoints,
            images,
        })
    }
}

/// How frames are assigned to splits: consecutive blocks in the order given; frames left over
/// are `train`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct SplitPlan {
    /// `(split, count)` blocks, in order.
    pub blocks: Vec<(Split, usize)>,
}

impl SplitPlan {
    /// Parse `adapt=300,val=50` (names `train`, `adapt`, `val`, each at most once).
    pub fn parse(spec: &str) -> Result<Self, SynthError> {
        let bad = |reason: String| SynthError::Splits {
            spec: spec.to_string(),
            reason,
        };
        let mut blocks: Vec<(Split, usize)> = Vec::new();
        if spec.trim().is_empty() {
            return Err(bad("empty; expected e.g. `adapt=300,val=50`".into()));
        }
        for part in spec.split(',') {
            let (name, count) = part
                .split_once('=')
                .ok_or_else(|| bad(format!("`{part}` is not NAME=COUNT (e.g. `val=50`)")))?;
            let split = match name.trim() {
                "train" => Split::Train,
                "adapt" => Split::Adapt,
                "val" => Split::Val,
                other => return Err(bad(format!("unknown split `{other}` (train, adapt, val)"))),
            };
            let count: usize = count.trim().parse().map_err(|_| {
                bad(format!(
                    "count `{}` of `{}` is not a whole number",
                    count.trim(),
                    name.trim()
                ))
            })?;
            if blocks.iter().any(|(s, _)| *s == split) {
                return Err(bad(format!("split `{}` is given twice", split.as_str())));
            }
            blocks.push((split, count));
        }
        Ok(Self { blocks })
    }

    /// The split of each of `frames` frames.
    pub fn assign(&self, frames: usize) -> Result<Vec<Split>, SynthError> {
        // Saturating: a sum past usize::MAX is more than any frame count anyway.
        let total = self
            .blocks
            .iter()
            .fold(0usize, |sum, (_, n)| sum.saturating_add(*n));
        if total > frames {
            let spec: Vec<String> = self
                .blocks
                .iter()
                .map(|(s, n)| format!("{}={n}", s.as_str()))
                .collect();
            return Err(SynthError::Splits {
                spec: spec.join(","),
                reason: format!(
                    "the splits ask for {total} frames but only {frames} are rendered (--frames)"
                ),
            });
        }
        let mut out = Vec::with_capacity(frames);
        for (s, n) in &self.blocks {
            out.extend(std::iter::repeat_n(*s, *n));
        }
        out.resize(frames, Split::Train);
        Ok(out)
    }
}

/// What to generate.
#[derive(Debug, Clone)]
pub struct GenerateSpec {
    /// Number of frames.
    pub frames: usize,
    /// Dataset seed.
    pub seed: u64,
    /// Split assignment.
    pub splits: SplitPlan,
    /// Pose ranges.
    pub poses: PoseRanges,
}

fn encode_png(img: &RgbImage, path: &Path) -> Result<Vec<u8>, SynthError> {
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let mut buf = Vec::new();
    PngEncoder::new_with_quality(&mut buf, CompressionType::Default, FilterType::Adaptive)
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| SynthError::Png {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    Ok(buf)
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), SynthError> {
    write_atomic(path, bytes).map_err(|source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Render a dataset into `out` (created if needed): `left/NNNNNN.png`, `right/NNNNNN.png`,
/// `domain.json` (the resolved domain) and, last, `dataset.json`. Frames render in parallel
/// on the current rayon pool.
pub fn generate(
    synth: &Synthesizer,
    spec: &GenerateSpec,
    out: &Path,
    progress: &dyn Progress,
) -> Result<Dataset, SynthError> {
    spec.poses.validate()?;
    if spec.frames == 0 {
        return Err(SynthError::Request("--frames must be at least 1".into()));
    }
    let splits = spec.splits.assign(spec.frames)?;
    check_offset_bound(synth, &spec.poses)?;
    prepare_out(synth, out)?;
    progress.start(spec.frames as u64, "rendering");
    let frames: Result<Vec<Frame>, SynthError> = (0..spec.frames)
        .into_par_iter()
        .map(|i| {
            let r = synth.render_frame(spec.seed, i as u64, &spec.poses)?;
            let frame = write_frame(out, i, &r, splits[i], None)?;
            progress.inc(1);
            Ok(frame)
        })
        .collect();
    let frames = frames?;
    progress.finish();
    finish_out(synth, out, frames)
}

/// Remove a stale `dataset.json` and `imu.jsonl` and create the image folders.
fn prepare_out(synth: &Synthesizer, out: &Path) -> Result<(), SynthError> {
    let stereo = synth.rig.camera.is_stereo();
    // A dataset.json already there describes the images about to be replaced: remove it first,
    // so that a run killed while rendering leaves no dataset whose labels are not its images'.
    // An imu.jsonl of an earlier sequence does not belong to the new frames either.
    for stale in ["dataset.json", IMU_FILE] {
        let path = out.join(stale);
        match std::fs::remove_file(&path) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(source) => return Err(SynthError::Io { path, source }),
        }
    }
    for sub in ["left", "right"].iter().take(if stereo { 2 } else { 1 }) {
        let dir = out.join(sub);
        std::fs::create_dir_all(&dir).map_err(|source| SynthError::Io { path: dir, source })?;
    }
    Ok(())
}

/// Write frame `i`'s images and return its `dataset.json` record.
fn write_frame(
    out: &Path,
    i: usize,
    r: &RenderedFrame,
    split: Split,
    stamp_ns: Option<i64>,
) -> Result<Frame, SynthError> {
    let id = format!("{i:06}");
    let left_rel = format!("left/{id}.png");
    let left_path = out.join(&left_rel);
    write_file(&left_path, &encode_png(&r.images.left, &left_path)?)?;
    let right_rel = match &r.images.right {
        Some(img) => {
            let rel = format!("right/{id}.png");
            let path = out.join(&rel);
            write_file(&path, &encode_png(img, &path)?)?;
            Some(rel)
        }
        None => None,
    };
    Ok(Frame {
        id,
        left: left_rel,
        right: right_rel,
        imu_roll_deg: Some(r.imu_roll_deg),
        split,
        keypoints: Some(FrameKeypoints {
            left: r.keypoints.left,
            right: r.keypoints.right,
        }),
        pose: Some(PoseRecord::from_pose(&r.pose)),
        stamp_ns,
    })
}

/// Write `domain.json` and, last, `dataset.json`.
fn finish_out(synth: &Synthesizer, out: &Path, frames: Vec<Frame>) -> Result<Dataset, SynthError> {
    let dataset = Dataset {
        format: FORMAT_VERSION.to_string(),
        name: synth.domain.name.clone(),
        rig: synth.rig,
        frames,
    };
    write_file(
        &out.join("domain.json"),
        synth.domain.to_json_pretty().as_bytes(),
    )?;
    let json = serde_json::to_string_pretty(&dataset)
        .map_err(|e| SynthError::Request(format!("cannot serialise dataset.json: {e}")))?;
    write_file(&out.join("dataset.json"), json.as_bytes())?;
    Ok(dataset)
}

/// The IMU file of a sequence dataset (JSON lines of [`crate::drive::ImuSample`]).
pub const IMU_FILE: &str = "imu.jsonl";

fn check_offset_bound(synth: &Synthesizer, poses: &PoseRanges) -> Result<(), SynthError> {
    let physical = synth.rig.field.max_lateral_offset_m();
    if let Some(m) = poses.max_offset_m
        && !(m <= physical)
    {
        return Err(SynthError::Request(format!(
            "--max-offset-m {m} is beyond the physical bound {physical:.3} m of this rig \
             (row spacing / 2 - robot width / 2, where a wheel touches a row)"
        )));
    }
    Ok(())
}

/// What to render as a continuous drive.
#[derive(Debug, Clone)]
pub struct SequenceSpec {
    /// Sequence seed (trajectory, IMU and every frame's scene).
    pub seed: u64,
    /// Duration and rates.
    pub timing: SequenceTiming,
    /// Split assignment (consecutive blocks of frames, in time order).
    pub splits: SplitPlan,
    /// Bounds of the drive and the IMU noise.
    pub poses: PoseRanges,
}

impl Synthesizer {
    /// Labels and images at a given `pose` (labels exactly as [`Synthesizer::render_frame`]
    /// computes them: `stereo_keypoints` of the rig at the pose). `index` names the frame in
    /// errors.
    pub fn render_at(
        &self,
        pose: Pose,
        imu_roll_deg: f64,
        seed: u64,
        index: u64,
    ) -> Result<RenderedFrame, SynthError> {
        let keypoints =
            stereo_keypoints(&self.rig, &pose).map_err(|source| SynthError::Geometry {
                frame: index,
                source,
            })?;
        let images = self.render_pose(&pose, seed);
        Ok(RenderedFrame {
            pose,
            imu_roll_deg,
            keypoints,
            images,
        })
    }
}

/// Render a continuous drive into `out`: frames at `timing.fps` with `stamp_ns`, each at the
/// trajectory's pose at its stamp, `imu_roll_deg` the IMU roll interpolated at the stamp, and
/// the IMU samples in `imu.jsonl`. Frame `i`'s scene is drawn from `frame_seed(seed, i)`.
pub fn generate_sequence(
    synth: &Synthesizer,
    spec: &SequenceSpec,
    out: &Path,
    progress: &dyn Progress,
) -> Result<(Dataset, ImuTrace), SynthError> {
    spec.poses.validate()?;
    spec.timing.validate()?;
    let n = spec.timing.frames();
    let splits = spec.splits.assign(n)?;
    check_offset_bound(synth, &spec.poses)?;
    let trajectory = Trajectory::new(
        spec.seed,
        &spec.poses,
        synth.rig.field.max_lateral_offset_m(),
    )?;
    let imu = ImuTrace::simulate(
        &trajectory,
        &spec.timing,
        spec.poses.imu_sigma_deg,
        spec.seed,
    );
    prepare_out(synth, out)?;
    progress.start(n as u64, "rendering");
    let frames: Result<Vec<Frame>, SynthError> = (0..n)
        .into_par_iter()
        .map(|i| {
            let stamp = spec.timing.frame_stamp_ns(i);
            let pose = trajectory.pose_at((stamp - T0_NS) as f64 * 1e-9);
            let roll = imu.roll_at(stamp).unwrap_or(pose.roll.to_degrees());
            let r = synth.render_at(pose, roll, frame_seed(spec.seed, i as u64), i as u64)?;
            let frame = write_frame(out, i, &r, splits[i], Some(stamp))?;
            progress.inc(1);
            Ok(frame)
        })
        .collect();
    let frames = frames?;
    progress.finish();
    write_file(&out.join(IMU_FILE), imu.to_jsonl()?.as_bytes())?;
    let dataset = finish_out(synth, out, frames)?;
    Ok((dataset, imu))
}
