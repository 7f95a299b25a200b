//! `import`: a rosbag2 recording of a stereo camera (and IMU) to an `adacrop-dataset/1` folder.
//!
//! One pass over the bag: image messages are paired by header stamp ([`crate::pair`]), each
//! pair gets the IMU roll at its left stamp ([`crate::roll`]), and pairs are decoded, checked,
//! rectified when the camera_info describes raw streams ([`crate::rectify`]), resized when
//! [`ImportSpec::resize`] asks (the rig's camera scaled with them, [`resized_rig`]), and written
//! as PNGs in parallel in bounded batches. Everything is written to a temporary
//! folder beside `--out`, renamed to it at the end; on an error it is removed.

use std::collections::VecDeque;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use adacrop_data::{Dataset, Frame, Progress, Split};
use adacrop_geometry::{DistortionModel, Rig};
use image::RgbImage;
use image::imageops::{self, FilterType};
use rayon::prelude::*;

use crate::bag::{Bag, BagMessage, Storage, Truncation};
use crate::camera::{RigParts, resized_rig, stereo_camera};
use crate::error::BagError;
use crate::messages::{self, CameraInfo, CompressedImage, Header, Image, Imu, Wire};
use crate::pair::{Pair, Pairer, Stamped};
use crate::pixels::{compressed_to_rgb, raw_to_rgb};
use crate::rectify::{StereoRectification, stereo_rectification};
use crate::roll::{Attitude, ImuMount, MAX_GAP_NS, RollTrack};

/// Contiguous split blocks in time order, as fractions of the written frames.
#[derive(Debug, Clone, PartialEq)]
pub struct SplitPlan {
    blocks: Vec<(Split, f64)>,
}

impl Default for SplitPlan {
    /// Every frame `adapt`.
    fn default() -> Self {
        Self {
            blocks: vec![(Split::Adapt, 1.0)],
        }
    }
}

impl SplitPlan {
    /// Parse `adapt=0.8,val=0.2`: split names (`train`, `adapt`, `val`, each once) with
    /// positive fractions that add up to 1, in time order.
    pub fn parse(text: &str) -> Result<Self, BagError> {
        let bad = |message: String| BagError::Option {
            option: "--splits",
            message,
        };
        let mut blocks: Vec<(Split, f64)> = Vec::new();
        for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (name, value) = part
                .split_once('=')
                .ok_or_else(|| bad(format!("`{part}` is not NAME=FRACTION")))?;
            let split = match name.trim() {
                "train" => Split::Train,
                "adapt" => Split::Adapt,
                "val" => Split::Val,
                other => return Err(bad(format!("unknown split `{other}` (train, adapt, val)"))),
            };
            let fraction: f64 = value
                .trim()
                .parse()
                .map_err(|_| bad(format!("`{value}` is not a number")))?;
            if !(fraction > 0.0 && fraction <= 1.0) {
                return Err(bad(format!("{name} = {value} must lie in (0, 1]")));
            }
            if blocks.iter().any(|(s, _)| *s == split) {
                return Err(bad(format!("{name} is given twice")));
            }
            blocks.push((split, fraction));
        }
        let total: f64 = blocks.iter().map(|(_, f)| f).sum();
        if blocks.is_empty() || (total - 1.0).abs() > 1e-6 {
            return Err(bad(format!("the fractions must add up to 1, got {total}")));
        }
        Ok(Self { blocks })
    }

    /// The split of each of `n` frames: block `i` ends at `round(n * cumulative fraction)`.
    pub fn assign(&self, n: usize) -> Vec<Split> {
        let mut out = Vec::with_capacity(n);
        let mut cumulative = 0.0;
        for (i, (split, fraction)) in self.blocks.iter().enumerate() {
            cumulative += fraction;
            let end = if i + 1 == self.blocks.len() {
                n
            } else {
                ((n as f64 * cumulative).round() as usize).min(n)
            };
            while out.len() < end {
                out.push(*split);
            }
        }
        out
    }
}

/// Parse `--resize`'s `WxH` (e.g. `320x224`, `x` or `X`): the output image size
/// `(width, height)`, both > 0.
pub fn parse_resize(text: &str) -> Result<(u32, u32), BagError> {
    let bad = |message: String| BagError::Option {
        option: "--resize",
        message,
    };
    let (w, h) = text
        .trim()
        .split_once(['x', 'X'])
        .ok_or_else(|| bad(format!("`{text}` is not WIDTHxHEIGHT, e.g. 320x224")))?;
    let side = |v: &str| {
        v.trim().parse::<u32>().map_err(|_| {
            bad(format!(
                "`{text}` is not WIDTHxHEIGHT in whole pixels, e.g. 320x224"
            ))
        })
    };
    let size = (side(w)?, side(h)?);
    check_resize(size)?;
    Ok(size)
}

/// Both sides of a `--resize` size are > 0.
fn check_resize((w, h): (u32, u32)) -> Result<(), BagError> {
    if w == 0 || h == 0 {
        return Err(BagError::Option {
            option: "--resize",
            message: format!("{w}x{h}: width and height must be > 0"),
        });
    }
    Ok(())
}

/// The filter of `--resize`: the triangle (bilinear) filter of `image::imageops::resize`,
/// widened by the scale when shrinking so that it averages (antialiased), sampled at pixel
/// centres; the resampling of [`adacrop_data::Resize::resize_image`], which the training
/// pipeline uses. It does not overshoot, so edges do not ring.
pub const RESIZE_FILTER: FilterType = FilterType::Triangle;

/// What to import and how.
#[derive(Debug, Clone)]
pub struct ImportSpec {
    /// The bag: a rosbag2 folder, `.mcap` or `.db3` file.
    pub bag: PathBuf,
    /// Left image topic (`sensor_msgs/msg/Image` or `CompressedImage`).
    pub left: String,
    /// Right image topic.
    pub right: String,
    /// IMU topic (`sensor_msgs/msg/Imu`); without it every roll is `null`.
    pub imu: Option<String>,
    /// Left camera_info topic (default: `camera_info` beside the left image topic).
    pub left_info: Option<String>,
    /// Right camera_info topic (default: beside the right image topic).
    pub right_info: Option<String>,
    /// Mount, field and optionally camera.
    pub rig_parts: RigParts,
    /// The dataset folder to create.
    pub out: PathBuf,
    /// The dataset's name (default: the bag's file name).
    pub name: Option<String>,
    /// Keep every n-th pair (1 = all).
    pub every: u64,
    /// Keep at most this many pairs per second of header time: a pair is kept when its left
    /// stamp is at least `1 / rate_hz` after the last kept pair's (after `every`; `None`: all).
    pub rate_hz: Option<f64>,
    /// Seconds from the bag's start (receive time) of the first pair to keep.
    pub start_s: Option<f64>,
    /// Seconds from the bag's start of the last pair to keep.
    pub end_s: Option<f64>,
    /// Largest left/right stamp difference of a pair, milliseconds.
    pub max_skew_ms: f64,
    /// Split blocks.
    pub splits: SplitPlan,
    /// The IMU's mount on the robot.
    pub imu_mount: ImuMount,
    /// Output image size `(width, height)`: every image is resized to it after rectification
    /// with [`RESIZE_FILTER`], and the written rig's camera (from camera_info or the rig parts,
    /// both of which describe the bag's images) is scaled with it ([`resized_rig`]: focal
    /// lengths by the size ratios, principal point about pixel centres, baseline unchanged).
    /// `None` writes the bag's size.
    pub resize: Option<(u32, u32)>,
}

/// Where the written rig's camera came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CameraSource {
    /// The bag's camera_info topics (left, right).
    CameraInfo(String, String),
    /// The rig parts file.
    RigParts,
}

/// What an import did.
#[derive(Debug, Clone)]
pub struct ImportSummary {
    /// The dataset folder written.
    pub out: PathBuf,
    /// Storage of the bag.
    pub storage: Storage,
    /// Files of the bag read.
    pub files: usize,
    /// Messages of the chosen topics read.
    pub messages: u64,
    /// Left and right image messages read.
    pub images: (u64, u64),
    /// Stereo pairs found.
    pub paired: u64,
    /// Pairs written.
    pub written: usize,
    /// Images dropped without a partner within the skew: (left, right).
    pub unpaired: (u64, u64),
    /// Pairs outside `--start` / `--end`.
    pub outside_range: u64,
    /// Pairs skipped by `--every`.
    pub skipped_every: u64,
    /// Pairs skipped by `--rate`.
    pub skipped_rate: u64,
    /// The IMU topic, its messages, and how many had neither orientation nor gravity.
    pub imu: Option<(String, u64, u64)>,
    /// Frames with an IMU roll.
    pub roll_known: usize,
    /// Frames without (no usable IMU sample within 50 ms of the stamp).
    pub roll_missing: usize,
    /// Frames per split, in order.
    pub splits: Vec<(Split, usize)>,
    /// The rig written.
    pub rig: Rig,
    /// Where its camera came from.
    pub camera: CameraSource,
    /// For raw streams (non-zero `D` in camera_info), rectified on import: per camera (left,
    /// right) the distortion model undone and the share of output pixels that see the raw
    /// image; `None` for rectified streams.
    pub rectified: Option<[(DistortionModel, f64); 2]>,
    /// With [`ImportSpec::resize`]: the bag's image size and the size written `(from, to)`;
    /// [`ImportSummary::rig`] is the camera of the written size.
    pub resized: Option<((u32, u32), (u32, u32))>,
    /// Files that stopped early.
    pub truncated: Vec<Truncation>,
    /// Remarks (e.g. a bag without index that was scanned).
    pub notes: Vec<String>,
    /// The skew allowed, milliseconds.
    pub max_skew_ms: f64,
}

impl ImportSummary {
    /// The summary as printed by `adacrop import rosbag`, one fact a line.
    pub fn report(&self) -> String {
        let mut lines = Vec::new();
        lines.push(format!(
            "read {} messages of the chosen topics from {} {} file{}: {} left and {} right images",
            self.messages,
            self.files,
            self.storage.as_str(),
            if self.files == 1 { "" } else { "s" },
            self.images.0,
            self.images.1
        ));
        lines.push(format!(
            "pairs: {} written of {} paired (skew <= {} ms)",
            self.written, self.paired, self.max_skew_ms
        ));
        lines.push(format!(
            "dropped: {} left and {} right images without a partner, {} pairs outside --start/--end, {} pairs skipped by --every, {} by --rate",
            self.unpaired.0,
            self.unpaired.1,
            self.outside_range,
            self.skipped_every,
            self.skipped_rate
        ));
        let share = |n: usize| {
            if self.written > 0 {
                100.0 * n as f64 / self.written as f64
            } else {
                0.0
            }
        };
        lines.push(match &self.imu {
            Some((topic, samples, unusable)) => format!(
                "roll: {} of {} frames ({:.1} %) from {topic} ({samples} samples, {unusable} without orientation or gravity); {} null (no sample within 50 ms)",
                self.roll_known,
                self.written,
                share(self.roll_known),
                self.roll_missing
            ),
            None => format!("roll: no --imu, all {} frames null", self.written),
        });
        let splits: Vec<String> = self
            .splits
            .iter()
            .map(|(s, n)| format!("{} {n}", s.as_str()))
            .collect();
        lines.push(format!(
            "splits: {} (contiguous in time; keypoints null)",
            splits.join(", ")
        ));
        let c = &self.rig.camera;
        let from = match &self.camera {
            CameraSource::CameraInfo(l, r) => format!("camera_info {l}, {r}"),
            CameraSource::RigParts => "--rig-parts".to_string(),
        };
        lines.push(format!(
            "rig: camera {}x{}, fx {} fy {}, cx {} cy {}, baseline {} m (from {from}); mount height {} m, tilt down {} deg; rows {} m apart, robot {} m wide",
            c.width,
            c.height,
            c.fx,
            c.fy,
            c.cx,
            c.cy,
            c.baseline_m.map_or_else(|| "none".to_string(), |b| format!("{b:.4}")),
            self.rig.mount.height_m,
            self.rig.mount.tilt_down_deg,
            self.rig.field.row_spacing_m,
            self.rig.field.robot_width_m
        ));
        if let Some([(lm, lc), (rm, rc)]) = &self.rectified {
            lines.push(format!(
                "rectified: raw streams undistorted to P's pinhole (left {lm}, {:.1} % of pixels see the raw image; right {rm}, {:.1} %)",
                100.0 * lc,
                100.0 * rc
            ));
        }
        if let Some(((w, h), (w2, h2))) = self.resized {
            lines.push(format!(
                "resized: images {w}x{h} -> {w2}x{h2} after rectification (bilinear, antialiased); camera scaled with them (fx x{}, fy x{}, cx cy about pixel centres, baseline kept)",
                f64::from(w2) / f64::from(w),
                f64::from(h2) / f64::from(h)
            ));
        }
        for t in &self.truncated {
            lines.push(format!("truncated: {t}; imported what was readable"));
        }
        for n in &self.notes {
            lines.push(format!("note: {n}"));
        }
        lines.push(format!(
            "wrote {}",
            self.out.join(adacrop_data::DATASET_FILE).display()
        ));
        lines.join("\n")
    }
}

/// The default camera_info topic of an image topic: its last path element replaced.
pub fn sibling_camera_info(image_topic: &str) -> String {
    match image_topic.rsplit_once('/') {
        Some((ns, _)) => format!("{ns}/camera_info"),
        None => "camera_info".to_string(),
    }
}

/// How an image topic's messages are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ImageKind {
    Raw,
    Compressed,
}

/// Check that each topic is in the bag with an accepted type; the kinds of the two image topics.
fn check_topics(
    bag: &Bag,
    spec: &ImportSpec,
    infos: Option<(&str, &str)>,
) -> Result<[ImageKind; 2], BagError> {
    let mut wanted: Vec<(&str, &[&str])> = vec![
        (&spec.left, &[messages::IMAGE, messages::COMPRESSED_IMAGE]),
        (&spec.right, &[messages::IMAGE, messages::COMPRESSED_IMAGE]),
    ];
    if let Some(imu) = &spec.imu {
        wanted.push((imu, &[messages::IMU]));
    }
    if let Some((l, r)) = infos {
        wanted.push((l, &[messages::CAMERA_INFO]));
        wanted.push((r, &[messages::CAMERA_INFO]));
    }
    let missing: Vec<String> = wanted
        .iter()
        .filter(|(t, _)| bag.topic(t).is_none())
        .map(|(t, _)| t.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(BagError::MissingTopics {
            missing,
            available: bag.topics().to_vec(),
        });
    }
    for (name, types) in &wanted {
        let Some(topic) = bag.topic(name) else {
            continue;
        };
        if !types.contains(&topic.type_name.as_str()) {
            return Err(BagError::WrongType {
                topic: name.to_string(),
                found: if topic.type_name.is_empty() {
                    "untyped (no schema)".into()
                } else {
                    topic.type_name.clone()
                },
                expected: types.join(" or "),
            });
        }
        if Wire::from_serialization(&topic.serialization).is_none() {
            return Err(BagError::WrongSerialization {
                topic: name.to_string(),
                found: topic.serialization.clone(),
            });
        }
    }
    let kind = |name: &str| match bag.topic(name) {
        Some(t) if t.type_name == messages::COMPRESSED_IMAGE => ImageKind::Compressed,
        _ => ImageKind::Raw,
    };
    Ok([kind(&spec.left), kind(&spec.right)])
}

/// How a topic's messages are serialised (CDR unless the bag says ROS 1).
fn wire(bag: &Bag, topic: &str) -> Wire {
    bag.topic(topic)
        .and_then(|t| Wire::from_serialization(&t.serialization))
        .unwrap_or_default()
}

/// The first camera_info message of each of the two topics.
fn first_camera_infos(
    bag: &Bag,
    left: &str,
    right: &str,
) -> Result<(CameraInfo, CameraInfo), BagError> {
    let mut found: [Option<CameraInfo>; 2] = [None, None];
    let topics = [left, right];
    let wires = topics.map(|t| wire(bag, t));
    let mut visit = |m: BagMessage<'_>| -> Result<ControlFlow<()>, BagError> {
        if found[m.topic].is_none() {
            let info = CameraInfo::decode_as(m.data, wires[m.topic]).map_err(|source| {
                BagError::Message {
                    topic: topics[m.topic].to_string(),
                    index: 0,
                    source,
                }
            })?;
            found[m.topic] = Some(info);
        }
        Ok(if found.iter().all(Option::is_some) {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        })
    };
    bag.read(&topics, &mut visit)?;
    let [l, r] = found;
    let l = l.ok_or_else(|| BagError::NoCameraInfo { topic: left.into() })?;
    let r = r.ok_or_else(|| BagError::NoCameraInfo {
        topic: right.into(),
    })?;
    Ok((l, r))
}

/// Import a bag into a new dataset folder (see the module docs).
pub fn import(spec: &ImportSpec, progress: &dyn Progress) -> Result<ImportSummary, BagError> {
    check_options(spec)?;
    check_out(&spec.out)?;
    let bag = Bag::open(&spec.bag)?;
    check_topics(&bag, spec, None)?;
    let infos = if spec.rig_parts.has_camera() {
        None
    } else {
        Some((
            spec.left_info
                .clone()
                .unwrap_or_else(|| sibling_camera_info(&spec.left)),
            spec.right_info
                .clone()
                .unwrap_or_else(|| sibling_camera_info(&spec.right)),
        ))
    };
    if let Some((l, r)) = &infos {
        let explicit = spec.left_info.is_some() || spec.right_info.is_some();
        let absent: Vec<String> = [l, r]
            .into_iter()
            .filter(|t| bag.topic(t).is_none())
            .cloned()
            .collect();
        if !absent.is_empty() && !explicit {
            return Err(BagError::NoCamera {
                missing: absent,
                available: bag.topics().to_vec(),
            });
        }
    }
    let kinds = check_topics(
        &bag,
        spec,
        infos.as_ref().map(|(l, r)| (l.as_str(), r.as_str())),
    )?;
    let (camera, source, rectification) = match &infos {
        Some((l, r)) => {
            let (li, ri) = first_camera_infos(&bag, l, r)?;
            let camera = stereo_camera((l, &li), (r, &ri))?;
            let rectification = stereo_rectification((l, &li), (r, &ri))?;
            (
                Some(camera),
                CameraSource::CameraInfo(l.clone(), r.clone()),
                rectification,
            )
        }
        None => (None, CameraSource::RigParts, None),
    };
    // The rig of the bag's images; the written one is resized with them.
    let rig = spec.rig_parts.rig(camera.as_ref())?;
    let bag_size = (rig.camera.width, rig.camera.height);
    let (written_rig, resize) = match spec.resize {
        Some(size) => (
            resized_rig(&rig, size)?,
            Some(size).filter(|s| *s != bag_size),
        ),
        None => (rig, None),
    };
    let camera_name = match &source {
        CameraSource::CameraInfo(l, _) => format!("camera_info {l}"),
        CameraSource::RigParts => "the --rig-parts camera".to_string(),
    };

    let temp = temp_dir(&spec.out)?;
    let result = (|| {
        for sub in ["left", "right"] {
            std::fs::create_dir_all(temp.join(sub)).map_err(|source| BagError::Write {
                path: temp.join(sub),
                source,
            })?;
        }
        let mut run = Run::new(spec, &bag, &rig, kinds, camera_name, &temp);
        run.rectification = rectification;
        run.resize = resize;
        let totals: Option<u64> = run
            .topics
            .iter()
            .map(|t| bag.topic(t).and_then(|t| t.count))
            .sum();
        progress.start(totals.unwrap_or(0), "reading bag");
        let topics = run.topics.clone();
        let names: Vec<&str> = topics.iter().map(String::as_str).collect();
        let outcome = bag.read(&names, &mut |m| {
            progress.inc(1);
            run.message(m, progress)
        })?;
        run.finish(progress)?;
        progress.finish();
        let mut summary = run.write_dataset(
            spec,
            &bag,
            written_rig,
            source,
            outcome.messages,
            outcome.truncated,
        )?;
        summary.resized = spec.resize.map(|to| (bag_size, to));
        Ok(summary)
    })();
    match result {
        Ok(mut summary) => {
            if spec.out.is_dir() {
                // Only an empty folder gets here (check_out).
                let _ = std::fs::remove_dir(&spec.out);
            }
            std::fs::rename(&temp, &spec.out).map_err(|source| BagError::Write {
                path: spec.out.clone(),
                source,
            })?;
            summary.out = spec.out.clone();
            Ok(summary)
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&temp);
            Err(e)
        }
    }
}

fn check_options(spec: &ImportSpec) -> Result<(), BagError> {
    let bad = |option, message: String| Err(BagError::Option { option, message });
    if spec.every == 0 {
        return bad("--every", "must be at least 1".into());
    }
    if let Some(rate) = spec.rate_hz
        && !(rate > 0.0 && rate.is_finite())
    {
        return bad(
            "--rate",
            format!("must be a positive rate in Hz, got {rate}"),
        );
    }
    if !(spec.max_skew_ms >= 0.0 && spec.max_skew_ms.is_finite()) {
        return bad(
            "--max-skew-ms",
            format!("must be >= 0, got {}", spec.max_skew_ms),
        );
    }
    for (option, v) in [("--start", spec.start_s), ("--end", spec.end_s)] {
        if let Some(v) = v
            && !(v >= 0.0 && v.is_finite())
        {
            return bad(option, format!("must be >= 0 seconds, got {v}"));
        }
    }
    if let (Some(s), Some(e)) = (spec.start_s, spec.end_s)
        && !(e > s)
    {
        return bad("--end", format!("{e} s must be after --start {s} s"));
    }
    if let Some(size) = spec.resize {
        check_resize(size)?;
    }
    if spec.left == spec.right {
        return bad(
            "--right",
            format!("is the same topic as --left ({})", spec.left),
        );
    }
    Ok(())
}

fn check_out(out: &Path) -> Result<(), BagError> {
    match std::fs::read_dir(out) {
        Ok(mut entries) => {
            if entries.next().is_some() {
                return Err(BagError::OutputExists {
                    path: out.to_path_buf(),
                });
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(_) if out.exists() => Err(BagError::OutputExists {
            path: out.to_path_buf(),
        }),
        Err(source) => Err(BagError::Write {
            path: out.to_path_buf(),
            source,
        }),
    }
}

/// A fresh temporary folder beside `out` (same filesystem, so the final rename is atomic).
fn temp_dir(out: &Path) -> Result<PathBuf, BagError> {
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(|source| BagError::Write {
        path: parent.clone(),
        source,
    })?;
    let name = out
        .file_name()
        .map_or_else(|| "dataset".into(), |n| n.to_string_lossy().to_string());
    let temp = parent.join(format!(".{name}.importing-{}", std::process::id()));
    if temp.exists() {
        let _ = std::fs::remove_dir_all(&temp);
    }
    std::fs::create_dir(&temp).map_err(|source| BagError::Write {
        path: temp.clone(),
        source,
    })?;
    Ok(temp)
}

/// How far the images may run ahead of the IMU before a pair stops waiting for its samples.
const MAX_IMU_LAG_NS: i64 = 1_000_000_000;

/// Most pairs held waiting for IMU samples.
const MAX_WAITING: usize = 64;

/// A pair with its roll, ready to be decoded and written.
struct Ready {
    left: Stamped,
    right: Stamped,
    roll_deg: Option<f64>,
}

/// A written frame's metadata.
struct Written {
    stamp_ns: i64,
    roll_deg: Option<f64>,
}

/// The state of one import pass.
struct Run<'a> {
    topics: Vec<String>,
    kinds: [ImageKind; 2],
    /// Serialisation of the left, right and IMU topics.
    wires: [Wire; 3],
    camera_size: (u32, u32),
    camera_name: String,
    /// The maps of raw streams, built once per camera.
    rectification: Option<StereoRectification>,
    /// The size images are resized to, when it differs from the bag's.
    resize: Option<(u32, u32)>,
    dir: &'a Path,
    pairer: Pairer,
    track: Option<RollTrack>,
    mount: ImuMount,
    waiting: VecDeque<Pair>,
    batch: Vec<Ready>,
    batch_size: usize,
    written: Vec<Written>,
    counts: [u64; 3],
    imu_unusable: u64,
    paired: u64,
    in_range: u64,
    outside_range: u64,
    skipped_every: u64,
    every: u64,
    skipped_rate: u64,
    /// `--rate`: the smallest stamp gap between kept pairs, ns, and the last kept stamp.
    min_gap_ns: Option<i64>,
    last_kept_ns: Option<i64>,
    origin_ns: Option<u64>,
    window_s: (Option<f64>, Option<f64>),
    latest_image_ns: Option<i64>,
}

impl<'a> Run<'a> {
    fn new(
        spec: &ImportSpec,
        bag: &Bag,
        rig: &Rig,
        kinds: [ImageKind; 2],
        camera_name: String,
        dir: &'a Path,
    ) -> Self {
        let mut topics = vec![spec.left.clone(), spec.right.clone()];
        if let Some(imu) = &spec.imu {
            topics.push(imu.clone());
        }
        let wires = [0, 1, 2].map(|i| topics.get(i).map_or(Wire::Cdr, |t| wire(bag, t)));
        Self {
            topics,
            kinds,
            wires,
            camera_size: (rig.camera.width, rig.camera.height),
            camera_name,
            rectification: None,
            resize: None,
            dir,
            pairer: Pairer::new((spec.max_skew_ms * 1e6).round() as i64),
            track: spec.imu.as_ref().map(|_| RollTrack::new()),
            mount: spec.imu_mount,
            waiting: VecDeque::new(),
            batch: Vec::new(),
            batch_size: (4 * rayon::current_num_threads()).max(8),
            written: Vec::new(),
            counts: [0; 3],
            imu_unusable: 0,
            paired: 0,
            in_range: 0,
            outside_range: 0,
            skipped_every: 0,
            every: spec.every,
            skipped_rate: 0,
            min_gap_ns: spec.rate_hz.map(|r| (1e9 / r).round() as i64),
            last_kept_ns: None,
            origin_ns: bag.start_ns(),
            window_s: (spec.start_s, spec.end_s),
            latest_image_ns: None,
        }
    }

    fn message(
        &mut self,
        m: BagMessage<'_>,
        progress: &dyn Progress,
    ) -> Result<ControlFlow<()>, BagError> {
        let origin = *self.origin_ns.get_or_insert(m.log_time_ns);
        let index = self.counts[m.topic];
        self.counts[m.topic] += 1;
        let decode_error = |source| BagError::Message {
            topic: self.topics[m.topic].clone(),
            index,
            source,
        };
        if m.topic == 2 {
            let imu = Imu::decode_as(m.data, self.wires[2]).map_err(decode_error)?;
            match Attitude::from_imu(&imu, &self.mount) {
                Some(att) => {
                    if let Some(track) = &mut self.track {
                        track.push(imu.header.stamp_ns, att);
                    }
                }
                None => self.imu_unusable += 1,
            }
        } else {
            let header = Header::peek_as(m.data, self.wires[m.topic]).map_err(decode_error)?;
            self.latest_image_ns = Some(
                self.latest_image_ns
                    .map_or(header.stamp_ns, |l| l.max(header.stamp_ns)),
            );
            let pairs = self.pairer.push(
                m.topic,
                Stamped {
                    stamp_ns: header.stamp_ns,
                    log_time_ns: m.log_time_ns,
                    index,
                    data: m.data.to_vec(),
                },
            );
            for pair in pairs {
                self.pair(pair, origin);
            }
        }
        self.settle(false);
        if self.batch.len() >= self.batch_size {
            self.flush(progress)?;
        }
        // The bag is in receive order: well past --end nothing more is wanted.
        if let Some(end) = self.window_s.1
            && m.log_time_ns > origin.saturating_add(((end + 2.0) * 1e9) as u64)
        {
            return Ok(ControlFlow::Break(()));
        }
        Ok(ControlFlow::Continue(()))
    }

    fn pair(&mut self, pair: Pair, origin: u64) {
        self.paired += 1;
        let t = (pair.0.log_time_ns as f64 - origin as f64) / 1e9;
        let (start, end) = self.window_s;
        if start.is_some_and(|s| t < s) || end.is_some_and(|e| t > e) {
            self.outside_range += 1;
            return;
        }
        let k = self.in_range;
        self.in_range += 1;
        if !k.is_multiple_of(self.every) {
            self.skipped_every += 1;
            return;
        }
        let stamp = pair.0.stamp_ns;
        if let (Some(gap), Some(last)) = (self.min_gap_ns, self.last_kept_ns)
            && stamp - last < gap
        {
            self.skipped_rate += 1;
            return;
        }
        self.last_kept_ns = Some(stamp);
        self.waiting.push_back(pair);
    }

    /// Move pairs whose roll is settled to the batch; forget IMU samples no longer needed.
    ///
    /// A pair waits for an IMU sample at or after its stamp, but not for an IMU that has
    /// fallen [`MAX_IMU_LAG_NS`] behind the images (stopped, or recorded late), nor beyond
    /// [`MAX_WAITING`] pairs.
    fn settle(&mut self, last: bool) {
        while let Some((left, _)) = self.waiting.front() {
            let t = left.stamp_ns;
            let overdue = self.waiting.len() > MAX_WAITING
                || self
                    .latest_image_ns
                    .is_some_and(|l| l > t.saturating_add(MAX_IMU_LAG_NS));
            let roll = match &self.track {
                None => None,
                Some(track) if last || overdue || track.settled(t) => {
                    track.roll_at(t).map(f64::to_degrees)
                }
                Some(_) => break,
            };
            let Some((left, right)) = self.waiting.pop_front() else {
                break;
            };
            self.batch.push(Ready {
                left,
                right,
                roll_deg: roll,
            });
        }
        let floor = [
            self.waiting.front().map(|(l, _)| l.stamp_ns),
            self.pairer.earliest_waiting(),
        ]
        .into_iter()
        .flatten()
        .min()
        .or(self.latest_image_ns);
        if let Some(track) = &mut self.track {
            let floor = floor.or(track.latest());
            if let Some(f) = floor {
                track.prune_before(f.saturating_sub(MAX_GAP_NS));
            }
        }
    }

    fn finish(&mut self, progress: &dyn Progress) -> Result<(), BagError> {
        let origin = self.origin_ns.unwrap_or(0);
        for pair in self.pairer.finish() {
            self.pair(pair, origin);
        }
        self.settle(true);
        self.flush(progress)
    }

    /// Decode, check and write the batch in parallel; frames keep their order.
    fn flush(&mut self, progress: &dyn Progress) -> Result<(), BagError> {
        let first = self.written.len();
        let batch = std::mem::take(&mut self.batch);
        let results: Vec<Result<(), BagError>> = batch
            .par_iter()
            .enumerate()
            .map(|(i, r)| self.write_pair(first + i, r))
            .collect();
        for r in results {
            r?;
        }
        self.written.extend(batch.into_iter().map(|r| Written {
            stamp_ns: r.left.stamp_ns,
            roll_deg: r.roll_deg,
        }));
        progress.status(&format!("{} pairs written", self.written.len()));
        Ok(())
    }

    fn decode(&self, side: usize, m: &Stamped) -> Result<RgbImage, BagError> {
        let topic = &self.topics[side];
        let message_error = |source| BagError::Message {
            topic: topic.clone(),
            index: m.index,
            source,
        };
        let pixel_error = |source| BagError::Pixels {
            topic: topic.clone(),
            stamp_ns: m.stamp_ns,
            source,
        };
        match self.kinds[side] {
            ImageKind::Raw => {
                let image = Image::decode_as(&m.data, self.wires[side]).map_err(message_error)?;
                raw_to_rgb(&image).map_err(pixel_error)
            }
            ImageKind::Compressed => {
                let image =
                    CompressedImage::decode_as(&m.data, self.wires[side]).map_err(message_error)?;
                compressed_to_rgb(&image).map_err(pixel_error)
            }
        }
    }

    fn write_pair(&self, index: usize, r: &Ready) -> Result<(), BagError> {
        let (left, right) = rayon::join(|| self.decode(0, &r.left), || self.decode(1, &r.right));
        let (left, right) = (left?, right?);
        if left.dimensions() != right.dimensions() {
            return Err(BagError::StereoSize {
                left_topic: self.topics[0].clone(),
                right_topic: self.topics[1].clone(),
                stamp_ns: r.left.stamp_ns,
                left: left.dimensions(),
                right: right.dimensions(),
            });
        }
        if left.dimensions() != self.camera_size {
            return Err(BagError::ImageSize {
                topic: self.topics[0].clone(),
                stamp_ns: r.left.stamp_ns,
                found: left.dimensions(),
                expected: self.camera_size,
                camera: self.camera_name.clone(),
            });
        }
        let (left, right) = match &self.rectification {
            None => (left, right),
            Some(maps) => {
                let rectify = |side: usize, map: &crate::rectify::RectifyMap, image: &RgbImage| {
                    map.apply(image).map_err(|source| BagError::RectifyImage {
                        topic: self.topics[side].clone(),
                        stamp_ns: r.left.stamp_ns,
                        source: Box::new(source),
                    })
                };
                let (l, rr) = rayon::join(
                    || rectify(0, &maps.left, &left),
                    || rectify(1, &maps.right, &right),
                );
                (l?, rr?)
            }
        };
        let (left, right) = match self.resize {
            None => (left, right),
            Some((w, h)) => rayon::join(
                || imageops::resize(&left, w, h, RESIZE_FILTER),
                || imageops::resize(&right, w, h, RESIZE_FILTER),
            ),
        };
        for (side, image) in [("left", &left), ("right", &right)] {
            let path = self.dir.join(image_path(side, index));
            let png = adacrop_data::encode_png(image, false).map_err(|e| BagError::Encode {
                path: path.clone(),
                message: e.to_string(),
            })?;
            std::fs::write(&path, png).map_err(|source| BagError::Write { path, source })?;
        }
        Ok(())
    }

    fn write_dataset(
        &self,
        spec: &ImportSpec,
        bag: &Bag,
        rig: Rig,
        camera: CameraSource,
        messages: u64,
        truncated: Vec<Truncation>,
    ) -> Result<ImportSummary, BagError> {
        let n = self.written.len();
        if n == 0 {
            return Err(BagError::NoPairs {
                detail: format!(
                    "{} left and {} right images read, {} paired within {} ms, {} outside --start/--end",
                    self.counts[0],
                    self.counts[1],
                    self.paired,
                    spec.max_skew_ms,
                    self.outside_range
                ),
            });
        }
        let splits = spec.splits.assign(n);
        let name = spec.name.clone().unwrap_or_else(|| {
            spec.bag
                .file_stem()
                .map_or_else(|| "rosbag".into(), |s| s.to_string_lossy().to_string())
        });
        let mut dataset = Dataset::new(name, rig);
        dataset.frames = self
            .written
            .iter()
            .zip(&splits)
            .enumerate()
            .map(|(i, (w, split))| Frame {
                id: frame_id(i),
                left: image_path("left", i),
                right: Some(image_path("right", i)),
                imu_roll_deg: w.roll_deg,
                split: *split,
                keypoints: None,
                pose: None,
                stamp_ns: Some(w.stamp_ns),
            })
            .collect();
        dataset.write(self.dir)?;
        let mut split_counts: Vec<(Split, usize)> = Vec::new();
        for s in &splits {
            match split_counts.last_mut() {
                Some((last, k)) if last == s => *k += 1,
                _ => split_counts.push((*s, 1)),
            }
        }
        let roll_known = self.written.iter().filter(|w| w.roll_deg.is_some()).count();
        let mut notes = bag.notes().to_vec();
        if self.rectification.is_some() {
            for topic in &self.topics[..2] {
                let name = topic.rsplit('/').next().unwrap_or(topic);
                if name.contains("rect") {
                    notes.push(format!(
                        "{topic} is named as a rectified topic, but its camera_info has a non-zero D, so it was rectified on import; if its images were rectified already, import again with the rectified `camera` in --rig-parts"
                    ));
                }
            }
        }
        Ok(ImportSummary {
            out: self.dir.to_path_buf(),
            storage: bag.storage(),
            files: bag.files().count(),
            messages,
            images: (self.counts[0], self.counts[1]),
            paired: self.paired,
            written: n,
            unpaired: self.pairer.unpaired(),
            outside_range: self.outside_range,
            skipped_every: self.skipped_every,
            skipped_rate: self.skipped_rate,
            imu: spec
                .imu
                .as_ref()
                .map(|t| (t.clone(), self.counts[2], self.imu_unusable)),
            roll_known,
            roll_missing: n - roll_known,
            splits: split_counts,
            rig,
            camera,
            rectified: self.rectification.as_ref().map(|m| {
                [
                    (m.left.model(), m.left.coverage()),
                    (m.right.model(), m.right.coverage()),
                ]
            }),
            resized: None,
            truncated,
            notes,
            max_skew_ms: spec.max_skew_ms,
        })
    }
}

fn frame_id(i: usize) -> String {
    format!("{i:06}")
}

fn image_path(side: &str, i: usize) -> String {
    format!("{side}/{}.png", frame_id(i))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_plans_parse_and_assign_contiguous_blocks() -> Result<(), BagError> {
        let plan = SplitPlan::parse("adapt=0.8,val=0.2")?;
        let s = plan.assign(10);
        assert_eq!(s.iter().filter(|x| **x == Split::Adapt).count(), 8);
        assert_eq!(s[8..], [Split::Val, Split::Val]);
        assert_eq!(SplitPlan::default().assign(3), vec![Split::Adapt; 3]);
        for bad in [
            "adapt=0.5",
            "adapt=0.5,adapt=0.5",
            "test=1",
            "adapt",
            "adapt=x",
            "adapt=-1,val=2",
        ] {
            assert!(SplitPlan::parse(bad).is_err(), "{bad}");
        }
        Ok(())
    }

    #[test]
    fn resize_sizes_parse_and_bad_ones_are_one_line() -> Result<(), BagError> {
        assert_eq!(parse_resize("320x224")?, (320, 224));
        assert_eq!(parse_resize(" 32X24 ")?, (32, 24));
        for bad in [
            "0x10", "10x0", "abc", "320", "320x", "x224", "-1x5", "3.5x2", "1x2x3", "",
        ] {
            let e = parse_resize(bad)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(
                e.starts_with("--resize: ") && !e.contains('\n'),
                "{bad}: {e}"
            );
        }
        let zero = parse_resize("0x10").err().map(|e| e.to_string());
        assert_eq!(
            zero.as_deref(),
            Some("--resize: 0x10: width and height must be > 0")
        );
        Ok(())
    }

    #[test]
    fn camera_info_sits_beside_the_image_topic() {
        assert_eq!(
            sibling_camera_info("/zed/left/image_rect_color"),
            "/zed/left/camera_info"
        );
        assert_eq!(sibling_camera_info("image"), "camera_info");
    }
}
