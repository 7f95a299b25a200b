//! `follow` end to end on a tiny drive: deterministic bytes, the swap rule (a NaN, an unchanged
//! or a broken candidate is never published), drops under a slow real-time predictor, a stop
//! mid-drive, monocular drives without IMU, bad input.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use adacrop_data::{Dataset, NoProgress};
use adacrop_follow::worker::judge_swap;
use adacrop_follow::{FollowConfig, FollowError, FollowOptions, FollowRun, PredictionLine, follow};
use adacrop_geometry::Rig;
use adacrop_model::backend::{default_autodiff_device, default_device};
use adacrop_synth::{
    Domain, GenerateSpec, PoseRanges, RenderOptions, SequenceSpec, SequenceTiming, SplitPlan,
    Synthesizer, generate, generate_sequence,
};
use adacrop_train::adapt::{AdaptConfig, prepare_target, target_labeler};
use adacrop_train::config::{EncoderSection, ImageSelection, SourceTrainConfig};
use adacrop_train::model::TrainedModel;
use adacrop_train::source::{SourceOptions, train_source};
use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::Tensor;

type R = Result<(), Box<dyn std::error::Error>>;

/// A tiny source checkpoint (2 epochs on 8 early-corn frames, 56x84 encoder input) and a 2-s
/// late-brown-corn drive at 12 frames/s (24 stamped, labelled stereo frames with IMU roll).
struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

fn synthesizer(domain: &str) -> Result<Synthesizer, Box<dyn std::error::Error>> {
    Ok(Synthesizer::new(
        Domain::resolve(domain)?,
        &Rig::default_rig(),
        RenderOptions { supersample: 1 },
    )?)
}

impl Fixture {
    fn build() -> Result<Self, Box<dyn std::error::Error>> {
        let dir = tempfile::tempdir()?;
        let root = dir.path().to_path_buf();
        generate(
            &synthesizer("early-corn")?,
            &GenerateSpec {
                frames: 8,
                seed: 3,
                splits: SplitPlan::parse("val=2")?,
                poses: PoseRanges::default(),
            },
            &root.join("src"),
            &NoProgress,
        )?;
        generate_sequence(
            &synthesizer("late-brown-corn")?,
            &SequenceSpec {
                seed: 5,
                timing: SequenceTiming {
                    seconds: 2.0,
                    fps: 12.0,
                    imu_hz: 100.0,
                },
                splits: SplitPlan::parse("adapt=24")?,
                poses: PoseRanges::default(),
            },
            &root.join("drive"),
            &NoProgress,
        )?;
        let config = SourceTrainConfig {
            encoder: EncoderSection {
                name: "builtin".into(),
                weights: None,
                input_size: Some([56, 84]),
            },
            epochs: 2,
            batch_size: 4,
            images: ImageSelection::LeftAndRight,
            ..SourceTrainConfig::default()
        };
        train_source(
            &config,
            &SourceOptions {
                data_dir: &root.join("src"),
                out: &root.join("source"),
                resume: false,
                progress: &NoProgress,
                stop_after_epochs: None,
            },
            &mut |_, _| {},
        )?;
        Ok(Self { _dir: dir, root })
    }

    fn get() -> &'static Fixture {
        static F: OnceLock<Fixture> = OnceLock::new();
        F.get_or_init(|| Fixture::build().unwrap_or_else(|e| panic!("fixture: {e}")))
    }

    fn source(&self) -> PathBuf {
        self.root.join("source")
    }

    fn drive(&self) -> PathBuf {
        self.root.join("drive")
    }
}

/// Jobs small enough for the tiny drive: stage 1 after 6 pairs, stage 2 every 4, two of them.
fn tiny_config() -> FollowConfig {
    let mut c = FollowConfig::default();
    c.buffer.pairs = 8;
    c.buffer.every_frames = 1;
    c.schedule.stage1_at_pairs = 6;
    c.schedule.stage2_every_pairs = 4;
    c.schedule.stage2_jobs = 2;
    c.adapt.stage1.steps = 2;
    c.adapt.stage1.batch_pairs = 4;
    c.adapt.stage2.batch_size = 4;
    c
}

fn options<'a>(f: &'a Fixture, source: &'a Path, out: &'a Path) -> FollowOptions<'a> {
    FollowOptions {
        checkpoint: Box::leak(f.source().into_boxed_path()),
        source,
        out,
        config: tiny_config(),
        realtime: false,
        adapt: true,
        deterministic: true,
        on_line: None,
        stop: None,
        extra_latency: Duration::ZERO,
        progress: &NoProgress,
    }
}

fn lines(run: &FollowRun) -> Result<Vec<PredictionLine>, Box<dyn std::error::Error>> {
    let text = std::fs::read_to_string(run.predictions())?;
    Ok(text
        .lines()
        .map(serde_json::from_str)
        .collect::<Result<_, _>>()?)
}

/// A copy of the drive in `to` (images and dataset.json), with `edit` applied to its dataset.
fn copy_drive(f: &Fixture, to: &Path, edit: impl FnOnce(&mut Dataset)) -> R {
    for side in ["left", "right"] {
        std::fs::create_dir_all(to.join(side))?;
        for e in std::fs::read_dir(f.drive().join(side))? {
            let p = e?.path();
            if let Some(name) = p.file_name() {
                std::fs::copy(&p, to.join(side).join(name))?;
            }
        }
    }
    let mut dataset = Dataset::load(&f.drive())?;
    edit(&mut dataset);
    std::fs::write(
        to.join("dataset.json"),
        serde_json::to_string_pretty(&dataset)?,
    )?;
    Ok(())
}

/// A folder's files: name and bytes.
type Files = Vec<(PathBuf, Vec<u8>)>;

fn files(dir: &Path) -> Result<Files, Box<dyn std::error::Error>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir)? {
        let p = e?.path();
        out.push((p.strip_prefix(dir)?.to_path_buf(), std::fs::read(&p)?));
    }
    out.sort();
    Ok(out)
}

#[test]
fn a_deterministic_run_gives_the_same_bytes_twice() -> R {
    let f = Fixture::get();
    let drive = f.drive();
    let (a, b) = (f.root.join("det-a"), f.root.join("det-b"));
    let source_before = files(&f.source().join("checkpoint"))?;
    let ra = follow(options(f, &drive, &a))?;
    let rb = follow(options(f, &drive, &b))?;
    let (run_a, run_b) = (FollowRun::new(&a), FollowRun::new(&b));
    assert_eq!(
        std::fs::read(run_a.predictions())?,
        std::fs::read(run_b.predictions())?
    );
    assert_eq!(files(&run_a.checkpoint())?, files(&run_b.checkpoint())?);
    assert_eq!(
        std::fs::read(run_a.report())?,
        std::fs::read(run_b.report())?
    );
    assert_eq!(ra, rb);
    // The source checkpoint is only read.
    assert_eq!(files(&f.source().join("checkpoint"))?, source_before);
    // Every frame predicted once, in stamp order, by non-decreasing model versions that are
    // the published ones.
    let l = lines(&run_a)?;
    assert_eq!(l.len(), 24);
    assert_eq!(ra.predicted, 24);
    assert!(l.windows(2).all(|w| w[0].stamp_ns < w[1].stamp_ns));
    assert!(
        l.windows(2)
            .all(|w| w[0].model_version <= w[1].model_version)
    );
    assert!(
        l.iter()
            .all(|x| x.latency_ms.is_none() && x.l1_px.is_some())
    );
    assert!(
        l.iter()
            .all(|x| x.model_version == 0 || ra.swaps.iter().any(|s| s.version == x.model_version))
    );
    // Stage 1 at 6 pairs, stage 2 at 10 and 14: three jobs, each with its adapt report.
    let kinds: Vec<&str> = ra.jobs.iter().map(|j| j.kind.as_str()).collect();
    assert_eq!(
        kinds,
        ["stage 1", "stage 2 iteration 1", "stage 2 iteration 2"]
    );
    assert_eq!(ra.jobs[0].due_at_pairs, 6);
    assert!(ra.jobs[0].gate.is_some() && ra.jobs[0].stage1.is_some());
    for j in &ra.jobs {
        assert!(j.error.is_none(), "{j:?}");
        assert!(a.join(&j.folder).join("report.json").is_file());
        assert!(!a.join(&j.folder).join("state").exists());
    }
    // Swaps only on a kept verdict; the checkpoint is the last published model.
    for s in &ra.swaps {
        assert!(s.why.starts_with("better by the evidence"), "{}", s.why);
    }
    assert_eq!(ra.final_version, ra.swaps.len());
    let saved = TrainedModel::load(&run_a.checkpoint(), &default_device())?;
    assert_eq!(saved.meta.provenance["version"], ra.final_version);
    Ok(())
}

#[test]
fn a_published_model_predicts_every_frame_after_its_swap() -> R {
    let f = Fixture::get();
    let drive = f.drive();
    let out = f.root.join("lax");
    let mut o = options(f, &drive, &out);
    // Every step kept inside a job, and a swap rule that takes any fall of any score: the
    // publishing path runs whatever the tiny model's evidence says.
    o.config.adapt.stage2.keep = adacrop_train::adapt::KeepRule::Last;
    o.config.swap.max_worse = 1e9;
    o.config.swap.min_better = 0.0;
    o.config.swap.slack_px = 0.0;
    let r = follow(o)?;
    let first = r.swaps.first().ok_or("no swap")?;
    let l = lines(&FollowRun::new(&out))?;
    for (seq, line) in l.iter().enumerate() {
        let expected = r.swaps.iter().filter(|s| s.frame < seq).count();
        assert_eq!(line.model_version, expected, "frame {seq}");
    }
    assert!(l[first.frame].model_version < first.version);
    assert_eq!(r.final_version, r.swaps.len());
    let job = &r.jobs[first.job - 1];
    assert!(job.swapped && job.swap_verdict.is_some());
    let saved = TrainedModel::load(&FollowRun::new(&out).checkpoint(), &default_device())?;
    assert_eq!(saved.meta.provenance["trained_by"], "follow");
    assert_eq!(saved.meta.provenance["version"], r.final_version);
    Ok(())
}

/// Multiplies every float parameter by a constant.
struct Scale(f32);

impl ModuleMapper for Scale {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let k = self.0;
        param.map(|t| t.mul_scalar(k))
    }
}

#[test]
fn the_swap_rule_never_publishes_a_nan_an_unchanged_or_a_broken_candidate() -> R {
    let f = Fixture::get();
    let device = default_autodiff_device();
    let current = TrainedModel::load(&f.source(), &device)?;
    let target = prepare_target(&current, &f.drive(), false, &NoProgress)?;
    let config = AdaptConfig::default();
    let labeler = target_labeler(&target, &f.drive(), &config)?;
    let rule = FollowConfig::default().swap;
    let with = |k: f32| {
        let mut m = current.clone();
        m.decoder = m.decoder.clone().map(&mut Scale(k));
        m
    };
    let judge = |candidate: &TrainedModel| {
        judge_swap(
            &rule,
            &labeler,
            &current,
            candidate,
            &target,
            &default_device(),
        )
        .map_err(Box::new)
    };
    let nan = judge(&with(f32::NAN))?;
    assert!(!nan.verdict.kept, "{}", nan.verdict.why);
    assert!(nan.after.is_none(), "{:?}", nan.after);
    let same = judge(&current)?;
    assert!(!same.verdict.kept);
    assert_eq!(Some(same.before), same.after);
    let negated = judge(&with(-1.0))?;
    assert!(!negated.verdict.kept, "{}", negated.verdict.why);
    Ok(())
}

#[test]
fn a_slow_predictor_in_real_time_drops_frames_and_counts_them() -> R {
    let f = Fixture::get();
    let drive = f.drive();
    let out = f.root.join("slow");
    let mut o = options(f, &drive, &out);
    o.realtime = true;
    o.deterministic = false;
    o.adapt = false;
    // 12 frames/s is 83 ms a frame; a 250-ms predictor keeps up with one frame in three.
    o.extra_latency = Duration::from_millis(250);
    let r = follow(o)?;
    assert!(r.dropped > 0, "{r:?}");
    assert_eq!(r.predicted + r.dropped, r.frames);
    assert!(r.predicted < 16, "predicted {}", r.predicted);
    assert_eq!(lines(&FollowRun::new(&out))?.len(), r.predicted);
    let all = r.latency.all.ok_or("no latency")?;
    assert!(all.total_ms.p50 >= 250.0);
    assert!(r.jobs.is_empty() && r.swaps.is_empty());
    Ok(())
}

#[test]
fn a_stop_mid_drive_leaves_a_valid_checkpoint_and_readable_predictions() -> R {
    let f = Fixture::get();
    let drive = f.drive();
    let out = f.root.join("stopped");
    let stop = AtomicBool::new(false);
    let mut seen = 0usize;
    let mut on_line = |_: &str| {
        seen += 1;
        if seen == 5 {
            stop.store(true, Ordering::SeqCst);
        }
    };
    let mut o = options(f, &drive, &out);
    o.deterministic = false;
    o.on_line = Some(&mut on_line);
    o.stop = Some(&stop);
    let r = follow(o)?;
    assert!(r.interrupted);
    assert_eq!(r.predicted, 5);
    let run = FollowRun::new(&out);
    assert_eq!(lines(&run)?.len(), 5);
    TrainedModel::load(&run.checkpoint(), &default_device())?;
    assert!(run.report().is_file());
    Ok(())
}

#[test]
fn a_monocular_drive_without_imu_skips_stage1_and_says_so() -> R {
    let f = Fixture::get();
    let mono = f.root.join("mono");
    copy_drive(f, &mono, |d| {
        for frame in &mut d.frames {
            frame.right = None;
            frame.imu_roll_deg = None;
            if let Some(k) = frame.keypoints.as_mut() {
                k.right = None;
            }
        }
    })?;
    let out = f.root.join("mono-run");
    let r = follow(options(f, &mono, &out))?;
    let notes = r.notes.join("\n");
    assert!(notes.contains("monocular drive"), "{notes}");
    assert!(notes.contains("no IMU roll"), "{notes}");
    assert_eq!(r.buffer.monocular, r.buffer.admitted);
    assert_eq!(
        r.jobs[0].stage1.as_deref(),
        Some("skipped: monocular target")
    );
    Ok(())
}

#[test]
fn bad_input_is_one_line_naming_what_is_wrong() -> R {
    let f = Fixture::get();
    let unstamped = f.root.join("unstamped");
    copy_drive(f, &unstamped, |d| d.frames[3].stamp_ns = None)?;
    let out = f.root.join("bad");
    let err = follow(options(f, &unstamped, &out))
        .err()
        .ok_or("accepted")?;
    let msg = err.to_string();
    assert!(
        msg.contains("has no stamp_ns") && !msg.contains('\n'),
        "{msg}"
    );
    // An output folder that already holds a run is refused before any work.
    let done = f.root.join("det-once");
    let drive = f.drive();
    follow({
        let mut o = options(f, &drive, &done);
        o.adapt = false;
        o
    })?;
    let again = follow(options(f, &drive, &done)).err().ok_or("accepted")?;
    assert!(matches!(again, FollowError::OutputExists(_)), "{again}");
    Ok(())
}
