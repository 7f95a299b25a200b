//! `adacrop synth`: render a synthetic stereo under-canopy field dataset with exact labels, from a
//! shipped domain, a domain file or a random field (`--domain random`); independent random poses
//! (`--frames`) or a continuous drive along the rows (`--sequence --seconds`), optionally also
//! written as a rosbag2 MCAP file (`--bag`).

use std::path::{Path, PathBuf};

use adacrop_bag::ImuReading;
use adacrop_geometry::Rig;
use adacrop_synth::{
    Domain, GenerateSpec, PoseRanges, RenderOptions, SequenceSpec, SequenceTiming, SplitPlan,
    Synthesizer,
};
use anyhow::Context;

use crate::progress::Bar;

/// Arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Domain: a shipped name (early-corn, late-green-corn, late-brown-corn, orchard,
    /// debug-markers), a path to a domain .json file, or `random`: a random field drawn from
    /// --seed (corn or orchard; an orchard draw uses the built-in orchard rig unless --rig is
    /// given).
    #[arg(long)]
    pub domain: String,
    /// Number of frames to render at independent random poses (1 to 10,000,000).
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=10_000_000),
          required_unless_present = "sequence", conflicts_with = "sequence")]
    pub frames: Option<usize>,
    /// Render a continuous drive along the rows instead of independent poses: the lateral offset
    /// follows smooth low-frequency waves at 0.5 m/s with heading = the path's slope, pitch and
    /// roll follow ground bumps (all within the range flags); frames carry `stamp_ns` at --fps,
    /// and the IMU (roll, pitch; noise --imu-sigma-deg plus a bias per sequence of at most
    /// that size) is written to imu.jsonl at --imu-hz. Needs --seconds.
    #[arg(long, requires = "seconds")]
    pub sequence: bool,
    /// Length of the drive, seconds (--sequence; > 0).
    #[arg(long, requires = "sequence")]
    pub seconds: Option<f64>,
    /// Camera frame rate of the drive, Hz (--sequence; > 0).
    #[arg(long, default_value_t = 15.0)]
    pub fps: f64,
    /// IMU sample rate of the drive, Hz (--sequence; at least --fps).
    #[arg(long, default_value_t = 200.0)]
    pub imu_hz: f64,
    /// Also write the drive as a rosbag2 MCAP file (--sequence only), as `ros2 bag record -s
    /// mcap` would have recorded it: sensor_msgs/Image rgb8 on /stereo/left/image_raw and
    /// /stereo/right/image_raw, sensor_msgs/CameraInfo (zero distortion, the rig's P) on
    /// /stereo/left/camera_info and /stereo/right/camera_info once per frame at its stamp, and
    /// sensor_msgs/Imu (orientation from the IMU's roll and pitch, gravity in
    /// linear_acceleration) on /imu/data per IMU sample. `adacrop import rosbag` reads it back.
    #[arg(long, value_name = "OUT.mcap", requires = "sequence")]
    pub bag: Option<PathBuf>,
    /// Dataset seed (same seed, domain and rig = byte-identical output).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Rig JSON (default: the built-in default rig, as configs/rigs/default.json).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Split blocks in order, e.g. `adapt=300,val=50`; frames left over are `train`
    /// (default: all frames are `train`).
    #[arg(long)]
    pub splits: Option<String>,
    /// Output folder (created; existing files with the same names are replaced, and an existing
    /// dataset.json is removed before rendering starts).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the resolved domain JSON to this file (any domain, random included), so that
    /// `--domain FILE` with the same seed and rig renders the same field again.
    #[arg(long, value_name = "FILE")]
    pub write_domain: Option<PathBuf>,
    /// Largest |lateral offset|, metres (default, and at most: the physical bound
    /// s/2 - robot_width/2, where a wheel touches a row; larger values are refused).
    #[arg(long)]
    pub max_offset_m: Option<f64>,
    /// Largest |heading|, degrees (a bound, never exceeded, with --sequence).
    #[arg(long, default_value_t = 15.0)]
    pub heading_deg: f64,
    /// Largest |pitch|, degrees.
    #[arg(long, default_value_t = 3.0)]
    pub pitch_deg: f64,
    /// Largest |roll|, degrees.
    #[arg(long, default_value_t = 6.0)]
    pub roll_deg: f64,
    /// Standard deviation of the IMU roll error, degrees.
    #[arg(long, default_value_t = 0.5)]
    pub imu_sigma_deg: f64,
    /// Supersampling factor per axis (1..=4; 2 is the default quality).
    #[arg(long, default_value_t = 2)]
    pub supersample: usize,
}

/// Run the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let sequence = if args.sequence {
        let timing = SequenceTiming {
            seconds: args.seconds.unwrap_or(0.0),
            fps: args.fps,
            imu_hz: args.imu_hz,
        };
        timing.validate()?;
        Some(timing)
    } else {
        None
    };
    let frames = match (&sequence, args.frames) {
        (Some(t), _) => t.frames(),
        (None, Some(n)) => n,
        (None, None) => anyhow::bail!("--frames N or --sequence --seconds S is required"),
    };
    anyhow::ensure!(frames >= 1, "--frames must be at least 1");
    let random = args.domain == "random";
    let domain = if random {
        adacrop_synth::random_domain(args.seed)
    } else {
        Domain::resolve(&args.domain)?
    };
    // A random orchard needs the higher camera of the orchard rig.
    let orchard_rig = random && args.rig.is_none() && adacrop_synth::needs_orchard_rig(&domain);
    let rig = match &args.rig {
        Some(path) => Rig::from_json_file(path)?,
        None if orchard_rig => adacrop_synth::orchard_rig()?,
        None => Rig::default_rig(),
    };
    if random {
        eprintln!("drew `{}`: {}", domain.name, domain.description);
    }
    let splits = match &args.splits {
        Some(s) => SplitPlan::parse(s)?,
        None => SplitPlan::default(),
    };
    let spec = GenerateSpec {
        frames,
        seed: args.seed,
        splits,
        poses: PoseRanges {
            max_offset_m: args.max_offset_m,
            heading_deg: args.heading_deg,
            pitch_deg: args.pitch_deg,
            roll_deg: args.roll_deg,
            imu_sigma_deg: args.imu_sigma_deg,
        },
    };
    // Validate everything cheap before the texture is painted.
    spec.poses.validate()?;
    if let Some(path) = &args.bag {
        check_bag_path(path)?;
    }
    spec.splits.assign(spec.frames)?;
    let synth = Synthesizer::new(
        domain,
        &rig,
        RenderOptions {
            supersample: args.supersample,
        },
    )?;
    if let Some(path) = &args.write_domain {
        let mut json = synth.domain().to_json_pretty();
        json.push('\n');
        adacrop_data::write_atomic(path, json.as_bytes())
            .with_context(|| format!("writing the domain to {}", path.display()))?;
        let rig_hint = match &args.rig {
            Some(rig) => format!(" --rig {}", rig.display()),
            None if orchard_rig => " --rig configs/rigs/orchard.json".to_string(),
            None => String::new(),
        };
        eprintln!(
            "wrote the domain to {} (the same field again: --domain {} --seed {}{rig_hint})",
            path.display(),
            path.display(),
            args.seed
        );
    }
    let what = if random {
        let kind = if adacrop_synth::needs_orchard_rig(synth.domain()) {
            "orchard"
        } else {
            "corn"
        };
        let on_rig = if orchard_rig {
            ", on the built-in orchard rig configs/rigs/orchard.json"
        } else {
            ""
        };
        format!(" (random {kind} field{on_rig})")
    } else {
        String::new()
    };
    let bar = Bar::new();
    let dataset = match sequence {
        Some(timing) => {
            let seq = SequenceSpec {
                seed: spec.seed,
                timing,
                splits: spec.splits.clone(),
                poses: spec.poses,
            };
            let (dataset, imu) = adacrop_synth::generate_sequence(&synth, &seq, &args.out, &bar)
                .with_context(|| format!("rendering into {}", args.out.display()))?;
            eprintln!(
                "wrote {} IMU samples at {} Hz to {} (roll bias {:+.3} deg)",
                imu.samples.len(),
                timing.imu_hz,
                args.out.join(adacrop_synth::IMU_FILE).display(),
                imu.roll_bias_deg
            );
            if let Some(path) = &args.bag {
                write_bag(&args.out, &dataset, &imu, path)?;
            }
            dataset
        }
        None => adacrop_synth::generate(&synth, &spec, &args.out, &bar)
            .with_context(|| format!("rendering into {}", args.out.display()))?,
    };
    let count = |s: adacrop_data::Split| dataset.frames.iter().filter(|f| f.split == s).count();
    eprintln!(
        "wrote {} frames of `{}`{what} to {} (train {}, adapt {}, val {}; row spacing {} m)",
        dataset.frames.len(),
        dataset.name,
        args.out.join("dataset.json").display(),
        count(adacrop_data::Split::Train),
        count(adacrop_data::Split::Adapt),
        count(adacrop_data::Split::Val),
        dataset.rig.field.row_spacing_m
    );
    Ok(())
}

/// Refuse a `--bag` path whose folder does not exist or that is a folder, before rendering.
fn check_bag_path(path: &Path) -> anyhow::Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    anyhow::ensure!(
        dir.is_dir(),
        "--bag {}: the folder {} does not exist",
        path.display(),
        dir.display()
    );
    anyhow::ensure!(
        !path.is_dir(),
        "--bag {}: is a folder; give the .mcap file to write",
        path.display()
    );
    Ok(())
}

/// Write the drive in `out` as the rosbag2 MCAP file `path`.
fn write_bag(
    out: &Path,
    dataset: &adacrop_data::Dataset,
    imu: &adacrop_synth::ImuTrace,
    path: &Path,
) -> anyhow::Result<()> {
    let readings: Vec<ImuReading> = imu
        .samples
        .iter()
        .map(|s| ImuReading {
            stamp_ns: s.stamp_ns,
            roll_deg: s.roll_deg,
            pitch_deg: s.pitch_deg,
        })
        .collect();
    let summary = adacrop_bag::write_sequence_bag(out, dataset, &readings, path, &Bar::new())
        .with_context(|| format!("writing the bag {}", path.display()))?;
    let topics: Vec<String> = summary
        .topics
        .iter()
        .map(|(topic, n)| format!("{topic} {n}"))
        .collect();
    eprintln!(
        "wrote {} messages to {} ({})",
        summary.messages,
        path.display(),
        topics.join(", ")
    );
    Ok(())
}
