//! `adacrop follow`: predict a drive frame by frame with the current model while adapting it in
//! the background on a ring buffer of recent stereo pairs (see `docs/follow.md`).

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use adacrop_demo::plots::plot_follow_report;
use adacrop_follow::{
    FollowConfig, FollowOptions, FollowReport, FollowRun, PredictionLine, follow,
};
use anyhow::Context;

use crate::progress::Bar;

/// Arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Source checkpoint (a checkpoint folder, or a train-source run folder). Never modified.
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// The drive: a dataset folder whose frames carry `stamp_ns` (`adacrop synth --sequence`,
    /// `adacrop import rosbag`), replayed in stamp order whatever their split; or a bag (a
    /// rosbag2 folder, a .mcap or .db3 file, a ROS 1 .bag), imported first into OUT/drive/
    /// with --left, --right, --rig-parts (and --imu, ...) as `adacrop import rosbag` takes them.
    #[arg(long, value_name = "DIR|BAG")]
    pub source: PathBuf,
    /// Bag source: left image topic.
    #[arg(long, value_name = "TOPIC")]
    pub left: Option<String>,
    /// Bag source: right image topic.
    #[arg(long, value_name = "TOPIC")]
    pub right: Option<String>,
    /// Bag source: IMU topic (without it every frame's roll is null).
    #[arg(long, value_name = "TOPIC")]
    pub imu: Option<String>,
    /// Bag source: the rig parts file (`mount`, `field`, optionally `camera`).
    #[arg(long, value_name = "FILE")]
    pub rig_parts: Option<PathBuf>,
    /// Bag source: left camera_info topic (default: beside the left image topic).
    #[arg(long, value_name = "TOPIC")]
    pub left_info: Option<String>,
    /// Bag source: right camera_info topic (default: beside the right image topic).
    #[arg(long, value_name = "TOPIC")]
    pub right_info: Option<String>,
    /// Bag source: largest left/right stamp difference of a pair, ms.
    #[arg(long, default_value_t = 5.0, value_name = "MS")]
    pub max_skew_ms: f64,
    /// Bag source: the IMU's mount on the robot, REP-103 degrees (as `import rosbag`).
    #[arg(long, value_name = "ROLL,PITCH,YAW", allow_hyphen_values = true)]
    pub imu_to_robot: Option<String>,
    /// Bag source: resize the images (and the camera) to WxH on import.
    #[arg(long, value_name = "WxH")]
    pub resize: Option<String>,
    /// Follow config (JSON, e.g. configs/follow.json); built-in defaults otherwise.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Run folder to create: predictions.jsonl, report.json, follow.png, checkpoint/, jobs/.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Replay frames at their stamps; when prediction falls behind, frames are dropped and
    /// counted. Without it, frames are read as fast as they are predicted.
    #[arg(long)]
    pub realtime: bool,
    /// Predict only: no background adaptation (the baseline of a follow run).
    #[arg(long)]
    pub no_adapt: bool,
    /// Run the adaptation jobs in the predictor's thread as soon as they are due and write no
    /// times: a drive and a seed give the same predictions, swaps and checkpoint bytes.
    #[arg(long, conflicts_with = "realtime")]
    pub deterministic: bool,
    /// Also stream every prediction line: `-` for stdout (the summary then goes to stderr),
    /// or a file (a named pipe, say).
    #[arg(long, value_name = "FILE|-")]
    pub jsonl: Option<PathBuf>,
    /// Override the adaptation seed.
    #[arg(long, value_name = "S")]
    pub seed: Option<u64>,
    /// Add this much time to every frame's prediction (tests of --realtime).
    #[arg(long, value_name = "MS", hide = true)]
    pub slow_predictor_ms: Option<u64>,
}

/// Run the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let mut config = match &args.config {
        Some(path) => FollowConfig::load(path)?,
        None => FollowConfig::default(),
    };
    if let Some(seed) = args.seed {
        config.adapt.seed = seed;
    }
    let source = drive_folder(&args)?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                // A second Ctrl-C: leave now (checkpoint/ and predictions.jsonl stay valid).
                std::process::exit(130);
            }
            eprintln!("stopping after the frame in progress (Ctrl-C again to quit now)");
        })
        .context("cannot install the Ctrl-C handler")?;
    }
    let to_stdout = args.jsonl.as_deref().is_some_and(|p| p.as_os_str() == "-");
    let mut sink: Option<Box<dyn Write>> = match &args.jsonl {
        None => None,
        Some(_) if to_stdout => Some(Box::new(std::io::stdout())),
        Some(path) => Some(Box::new(
            std::fs::File::create(path).with_context(|| format!("--jsonl {}", path.display()))?,
        )),
    };
    let mut sink_error = None;
    let mut on_line = |line: &str| {
        if let Some(w) = sink.as_mut()
            && let Err(e) = writeln!(w, "{line}").and_then(|()| w.flush())
        {
            sink_error.get_or_insert(e);
        }
    };
    let bar = Bar::new();
    let report = follow(FollowOptions {
        checkpoint: &args.checkpoint,
        source: &source,
        out: &args.out,
        config,
        realtime: args.realtime,
        adapt: !args.no_adapt,
        deterministic: args.deterministic,
        on_line: args
            .jsonl
            .is_some()
            .then_some(&mut on_line as &mut dyn FnMut(&str)),
        stop: Some(&stop),
        extra_latency: Duration::from_millis(args.slow_predictor_ms.unwrap_or(0)),
        progress: &bar,
    })?;
    if let Some(e) = sink_error {
        eprintln!("warning: --jsonl stream: {e}");
    }
    let run = FollowRun::new(&args.out);
    let lines = read_lines(&run.predictions());
    if let Err(e) = plot_follow_report(&run.root.join("follow.png"), &report, &lines) {
        eprintln!("warning: could not draw follow.png: {e:#}");
    }
    let summary = summary(&run, &report);
    if to_stdout {
        eprint!("{summary}");
    } else {
        print!("{summary}");
    }
    Ok(())
}

/// Whether `path` is a bag rather than a dataset folder.
fn is_bag(path: &std::path::Path) -> bool {
    if path.is_dir() {
        return path.join("metadata.yaml").is_file() && !path.join("dataset.json").is_file();
    }
    matches!(
        path.extension().and_then(|e| e.to_str()),
        Some("mcap" | "db3" | "bag")
    )
}

/// The dataset folder to follow: `--source` itself, or the bag imported into OUT/drive/.
fn drive_folder(args: &Args) -> anyhow::Result<PathBuf> {
    if !is_bag(&args.source) {
        anyhow::ensure!(
            args.source.is_dir(),
            "--source {}: neither a dataset folder nor a bag (.mcap, .db3, .bag or a rosbag2 \
             folder)",
            args.source.display()
        );
        return Ok(args.source.clone());
    }
    let (Some(left), Some(right), Some(rig_parts)) = (
        args.left.clone(),
        args.right.clone(),
        args.rig_parts.clone(),
    ) else {
        anyhow::bail!(
            "--source {} is a bag: --left, --right and --rig-parts are needed to import it",
            args.source.display()
        );
    };
    let out = FollowRun::new(&args.out).root.join("drive");
    let input = crate::cmd::import::BagInput {
        left,
        right,
        imu: args.imu.clone(),
        rig_parts,
        left_info: args.left_info.clone(),
        right_info: args.right_info.clone(),
        max_skew_ms: args.max_skew_ms,
        imu_to_robot: args.imu_to_robot.clone(),
        resize: args.resize.clone(),
    };
    let spec = crate::cmd::import::bag_spec(args.source.clone(), out.clone(), input, "adapt=1")?;
    let summary = adacrop_bag::import(&spec, &Bar::new())
        .with_context(|| format!("importing {}", args.source.display()))?;
    eprintln!("{}", summary.report());
    Ok(out)
}

/// The complete lines of `predictions.jsonl` (a line cut short by a kill is skipped).
fn read_lines(path: &std::path::Path) -> Vec<PredictionLine> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

fn summary(run: &FollowRun, r: &FollowReport) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "followed {} of {} frames of {} ({} dropped){}",
        r.predicted,
        r.frames,
        r.source,
        r.dropped,
        if r.interrupted { "; interrupted" } else { "" }
    );
    for (name, part) in [
        ("latency, all frames", r.latency.all),
        ("latency, no job running", r.latency.idle),
        ("latency, a job running", r.latency.training),
    ] {
        if let Some(p) = part {
            let _ = writeln!(
                s,
                "{name:<26} p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms ({} frames)",
                p.total_ms.p50, p.total_ms.p99, p.total_ms.max, p.frames
            );
        }
    }
    if r.adapt {
        let _ = writeln!(
            s,
            "buffer: {} pairs entered (capacity {}); {} job(s), {} swap(s)",
            r.buffer.admitted,
            r.buffer.capacity,
            r.jobs.len(),
            r.swaps.len()
        );
        for j in &r.jobs {
            let outcome = match (&j.error, j.swapped, &j.kept_step, &j.swap_verdict) {
                (Some(e), ..) => format!("failed: {e}"),
                (None, true, ..) => "published".to_string(),
                (None, false, _, Some(v)) => format!("not published ({v})"),
                (None, false, Some(k), None) => format!("kept {k}: nothing to publish"),
                (None, false, None, None) => "kept nothing".to_string(),
            };
            let gate = j
                .stage1
                .as_ref()
                .map(|st| format!(" [{st}]"))
                .unwrap_or_default();
            let labels = j
                .labels
                .as_ref()
                .map(|l| format!(" [{} intercept labels]", l.accepted_intercepts()))
                .unwrap_or_default();
            let _ = writeln!(
                s,
                "  job {} {} at frame {} on {} pairs{gate}{labels}: {outcome}",
                j.index, j.kind, j.started_at_frame, j.pairs
            );
        }
    }
    let labelled: Vec<_> = r
        .windows
        .iter()
        .filter(|w| w.mean_l1_px.is_some())
        .collect();
    if let (Some(first), Some(last)) = (labelled.first(), labelled.last()) {
        let f = |w: &adacrop_follow::report::WindowL1| {
            w.mean_l1_px
                .map(|l| format!("{:.1} / {:.1} / {:.1}", l[0], l[1], l[2]))
                .unwrap_or_default()
        };
        let _ = writeln!(
            s,
            "mean L1 VP / left / right (px): first window {} ({:.0}-{:.0} s), last window {} ({:.0}-{:.0} s)",
            f(first),
            first.start_s,
            first.end_s,
            f(last),
            last.start_s,
            last.end_s
        );
    }
    for n in &r.notes {
        let _ = writeln!(s, "note: {n}");
    }
    let _ = writeln!(
        s,
        "model in {}: version {} ({}); peak RSS {}",
        run.checkpoint().display(),
        r.final_version,
        r.final_step,
        r.peak_rss_mb
            .map(|m| format!("{m:.0} MB"))
            .unwrap_or_else(|| "unknown".into())
    );
    let _ = writeln!(s, "wrote {}", run.root.display());
    s
}
