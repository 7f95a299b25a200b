//! The follow loop: a reader thread replays the drive, the predictor predicts every frame with
//! the current model and writes `predictions.jsonl`, and the worker adapts in the background
//! (or, with `deterministic`, in the predictor's thread at fixed frame counts).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::time::{Duration, Instant};

use adacrop_data::{Progress, Side, read_rgb};
use adacrop_model::backend::{default_autodiff_device, default_device};
use adacrop_model::encoder::build_encoder;
use adacrop_train::TrainError;
use adacrop_train::evaluate::{navigation, predict_frame};
use adacrop_train::metrics::{l1_px, percentiles};
use adacrop_train::model::TrainedModel;
use adacrop_train::runlog::write_json;
use image::RgbImage;
use rayon::ThreadPool;

use crate::buffer::{BufferedPair, ModelSlot, Published, RingBuffer};
use crate::config::{FollowConfig, TrainPolicy};
use crate::error::FollowError;
use crate::report::{
    BufferReport, FOLLOW_REPORT_FORMAT, FollowReport, LatencyPart, LatencyReport, PredictionLine,
    peak_rss_mb, windows,
};
use crate::source::Drive;
use crate::worker::{Worker, WorkerLog, WorkerPaths};

/// Frames decoded ahead of the predictor.
const READ_AHEAD: usize = 2;

/// How to run.
pub struct FollowOptions<'a> {
    /// The source checkpoint (folder, or a run folder holding `checkpoint/`); only read.
    pub checkpoint: &'a Path,
    /// The drive: a dataset folder with stamped frames.
    pub source: &'a Path,
    /// The run folder (new or empty).
    pub out: &'a Path,
    /// The configuration.
    pub config: FollowConfig,
    /// Replay frames at their stamps; frames that arrive while the predictor is busy and the
    /// read-ahead is full are dropped and counted.
    pub realtime: bool,
    /// Predict only (`--no-adapt`).
    pub adapt: bool,
    /// Run the jobs in the predictor's thread at fixed frame counts, and write no times, so
    /// that a seed gives the same bytes.
    pub deterministic: bool,
    /// Also called with every line of `predictions.jsonl` (`--jsonl -`).
    pub on_line: Option<&'a mut dyn FnMut(&str)>,
    /// Set (by a Ctrl-C handler) to stop: the run ends after the frame in progress, writes its
    /// report and keeps the last published model in `checkpoint/`; a job in flight is
    /// abandoned.
    pub stop: Option<&'a AtomicBool>,
    /// Added to every frame's prediction (a slow predictor, for tests of `realtime`).
    pub extra_latency: Duration,
    /// Progress by frames.
    pub progress: &'a dyn Progress,
}

/// The run folder's files.
#[derive(Debug, Clone)]
pub struct FollowRun {
    /// The folder.
    pub root: PathBuf,
}

impl FollowRun {
    /// The run in `root`.
    pub fn new(root: &Path) -> Self {
        Self {
            root: root.to_path_buf(),
        }
    }
    /// `predictions.jsonl`: one line per predicted frame, written as it is predicted.
    pub fn predictions(&self) -> PathBuf {
        self.root.join("predictions.jsonl")
    }
    /// `report.json`.
    pub fn report(&self) -> PathBuf {
        self.root.join("report.json")
    }
    /// `config.json`: the resolved config.
    pub fn config(&self) -> PathBuf {
        self.root.join("config.json")
    }
    /// `checkpoint/`: the source model at the start, then every published model.
    pub fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint")
    }
    /// `jobs/NN-KIND/`: each background job's `adapt` report and config.
    pub fn jobs(&self) -> PathBuf {
        self.root.join("jobs")
    }
}

/// A frame as the reader delivers it.
struct Arrived {
    seq: usize,
    left: RgbImage,
    right: Option<RgbImage>,
}

/// State the predictor and the background worker share.
struct Shared {
    buffer: Mutex<RingBuffer>,
    wake: Condvar,
    ended: AtomicBool,
    busy: AtomicBool,
    frame: AtomicUsize,
}

fn pool(
    threads: usize,
    name: &'static str,
    policy: TrainPolicy,
) -> Result<ThreadPool, FollowError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(move |i| format!("adacrop-{name}-{i}"))
        .start_handler(move |_| {
            // Best effort: a thread that cannot lower its priority runs at normal priority.
            let _ = lower_priority(policy);
        })
        .build()
        .map_err(|e| FollowError::Pool(e.to_string()))
}

/// Lower the calling thread's scheduling to `policy`; `false` where the OS refused or has no
/// such policy.
#[cfg(unix)]
fn lower_priority(policy: TrainPolicy) -> bool {
    use thread_priority::unix::{
        NormalThreadSchedulePolicy, ThreadSchedulePolicy, set_thread_priority_and_policy,
        thread_native_id,
    };
    match policy {
        TrainPolicy::Normal => true,
        TrainPolicy::Idle => set_thread_priority_and_policy(
            thread_native_id(),
            thread_priority::ThreadPriority::Min,
            ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Idle),
        )
        .is_ok(),
    }
}

#[cfg(not(unix))]
fn lower_priority(policy: TrainPolicy) -> bool {
    policy == TrainPolicy::Normal
}

/// Read the drive's frames in order into `tx` (paced by their stamps with `realtime`).
fn read_frames(
    drive: &Drive,
    tx: SyncSender<Result<Arrived, FollowError>>,
    realtime: bool,
    dropped: &AtomicUsize,
    stop: &AtomicBool,
) {
    let start = Instant::now();
    for seq in 0..drive.len() {
        if stop.load(Ordering::Relaxed) {
            return;
        }
        let frame = &drive.dataset.frames[drive.order[seq]];
        let read = |rel: &str| read_rgb(&drive.dir.join(rel)).map_err(FollowError::from);
        let item = read(&frame.left).and_then(|left| {
            let right = match &frame.right {
                Some(r) => Some(read(r)?),
                None => None,
            };
            Ok(Arrived { seq, left, right })
        });
        let failed = item.is_err();
        if realtime && !failed {
            let due = Duration::from_secs_f64(drive.seconds(seq).max(0.0));
            if let Some(wait) = due.checked_sub(start.elapsed()) {
                std::thread::sleep(wait);
            }
            match tx.try_send(item) {
                Ok(()) => {}
                Err(TrySendError::Full(_)) => {
                    dropped.fetch_add(1, Ordering::Relaxed);
                }
                Err(TrySendError::Disconnected(_)) => return,
            }
        } else if tx.send(item).is_err() {
            return;
        }
        if failed {
            return;
        }
    }
}

/// Check the inputs, create the run folder (its config, and the source model as the first
/// checkpoint) and return it with the drive, the source model and its published copy.
fn start_run(
    opts: &FollowOptions<'_>,
) -> Result<(FollowRun, Arc<Drive>, TrainedModel, TrainedModel), FollowError> {
    opts.config.validate()?;
    let run = FollowRun::new(opts.out);
    if run.predictions().exists() || run.report().exists() {
        return Err(FollowError::OutputExists(run.root.clone()));
    }
    let drive = Arc::new(Drive::open(opts.source)?);
    let source = TrainedModel::load(opts.checkpoint, &default_autodiff_device())?;
    // Its jobs adapt the model, which a composed one cannot be.
    if source.decoder.is_composed() {
        return Err(TrainError::ComposedSource {
            path: opts.checkpoint.to_path_buf(),
        }
        .into());
    }
    source.check_camera(
        &drive.dataset.rig.camera.intrinsics(),
        &format!("drive {}", drive.dir.display()),
    )?;
    std::fs::create_dir_all(&run.root).map_err(|e| FollowError::io(&run.root, e))?;
    write_json(&run.config(), &opts.config)?;
    let mut first = source.clone();
    first.meta.provenance = serde_json::json!({
        "trained_by": "follow",
        "version": 0,
        "step": "source",
        "source_checkpoint": opts.checkpoint.display().to_string(),
        "source_provenance": source.meta.provenance,
    });
    first.save(&run.checkpoint())?;
    Ok((run, drive, source, first))
}

/// What the predictor counts over the drive.
#[derive(Default)]
struct Tally {
    /// Per predicted frame after the first: latency (ms) and whether a job ran meanwhile.
    latencies: Vec<(f64, bool)>,
    /// Per predicted frame: seconds into the drive, L1 per keypoint (labelled frames), model
    /// version.
    accuracy: Vec<(f64, Option<[f64; 3]>, usize)>,
    /// Buffered pairs without IMU roll.
    without_roll: usize,
    /// Buffered pairs without a right image.
    monocular: usize,
}

impl Tally {
    /// Latency percentiles of all frames, and of those with and without a job running.
    fn latency(&self) -> LatencyReport {
        let part = |filter: &dyn Fn(bool) -> bool| -> Option<LatencyPart> {
            let values: Vec<f64> = self
                .latencies
                .iter()
                .filter(|(_, t)| filter(*t))
                .map(|(v, _)| *v)
                .collect();
            percentiles(&values).map(|total_ms| LatencyPart {
                frames: values.len(),
                total_ms,
            })
        };
        LatencyReport {
            all: part(&|_| true),
            idle: part(&|t| !t),
            training: part(&|t| t),
        }
    }
}

/// Start the reader thread: the drive's frames into a channel of [`READ_AHEAD`]; dropped
/// frames (`realtime`) counted in `dropped`; it stops when `stop` is set.
#[allow(clippy::type_complexity)]
fn spawn_reader(
    drive: &Arc<Drive>,
    realtime: bool,
    dropped: &Arc<AtomicUsize>,
    stop: &Arc<AtomicBool>,
) -> Result<
    (
        Receiver<Result<Arrived, FollowError>>,
        std::thread::JoinHandle<()>,
    ),
    FollowError,
> {
    let (tx, rx) = sync_channel(READ_AHEAD);
    let (drive, dropped, stop) = (drive.clone(), dropped.clone(), stop.clone());
    let handle = std::thread::Builder::new()
        .name("adacrop-follow-reader".into())
        .spawn(move || read_frames(&drive, tx, realtime, &dropped, &stop))
        .map_err(|e| FollowError::io("reader thread", e))?;
    Ok((rx, handle))
}

/// Predict the drive with the current model, adapting in the background; writes the run
/// folder ([`FollowRun`]) and returns the report.
pub fn follow(opts: FollowOptions<'_>) -> Result<FollowReport, FollowError> {
    let t0 = Instant::now();
    let config = opts.config;
    let (run, drive, source, first) = start_run(&opts)?;
    let encoder_spec = source.meta.encoder_spec.clone();
    let slot = Arc::new(ModelSlot::new(Published::new(0, "source", first)));
    let predict_pool = pool(config.threads.predict, "predict", TrainPolicy::Normal)?;
    // Inline jobs hold the predictor up: they run at its priority.
    let train_policy = if opts.deterministic {
        TrainPolicy::Normal
    } else {
        config.threads.train_policy
    };
    let train_pool = Arc::new(pool(config.threads.train, "train", train_policy)?);
    let infer = default_device();
    let encoder = predict_pool
        .install(|| build_encoder(&encoder_spec, &infer))
        .map_err(TrainError::from)?;
    source.check_encoder(&encoder.id())?;

    let mut notes = Vec::new();
    let stereo = drive.stereo();
    if opts.adapt && !stereo {
        notes.push(
            "monocular drive (no right images or no stereo baseline): stage 1 and the stereo \
             constraints are skipped"
                .to_string(),
        );
    }
    let shared = Arc::new(Shared {
        buffer: Mutex::new(RingBuffer::new(config.buffer.pairs)),
        wake: Condvar::new(),
        ended: AtomicBool::new(false),
        busy: AtomicBool::new(false),
        frame: AtomicUsize::new(0),
    });
    let paths = || WorkerPaths {
        drive: &drive.dir,
        source_checkpoint: opts.checkpoint,
        jobs: run.jobs(),
        checkpoint: run.checkpoint(),
    };
    // The worker: inline (`deterministic`) or on a thread of its own.
    let mut inline = None;
    let mut background = None;
    if opts.adapt {
        if opts.deterministic {
            inline = Some(train_pool.install(|| {
                Worker::new(
                    config,
                    drive.dataset.clone(),
                    paths(),
                    slot.clone(),
                    &encoder_spec,
                    false,
                )
            })?);
        } else {
            let worker = Worker::new(
                config,
                drive.dataset.clone(),
                paths(),
                slot.clone(),
                &encoder_spec,
                true,
            )?;
            let (shared, pool, drive) = (shared.clone(), train_pool.clone(), drive.clone());
            background = Some(
                std::thread::Builder::new()
                    .name("adacrop-follow-worker".into())
                    .spawn(move || pool.install(|| background_worker(worker, &shared, &drive)))
                    .map_err(|e| FollowError::io("worker thread", e))?,
            );
        }
    }

    let never = AtomicBool::new(false);
    let stop = opts.stop.unwrap_or(&never);
    let dropped = Arc::new(AtomicUsize::new(0));
    let reader_stop = Arc::new(AtomicBool::new(false));
    let (rx, reader) = spawn_reader(&drive, opts.realtime, &dropped, &reader_stop)?;

    let file = std::fs::File::create(run.predictions())
        .map_err(|e| FollowError::io(run.predictions(), e))?;
    let mut out = std::io::BufWriter::new(file);
    let mut on_line = opts.on_line;
    let mut tally = Tally::default();
    let mut interrupted = false;
    let mut failure: Option<FollowError> = None;
    opts.progress.start(drive.len() as u64, "following");
    let rig = drive.dataset.rig;
    for item in rx.iter() {
        if stop.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        let arrived = match item {
            Ok(a) => a,
            Err(e) => {
                failure = Some(e);
                break;
            }
        };
        let seq = arrived.seq;
        shared.frame.store(seq, Ordering::Relaxed);
        let frame = &drive.dataset.frames[drive.order[seq]];
        let roll = frame.imu_roll_deg;
        let admit = opts.adapt && seq % config.buffer.every_frames == 0;
        let model = slot.current();
        let training = shared.busy.load(Ordering::Relaxed);
        let predicted = predict_pool.install(|| {
            predict_frame(
                &model.inference,
                &model.model.codec,
                encoder.as_ref(),
                &arrived.left,
                |k| navigation(k, roll.unwrap_or(0.0), &rig, Side::Left),
                admit,
                &infer,
            )
        });
        let p = match predicted {
            Ok(p) => p,
            Err(e) => {
                failure = Some(e.into());
                break;
            }
        };
        if !opts.extra_latency.is_zero() {
            std::thread::sleep(opts.extra_latency);
        }
        let latency = p.latency.total_ms + opts.extra_latency.as_secs_f64() * 1e3;
        if seq > 0 {
            tally.latencies.push((latency, training));
        }
        let l1 = frame.keypoints.map(|k| {
            let (a, b) = (p.keypoints.to_array(), k.left.to_array());
            [l1_px(a[0], b[0]), l1_px(a[1], b[1]), l1_px(a[2], b[2])]
        });
        tally.accuracy.push((drive.seconds(seq), l1, model.version));
        let line = PredictionLine {
            id: frame.id.clone(),
            stamp_ns: drive.stamp_ns(seq),
            keypoints: p.keypoints,
            confidence: p.confidence,
            heading_deg: p.navigation.0,
            lateral_offset_m: p.navigation.1,
            model_version: model.version,
            latency_ms: (!opts.deterministic).then_some(latency),
            adapting: training,
            l1_px: l1,
        };
        let text = serde_json::to_string(&line)
            .map_err(|e| FollowError::io(run.predictions(), std::io::Error::other(e)))?;
        writeln!(out, "{text}")
            .and_then(|()| out.flush())
            .map_err(|e| FollowError::io(run.predictions(), e))?;
        if let Some(f) = on_line.as_mut() {
            f(&text);
        }
        drop(model);
        if admit && let Some(features) = p.features {
            tally.without_roll += usize::from(roll.is_none());
            tally.monocular += usize::from(arrived.right.is_none());
            let pair = Arc::new(BufferedPair::new(
                seq,
                drive.order[seq],
                roll,
                Arc::from(features),
                arrived.left,
                arrived.right,
            ));
            let (admitted, snapshot) = {
                let mut b = shared.buffer.lock().unwrap_or_else(PoisonError::into_inner);
                b.push(pair);
                (b.admitted(), b.snapshot())
            };
            shared.wake.notify_one();
            if let Some(worker) = inline.as_mut()
                && let Some(kind) = worker.schedule.due(admitted)
            {
                worker.schedule.start(kind, admitted);
                let drive = &drive;
                let at = || (seq, drive.seconds(seq));
                let recent = || snapshot.clone();
                train_pool.install(|| worker.run_job(kind, admitted, &snapshot, &at, &recent));
            }
        }
        opts.progress.inc(1);
    }
    opts.progress.finish();
    reader_stop.store(true, Ordering::Relaxed);
    drop(rx);
    let _ = reader.join();
    shared.ended.store(true, Ordering::Relaxed);
    shared.wake.notify_all();

    let (log, pending) = match (inline, background) {
        (Some(w), _) => {
            let pending = w.schedule.remaining();
            (w.log, pending)
        }
        (None, Some(handle)) if !interrupted => match handle.join() {
            Ok(done) => done,
            Err(_) => return Err(FollowError::Thread("worker")),
        },
        (None, Some(_)) => {
            notes.push(
                "interrupted: the job in flight was abandoned; checkpoint/ holds the last \
                 published model"
                    .to_string(),
            );
            (WorkerLog::default(), 0)
        }
        (None, None) => (WorkerLog::default(), 0),
    };
    if let Some(e) = failure {
        return Err(e);
    }
    if opts.adapt && pending > 0 && !interrupted {
        notes.push(format!(
            "{pending} job(s) of the schedule did not run: the drive ended first"
        ));
    }
    if tally.without_roll > 0 {
        notes.push(format!(
            "{} buffered pair(s) had no IMU roll: roll 0 was assumed for their pitch and \
             heading recovery, as adapt does",
            tally.without_roll
        ));
    }
    let latency = if opts.deterministic {
        LatencyReport::default()
    } else {
        tally.latency()
    };
    let current = slot.current();
    let admitted = shared
        .buffer
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .admitted();
    let report = FollowReport {
        format: FOLLOW_REPORT_FORMAT.to_string(),
        checkpoint: opts.checkpoint.display().to_string(),
        source: drive.dir.display().to_string(),
        config,
        adapt: opts.adapt,
        realtime: opts.realtime,
        deterministic: opts.deterministic,
        interrupted,
        frames: drive.len(),
        predicted: tally.accuracy.len(),
        dropped: dropped.load(Ordering::Relaxed),
        latency,
        buffer: BufferReport {
            capacity: config.buffer.pairs,
            admitted,
            without_roll: tally.without_roll,
            monocular: tally.monocular,
        },
        jobs: log.jobs,
        swaps: log.swaps,
        windows: windows(&tally.accuracy),
        final_version: current.version,
        final_step: current.step.clone(),
        peak_rss_mb: if opts.deterministic {
            None
        } else {
            peak_rss_mb()
        },
        seconds: if opts.deterministic {
            0.0
        } else {
            t0.elapsed().as_secs_f64()
        },
        notes,
    };
    write_json(&run.report(), &report)?;
    Ok(report)
}

/// The worker thread: wait until a job is due, run it on the buffer of its time, repeat until
/// the drive ends (the job in flight then finishes). Returns its log and the jobs not run.
fn background_worker(mut worker: Worker, shared: &Shared, drive: &Drive) -> (WorkerLog, usize) {
    loop {
        let (kind, due_at, snapshot) = {
            let mut b = shared.buffer.lock().unwrap_or_else(PoisonError::into_inner);
            loop {
                if shared.ended.load(Ordering::Relaxed) {
                    let pending = worker.schedule.remaining();
                    return (worker.log, pending);
                }
                if let Some(kind) = worker.schedule.due(b.admitted()) {
                    break (kind, b.admitted(), b.snapshot());
                }
                b = shared.wake.wait(b).unwrap_or_else(PoisonError::into_inner);
            }
        };
        worker.schedule.start(kind, due_at);
        shared.busy.store(true, Ordering::Relaxed);
        let at = || {
            let seq = shared.frame.load(Ordering::Relaxed);
            (seq, drive.seconds(seq))
        };
        let recent = || {
            shared
                .buffer
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .snapshot()
        };
        worker.run_job(kind, due_at, &snapshot, &at, &recent);
        shared.busy.store(false, Ordering::Relaxed);
    }
}
