//! `adacrop import`: bring a robot recording into the dataset format. `import rosbag` reads a
//! rosbag2 bag (folder, .mcap or .db3) or a ROS 1 .bag of a stereo camera (rectified or raw
//! streams) and an IMU.

use std::path::PathBuf;

use adacrop_bag::{ImportSpec, ImuMount, RigParts, SplitPlan};
use anyhow::Context;

use crate::progress::Bar;

/// Arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub source: Source,
}

/// What to import from.
#[derive(Debug, clap::Subcommand)]
pub enum Source {
    /// A ROS 2 bag (rosbag2 folder, .mcap or .db3) or a ROS 1 .bag of a stereo camera and an
    /// IMU
    ///
    /// Pairs left and right images by header stamp, attaches the IMU roll at each left stamp
    /// and writes an unlabelled dataset (PNG pairs, dataset.json with the full rig). The camera
    /// comes from the camera_info topics beside the image topics (fx fy cx cy and baseline from
    /// P), or from a `camera` part in --rig-parts. Raw streams (non-zero D in camera_info) are
    /// rectified to P with K D R on import: distortion models plumb_bob, rational_polynomial and
    /// equidistant; any other is refused. See docs/real-data.md.
    Rosbag(RosbagArgs),
}

/// Arguments of `import rosbag`.
#[derive(Debug, clap::Args)]
pub struct RosbagArgs {
    /// The bag: a rosbag2 folder (metadata.yaml and its files), a .mcap or a .db3 file, or a
    /// ROS 1 .bag file (version 2.0, uncompressed chunks).
    pub bag: PathBuf,
    /// Left image topic (sensor_msgs/msg/Image or CompressedImage).
    #[arg(long)]
    pub left: String,
    /// Right image topic.
    #[arg(long)]
    pub right: String,
    /// IMU topic (sensor_msgs/msg/Imu); without it every frame's roll is null.
    #[arg(long)]
    pub imu: Option<String>,
    /// JSON file with the rig parts a bag cannot know: `mount`, `field` and optionally
    /// `camera` (which then replaces the bag's camera_info), as in configs/rigs/*.json.
    #[arg(long, value_name = "FILE")]
    pub rig_parts: PathBuf,
    /// Output dataset folder (must not exist, or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Left camera_info topic (default: `camera_info` beside the left image topic).
    #[arg(long, value_name = "TOPIC")]
    pub left_info: Option<String>,
    /// Right camera_info topic (default: `camera_info` beside the right image topic).
    #[arg(long, value_name = "TOPIC")]
    pub right_info: Option<String>,
    /// Keep every N-th pair (after pairing and --start/--end).
    #[arg(long, default_value_t = 1, value_name = "N",
          value_parser = clap::builder::RangedU64ValueParser::<u64>::new().range(1..))]
    pub every: u64,
    /// Keep at most HZ pairs per second of header time (a pair at least 1/HZ after the last
    /// kept one), after --every.
    #[arg(long, value_name = "HZ")]
    pub rate: Option<f64>,
    /// Keep pairs received at least SEC seconds after the bag's start.
    #[arg(long, value_name = "SEC")]
    pub start: Option<f64>,
    /// Keep pairs received at most SEC seconds after the bag's start.
    #[arg(long, value_name = "SEC")]
    pub end: Option<f64>,
    /// Largest left/right header stamp difference of a pair, milliseconds.
    #[arg(long, default_value_t = 5.0, value_name = "MS")]
    pub max_skew_ms: f64,
    /// Split blocks in time order as fractions adding up to 1, e.g. `adapt=0.8,val=0.2`.
    #[arg(long, default_value = "adapt=1")]
    pub splits: String,
    /// The IMU's mount on the robot: REP-103 roll, pitch, yaw in degrees of the IMU frame in the
    /// robot frame (a URDF joint's rpy), e.g. `180,0,90`.
    #[arg(long, value_name = "ROLL,PITCH,YAW", allow_hyphen_values = true)]
    pub imu_to_robot: Option<String>,
    /// Resize every image to WIDTHxHEIGHT (e.g. 320x224) after rectification, bilinear and
    /// antialiased, and scale the rig's camera with it (from camera_info or --rig-parts): fx by
    /// the width ratio, fy by the height ratio, the principal point about pixel centres
    /// (cx' = (cx + 0.5) * W'/W - 0.5), the baseline unchanged.
    #[arg(long, value_name = "WxH")]
    pub resize: Option<String>,
    /// Dataset name (default: the bag's file name).
    #[arg(long)]
    pub name: Option<String>,
}

/// Run the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.source {
        Source::Rosbag(args) => rosbag(args),
    }
}

fn parse_rpy(text: &str) -> anyhow::Result<ImuMount> {
    let values: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .ok()
        .filter(|v: &Vec<f64>| v.len() == 3 && v.iter().all(|x| x.is_finite()))
        .with_context(|| format!("--imu-to-robot: `{text}` is not three degrees ROLL,PITCH,YAW"))?;
    Ok(ImuMount::from_rpy_deg(values[0], values[1], values[2]))
}

/// What `import rosbag` needs besides the bag, the output folder and the frame selection; also
/// what `adacrop follow` takes to import a bag before following it.
pub struct BagInput {
    /// Left image topic.
    pub left: String,
    /// Right image topic.
    pub right: String,
    /// IMU topic.
    pub imu: Option<String>,
    /// The rig parts file.
    pub rig_parts: PathBuf,
    /// Left camera_info topic.
    pub left_info: Option<String>,
    /// Right camera_info topic.
    pub right_info: Option<String>,
    /// Largest left/right stamp difference of a pair, ms.
    pub max_skew_ms: f64,
    /// `--imu-to-robot ROLL,PITCH,YAW`.
    pub imu_to_robot: Option<String>,
    /// `--resize WxH`.
    pub resize: Option<String>,
}

/// The import spec of `bag` into `out`, every pair, all in the `adapt` split unless `splits`.
pub fn bag_spec(
    bag: PathBuf,
    out: PathBuf,
    input: BagInput,
    splits: &str,
) -> anyhow::Result<ImportSpec> {
    let imu_mount = match &input.imu_to_robot {
        Some(text) => parse_rpy(text)?,
        None => ImuMount::default(),
    };
    let resize = input
        .resize
        .as_deref()
        .map(adacrop_bag::parse_resize)
        .transpose()?;
    Ok(ImportSpec {
        splits: SplitPlan::parse(splits)?,
        rig_parts: RigParts::from_file(&input.rig_parts)?,
        bag,
        left: input.left,
        right: input.right,
        imu: input.imu,
        left_info: input.left_info,
        right_info: input.right_info,
        out,
        name: None,
        every: 1,
        rate_hz: None,
        start_s: None,
        end_s: None,
        max_skew_ms: input.max_skew_ms,
        imu_mount,
        resize,
    })
}

fn rosbag(args: RosbagArgs) -> anyhow::Result<()> {
    let bag = args.bag.display().to_string();
    let input = BagInput {
        left: args.left,
        right: args.right,
        imu: args.imu,
        rig_parts: args.rig_parts,
        left_info: args.left_info,
        right_info: args.right_info,
        max_skew_ms: args.max_skew_ms,
        imu_to_robot: args.imu_to_robot,
        resize: args.resize,
    };
    let mut spec = bag_spec(args.bag, args.out, input, &args.splits)?;
    spec.name = args.name;
    spec.every = args.every;
    spec.rate_hz = args.rate;
    spec.start_s = args.start;
    spec.end_s = args.end;
    let summary =
        adacrop_bag::import(&spec, &Bar::new()).with_context(|| format!("importing {bag}"))?;
    eprintln!("{}", summary.report());
    Ok(())
}
