//! Tests of the adaptation loop on tiny synthetic targets: stage 1 reduces the VP disparity,
//! trainable parameters are exactly the configured ones, the source checkpoint is never
//! modified, a killed run resumes to the same weights, safety stops.

use std::path::{Path, PathBuf};

use adacrop_data::NoProgress;
use adacrop_geometry::Rig;
use adacrop_model::backend::default_autodiff_device;
use adacrop_model::decoder::{KeypointDecoder, KeypointDecoderConfig, TrainableParts};
use adacrop_synth::{
    Domain, GenerateSpec, PoseRanges, RenderOptions, SplitPlan, Synthesizer, generate,
};
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Distribution, Tensor};

use super::config::{AdaptConfig, BorderReference, Method};
use super::evidence::EvidenceRule;
use super::report::{AdaptReport, Stage1Skip, Stage1Status};
use super::{AdaptOptions, AdaptRun, Part, adapt, drop_failed, stage1};
use crate::config::{EncoderSection, ImageSelection, SourceTrainConfig};
use crate::loss::weighted_heatmap_mse;
use crate::runlog::read_json;
use crate::source::{SourceOptions, train_source};
use crate::trainer::{Trainer, seeded};

type R = Result<(), Box<dyn std::error::Error>>;

/// The fixture tests run one at a time: two training runs sharing rayon's pool at once can split
/// its parallel reductions differently, and these tests compare exact weights and counts.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn synth(dir: &Path, domain: &str, frames: usize, seed: u64, splits: &str) -> R {
    let synth = Synthesizer::new(
        Domain::resolve(domain)?,
        &Rig::default_rig(),
        RenderOptions { supersample: 1 },
    )?;
    let spec = GenerateSpec {
        frames,
        seed,
        splits: SplitPlan::parse(splits)?,
        poses: PoseRanges::default(),
    };
    generate(&synth, &spec, dir, &NoProgress)?;
    Ok(())
}

/// A tiny source checkpoint (2 epochs on 8 early-corn frames, 56x84 encoder input) and a tiny
/// late-brown-corn target (6 adapt + 3 val frames), in `root`.
struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

impl Fixture {
    fn new() -> Result<Self, Box<dyn std::error::Error>> {
        let dir = tempfile::tempdir()?;
        let root = dir.path().to_path_buf();
        synth(&root.join("src"), "early-corn", 8, 3, "val=2")?;
        synth(&root.join("tgt"), "late-brown-corn", 9, 4, "adapt=6,val=3")?;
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

    fn source(&self) -> PathBuf {
        self.root.join("source")
    }

    fn target(&self) -> PathBuf {
        self.root.join("tgt")
    }

    fn run(
        &self,
        config: &AdaptConfig,
        out: &str,
        resume: bool,
        stop: Option<usize>,
    ) -> Result<AdaptReport, crate::TrainError> {
        self.run_from(&self.source(), config, out, resume, stop)
    }

    /// [`Self::run`] from another checkpoint than the fixture's source model.
    fn run_from(
        &self,
        ckpt: &Path,
        config: &AdaptConfig,
        out: &str,
        resume: bool,
        stop: Option<usize>,
    ) -> Result<AdaptReport, crate::TrainError> {
        let target = self.target();
        let out = self.root.join(out);
        adapt(
            config,
            &AdaptOptions {
                checkpoint: ckpt,
                target: &target,
                out: &out,
                eval: Some(&target),
                resume,
                diagnose_labels: false,
                progress: &NoProgress,
                stop_after_steps: stop,
            },
            &mut |_, _| {},
        )
    }
}

/// Small, forced-on configuration: the gate always opens (threshold 0), few steps.
fn tiny_config(method: Method) -> AdaptConfig {
    let mut c = AdaptConfig {
        method,
        ..AdaptConfig::default()
    };
    c.gate.vp_disparity_px = 0.0;
    c.gate.min_fraction = 0.0;
    c.stage1.steps = 8;
    c.stage1.batch_pairs = 4;
    c.stage1.optimizer.lr = 1e-3;
    c.stage2.iterations = 2;
    c.stage2.epochs_per_iteration = 1;
    c.stage2.batch_size = 4;
    // The tests of the stages themselves keep every step's weights in the chain; the evidence
    // keep rule has its own test.
    c.stage2.keep = super::KeepRule::MostAccepted;
    c
}

fn dir_bytes(dir: &Path) -> Result<Vec<(String, Vec<u8>)>, std::io::Error> {
    let mut out = Vec::new();
    let mut entries: Vec<_> = std::fs::read_dir(dir)?.collect::<Result<_, _>>()?;
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        if e.file_type()?.is_file() {
            out.push((
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path())?,
            ));
        }
    }
    Ok(out)
}

/// One fixture for the end-to-end tests (training the source takes a few seconds).
#[test]
fn adapt_end_to_end_on_a_tiny_target() -> R {
    let _serial = one_at_a_time();
    let fx = Fixture::new()?;
    let source_ckpt = fx.source().join("checkpoint");
    let before = dir_bytes(&source_ckpt)?;
    assert!(!before.is_empty());

    // Stage 1 reduces the VP disparity (decoded VPs over all pairs).
    let mut c = tiny_config(Method::Geometric);
    c.stage2.iterations = 0;
    // Every step on all six pairs: the decrease measured is of the objective stage 1 descends,
    // not of the noise between 4-pair batches (with those, the decoded disparity of this
    // barely trained model rose or fell with float rounding: 24 -> 35 px after a change of
    // the convolution kernels' summation order; full-batch 24 -> 2.7 px).
    c.stage1.batch_pairs = 6;
    let r = fx.run(&c, "s1", false, None)?;
    let gate = r.gate.clone().ok_or("gate measured")?;
    let s1 = r.stage1.clone().ok_or("stage 1 report")?;
    assert_eq!(s1.status, Stage1Status::Ran);
    assert_eq!(s1.steps.len(), 8);
    let after = s1.after.clone().ok_or("after")?;
    assert!(
        after.mean_disparity_px < gate.mean_disparity_px,
        "VP disparity {} -> {}",
        gate.mean_disparity_px,
        after.mean_disparity_px
    );
    let first = s1.steps[0].disparity_px;
    let last = s1.steps[s1.steps.len() - 1].disparity_px;
    assert!(last < first, "batch disparity {first} -> {last}");
    // Evaluated before, after AdaBN and after stage 1, table written.
    let steps: Vec<&str> = r.eval.iter().map(|e| e.after.as_str()).collect();
    assert_eq!(steps, ["before", "AdaBN", "stage 1"]);
    assert!(AdaptRun::new(fx.root.join("s1")).table().is_file());
    // The prior fit of every step, over every pair.
    let fits: Vec<&str> = r.prior_fit.iter().map(|f| f.step.as_str()).collect();
    assert_eq!(fits, ["before", "AdaBN", "stage 1"]);
    assert!(r.prior_fit.iter().all(|f| f.pairs == r.pairs));

    // `border_reference = best_fit` (the default) ran stage 1 with both references and chose
    // the lower median misfit (`adapted` on a tie); running the chosen reference alone gives
    // the same weights, byte for byte.
    assert_eq!(c.stage1.border_reference, BorderReference::BestFit);
    let names: Vec<&str> = s1
        .border_candidates
        .iter()
        .map(|b| b.border_reference.as_str())
        .collect();
    assert_eq!(names, ["adapted", "source"]);
    let median = |b: &super::report::BorderCandidate| {
        b.fit
            .as_ref()
            .and_then(|f| f.median_px)
            .unwrap_or(f64::INFINITY)
    };
    let (ma, ms) = (
        median(&s1.border_candidates[0]),
        median(&s1.border_candidates[1]),
    );
    let chosen = if ms < ma {
        BorderReference::Source
    } else {
        BorderReference::Adapted
    };
    let flags: Vec<bool> = s1.border_candidates.iter().map(|b| b.chosen).collect();
    assert_eq!(
        flags,
        [
            chosen == BorderReference::Adapted,
            chosen == BorderReference::Source
        ]
    );
    c.stage1.border_reference = chosen;
    let alone = fx.run(&c, "s1-alone", false, None)?;
    assert!(alone.stage1.ok_or("stage 1")?.border_candidates.is_empty());
    let w = |run: &str| std::fs::read(fx.root.join(run).join("checkpoint/decoder.safetensors"));
    assert_eq!(w("s1")?, w("s1-alone")?);

    // The gate closed (threshold above every disparity): stage 1 is skipped and says why.
    let mut c = tiny_config(Method::Geometric);
    c.gate.vp_disparity_px = 1e6;
    c.stage2.iterations = 0;
    let r = fx.run(&c, "gated", false, None)?;
    let s1 = r.stage1.ok_or("stage 1 report")?;
    let status = s1.status.to_string();
    assert!(
        matches!(
            s1.status,
            Stage1Status::Skipped(Stage1Skip::Gate { fraction, .. }) if fraction == 0.0
        ) && status.contains("skipped")
            && status.contains("0.0 %"),
        "{status}"
    );
    assert!(s1.steps.is_empty());
    assert_eq!(
        r.gate.as_ref().and_then(|g| g.outside_horizon_fraction),
        None
    );

    // The same closed disparity gate with the horizon test on: with a zero pitch bound the band
    // is one row wide, every predicted VP row lies outside it, and stage 1 runs; a limit of 1
    // can never be exceeded, so stage 1 stays skipped.
    let mut c = tiny_config(Method::Geometric);
    c.gate.vp_disparity_px = 1e6;
    c.gate.horizon_fraction = Some(0.5);
    c.stage1.max_pitch_deg = 0.0;
    c.stage2.iterations = 0;
    let r = fx.run(&c, "horizon", false, None)?;
    let g = r.gate.clone().ok_or("gate measured")?;
    assert!(g.adapt && g.fraction == 0.0, "{g:?}");
    assert!(g.outside_horizon_fraction.is_some_and(|f| f > 0.5), "{g:?}");
    assert_eq!(r.stage1.ok_or("stage 1 report")?.status, Stage1Status::Ran);
    assert!(
        r.notes.iter().any(|n| n.contains("horizon band")),
        "{:?}",
        r.notes
    );
    c.gate.horizon_fraction = Some(1.0);
    let r = fx.run(&c, "horizon-off", false, None)?;
    assert!(matches!(
        r.stage1.ok_or("stage 1 report")?.status,
        Stage1Status::Skipped(Stage1Skip::Gate { .. })
    ));

    // Resume after a simulated kill (after stage 1 and after iteration 1) gives the same weights
    // as an uninterrupted run. Oracle labels keep every iteration supplied with labels.
    let c = tiny_config(Method::Oracle);
    let full = fx.run(&c, "full", false, None)?;
    assert_eq!(full.iterations.len(), 2);
    let killed = fx.run(&c, "killed", false, Some(2))?;
    assert_eq!(killed.iterations.len(), 1);
    let state: super::ProgressState = read_json(&AdaptRun::new(fx.root.join("killed")).progress())?;
    assert_eq!(state.iterations_done, 1);
    // A fresh start on the same folder is refused.
    assert!(fx.run(&c, "killed", false, None).is_err());
    // So is a resume on another target (recorded by content in inputs.json).
    let other_target = fx.root.join("tgt-other");
    synth(&other_target, "late-brown-corn", 9, 5, "adapt=6,val=3")?;
    let err = adapt(
        &c,
        &AdaptOptions {
            checkpoint: &fx.source(),
            target: &other_target,
            out: &fx.root.join("killed"),
            eval: Some(&fx.target()),
            resume: true,
            diagnose_labels: false,
            progress: &NoProgress,
            stop_after_steps: None,
        },
        &mut |_, _| {},
    )
    .err()
    .ok_or("a resume on another target was accepted")?;
    assert!(err.to_string().contains("another target"), "{err}");
    let resumed = fx.run(&c, "killed", true, None)?;
    assert_eq!(resumed.iterations.len(), 2);
    let a = std::fs::read(fx.root.join("full/checkpoint/decoder.safetensors"))?;
    let b = std::fs::read(fx.root.join("killed/checkpoint/decoder.safetensors"))?;
    assert_eq!(a, b, "resumed weights differ from the uninterrupted run");
    // Resume with another config is refused.
    let mut other = c;
    other.seed = 99;
    assert!(fx.run(&other, "killed", true, None).is_err());

    // A geometric run on a random-quality tiny source either labels or stops cleanly; either
    // way every iteration that ran has labels and the checkpoint exists.
    let r = fx.run(&tiny_config(Method::Geometric), "geo", false, None)?;
    for it in &r.iterations {
        assert!(it.counts.images > 0);
        assert_eq!(
            it.counts.both + it.counts.left_only + it.counts.right_only + it.counts.rejected,
            it.counts.pairs
        );
    }
    if r.iterations.len() < 2 {
        assert!(
            r.stopped
                .as_deref()
                .is_some_and(|s| s.contains("no pseudo-label"))
        );
    }
    assert!(fx.root.join("geo/checkpoint/decoder.safetensors").is_file());

    // The entropy baseline with an impossible threshold stops at iteration 1 with a message.
    let mut c = tiny_config(Method::Entropy);
    c.entropy.min_confidence = 1e9;
    let r = fx.run(&c, "ent", false, None)?;
    assert!(r.iterations.is_empty());
    assert!(
        r.stopped
            .as_deref()
            .is_some_and(|s| s.contains("iteration 1"))
    );

    // Label-free model selection (`stage2.keep`). With a zero confidence threshold the entropy
    // baseline accepts every image with any weights, so every step scores the same and
    // `most_accepted` keeps the earliest scored one (stage 1); `last` keeps the last iteration.
    let mut c = tiny_config(Method::Entropy);
    c.entropy.min_confidence = 0.0;
    let r = fx.run(&c, "keep-best", false, None)?;
    assert_eq!(r.iterations.len(), 2);
    let kept = r.kept.clone().ok_or("kept step recorded")?;
    assert_eq!(kept.step, "stage 1");
    // Every image of every pair, with both intercepts.
    let all = 4 * r.pairs;
    assert_eq!(kept.labels_accepted, Some(all));
    let names: Vec<&str> = kept.scores.iter().map(|s| s.0.as_str()).collect();
    assert_eq!(names, ["stage 1", "iteration 1", "iteration 2"]);
    assert!(kept.scores.iter().all(|s| s.1 == all));
    let run = AdaptRun::new(fx.root.join("keep-best"));
    let weights = |dir: PathBuf| std::fs::read(dir.join("decoder.safetensors"));
    assert_eq!(weights(run.checkpoint())?, weights(run.state_best())?);
    assert_ne!(weights(run.checkpoint())?, weights(run.state_model())?);
    let table = std::fs::read_to_string(run.table())?;
    assert!(
        table.contains("keeps the weights after **stage 1**"),
        "{table}"
    );
    c.stage2.keep = super::KeepRule::Last;
    let r = fx.run(&c, "keep-last", false, None)?;
    assert_eq!(r.kept.map(|k| k.step), Some("iteration 2".to_string()));
    let run = AdaptRun::new(fx.root.join("keep-last"));
    assert_eq!(weights(run.checkpoint())?, weights(run.state_model())?);

    // The source checkpoint's bytes never changed.
    assert_eq!(dir_bytes(&source_ckpt)?, before);
    Ok(())
}

/// `stage2.keep = evidence`: every step is judged against the last kept one, the source model
/// first; a step the evidence does not call better is undone, so a run where nothing is better
/// keeps the source weights byte for byte.
#[test]
fn the_evidence_rule_keeps_the_source_unless_a_step_beats_it() -> R {
    let _serial = one_at_a_time();
    let fx = Fixture::new()?;
    let mut c = tiny_config(Method::Geometric);
    c.stage2.keep = super::KeepRule::Evidence;
    // Nothing can be 1e9 times better: every step is undone.
    c.stage2.evidence.min_better = 1e9;
    let r = fx.run(&c, "strict", false, None)?;
    let steps: Vec<&str> = r.decisions.iter().map(|d| d.step.as_str()).collect();
    assert_eq!(steps[..2], ["AdaBN", "stage 1"], "{steps:?}");
    assert!(r.decisions.iter().all(|d| !d.verdict.kept));
    assert!(r.decisions.iter().all(|d| d.predecessor == "before"));
    // Each undone step says why: nothing better, or a keypoint worse.
    assert!(r.decisions.iter().all(|d| {
        d.verdict.why.contains("no keypoint better") || d.verdict.why.contains("worse")
    }));
    assert_eq!(r.kept.as_ref().map(|k| k.step.as_str()), Some("before"));
    let weights = |dir: PathBuf| std::fs::read(dir.join("decoder.safetensors"));
    let run = AdaptRun::new(fx.root.join("strict"));
    assert_eq!(
        weights(run.checkpoint())?,
        weights(fx.source().join("checkpoint"))?
    );
    // The evidence of every step is in the report, the source's first.
    assert_eq!(r.evidence.first().map(|e| e.step.as_str()), Some("before"));
    for d in &r.decisions {
        assert_eq!(d.score_before, d.before.score());
        assert_eq!(d.score_after, d.after.score());
        assert!(r.evidence.iter().any(|e| e.step == d.step));
    }
    // A rejected stage-2 iteration ends stage 2.
    if let Some(d) = r.decisions.iter().find(|d| d.step.starts_with("iteration")) {
        assert_eq!(d.step, "iteration 1");
        assert!(r.stopped.as_deref().is_some_and(|s| s.contains("undone")));
    }

    // With the shipped thresholds, the chain is consistent: each judged step's predecessor is
    // the last kept step before it, and the kept step is the chain's last.
    c.stage2.evidence = super::EvidenceRule::default();
    let r = fx.run(&c, "shipped", false, None)?;
    let mut kept = "before".to_string();
    for d in &r.decisions {
        assert_eq!(d.predecessor, kept, "{:?}", r.decisions);
        if d.verdict.kept {
            kept = d.step.clone();
        }
    }
    assert_eq!(r.kept.map(|k| k.step), Some(kept));
    Ok(())
}

fn values(decoder: &KeypointDecoder) -> Vec<(String, Vec<f32>)> {
    struct V(Vec<String>, Vec<(String, Vec<f32>)>);
    impl ModuleVisitor for V {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.0.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.0.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let path = self.0.join(".");
            if !path.contains("running_") {
                let data = param
                    .val()
                    .into_data()
                    .try_to_vec::<f32>()
                    .unwrap_or_default();
                self.1.push((path, data));
            }
        }
    }
    let mut v = V(Vec::new(), Vec::new());
    decoder.visit(&mut v);
    v.1
}

/// One optimiser step of each stage, with the stage's configured parts, changes exactly the
/// parameters those parts name.
#[test]
fn adapt_stages_train_exactly_the_configured_parameters() -> R {
    let device = default_autodiff_device();
    let dconf = KeypointDecoderConfig::new()
        .with_in_channels(6)
        .with_block1_channels(8)
        .with_block2_channels(4);
    let codec = adacrop_model::codec::HeatmapCodec::new(
        adacrop_model::codec::HeatmapCodecConfig::new((48, 32), (8, 12)),
    )?;
    let defaults = AdaptConfig::default();
    let custom = TrainableParts {
        block1_convs: false,
        block1_norms: false,
        block2: false,
        head: true,
    };
    let cases = [
        (
            "stage 1 default",
            TrainableParts::from(defaults.stage1.parts),
            true,
        ),
        (
            "stage 2 default",
            TrainableParts::from(defaults.stage2.parts),
            false,
        ),
        ("head only, stage 1 loss", custom, true),
    ];
    for (name, parts, stage1_loss) in cases {
        let decoder = seeded(&device, 5, || dconf.init(&device)).with_trainable(parts);
        let before = values(&decoder);
        let mut trainer = Trainer::new(
            decoder,
            &defaults.stage1.optimizer,
            defaults.stage1.schedule,
            1,
        );
        let f = Tensor::<4>::random([4, 6, 2, 3], Distribution::Normal(0.0, 1.0), &device);
        if stage1_loss {
            let l = f.clone().narrow(0, 0, 2);
            let r = f.narrow(0, 2, 2);
            let src = [stage1::SoftReference {
                points: [[0.0; 2]; 3],
                entropy: [0.0; 3],
            }; 2];
            let w = stage1::Stage1Weights {
                tether: 0.5,
                sharpness: 1.0,
                border_tether: 0.5,
                intercept_tether: 0.5,
                horizon: 1.0,
                horizon_band: [90.0, 120.0],
            };
            trainer.step(|m| stage1::stage1_loss(m, &codec, l, r, &src, &src, w).total)?;
        } else {
            let t = Tensor::<4>::random([4, 3, 8, 12], Distribution::Normal(0.0, 1.0), &device);
            let w = Tensor::<2>::ones([4, 3], &device);
            trainer.step(|m| weighted_heatmap_mse(m.forward(f), t, w))?;
        }
        let after = values(&trainer.into_model());
        for ((path, b), (_, a)) in before.iter().zip(&after) {
            let changed = b.iter().zip(a).any(|(x, y)| x != y);
            assert_eq!(changed, parts.contains(path), "{name}: {path}");
        }
    }
    // The documented defaults: whole decoder in stage 1; head + block 2 + block-1 norms in 2.
    assert_eq!(
        TrainableParts::from(defaults.stage1.parts),
        TrainableParts::ALL
    );
    assert_eq!(
        TrainableParts::from(defaults.stage2.parts),
        TrainableParts {
            block1_convs: false,
            block1_norms: true,
            block2: true,
            head: true
        }
    );
    Ok(())
}

/// The evidence `report` recorded for `step`.
fn recorded_evidence(report: &AdaptReport, step: &str) -> Result<super::Evidence, String> {
    report
        .evidence
        .iter()
        .find(|e| e.step == step)
        .map(|e| e.evidence)
        .ok_or(format!("no evidence of {step}"))
}

/// The evaluation (mean L1 per keypoint) `report` recorded for `step`.
fn recorded_eval(report: &AdaptReport, step: &str) -> Result<[f64; 3], String> {
    report
        .eval
        .iter()
        .find(|e| e.after == step)
        .map(|e| e.mean_l1_px)
        .ok_or(format!("no evaluation of {step}"))
}

/// `stage2.evidence.vp_transfer`, `intercept_transfer` and `hold_unimproved`: the run is the
/// same as without them up to its end; then held keypoints and undone steps whose VP or
/// intercept was better by that keypoint's evidence give it to the kept model, and the
/// composition is judged like a step: the evaluation and own evidence of each keypoint are
/// those of the step it comes from (held, donor or kept), bit for bit. Without a donor or a
/// hold nothing changes.
#[test]
fn a_transfer_takes_only_the_keypoints_of_its_donors() -> R {
    let _serial = one_at_a_time();
    let fx = Fixture::new()?;
    let mut c = tiny_config(Method::Geometric);
    c.stage2.keep = super::KeepRule::Evidence;
    c.stage2.evidence.vp_transfer = false;
    c.stage2.evidence.intercept_transfer = false;
    c.stage2.evidence.hold_unimproved = false;
    let off = fx.run(&c, "off", false, None)?;
    c.stage2.evidence.vp_transfer = true;
    c.stage2.evidence.intercept_transfer = true;
    c.stage2.evidence.hold_unimproved = true;
    let on = fx.run(&c, "on", false, None)?;
    let rule = c.stage2.evidence;
    let name = "transfer";
    let steps: Vec<_> = on.decisions.iter().filter(|d| d.step != name).collect();
    assert_eq!(steps, off.decisions.iter().collect::<Vec<_>>());
    let kept_off = off
        .kept
        .as_ref()
        .map(|k| k.step.clone())
        .unwrap_or_default();
    let (evidence, eval) = (recorded_evidence, recorded_eval);
    let state: super::ProgressState = read_json(&AdaptRun::new(fx.root.join("on")).progress())?;
    let weights = |run: &str| {
        std::fs::read(
            AdaptRun::new(fx.root.join(run))
                .checkpoint()
                .join("decoder.safetensors"),
        )
    };
    // Where each keypoint comes from: a held step, else the kept model, replaced by a donor
    // that still beats it.
    let mut from = [kept_off.clone(), kept_off.clone(), kept_off.clone()];
    for (k, f) in from.iter_mut().enumerate() {
        if let Some(held) = state.held[k] {
            *f = held.to_string();
        }
        if let Some(donor) = state.donor(k) {
            let donor = donor.to_string();
            if rule.donor(k, &evidence(&on, f)?, &evidence(&on, &donor)?) {
                *f = donor;
            }
        }
    }
    let first = from.clone();
    match on.decisions.iter().find(|d| d.step == name) {
        None => {
            assert_eq!(first.map(|f| f != kept_off), [false; 3]);
            assert!(on.transfer.is_empty());
            if (0..3).all(|k| state.donor(k).is_none()) {
                for d in off.decisions.iter().filter(|d| !d.verdict.kept) {
                    for k in 0..3 {
                        assert!(!rule.donor(k, &d.before, &d.after), "{k} {d:?}");
                    }
                }
            } else {
                assert!(on.notes.iter().any(|n| n.contains("not transferred")));
                assert!(state.held.iter().all(Option::is_none));
            }
            assert_eq!(on.kept.map(|k| k.step), Some(kept_off));
            assert_eq!(weights("on")?, weights("off")?);
        }
        Some(d) => {
            assert_eq!(d.predecessor, kept_off);
            // The first composition is the one above; each failed one is followed by one
            // without its failed parts while any part is left; the last one is the step's.
            let tries = &on.transfer;
            assert_eq!(tries.first().map(|t| &t.from), Some(&first));
            for pair in tries.windows(2) {
                let (was, next) = (&pair[0], &pair[1]);
                assert!(!was.verdict.kept, "{was:?}");
                for k in 0..3 {
                    if was.passed[k] || was.from[k] == kept_off {
                        continue;
                    }
                    assert_ne!(next.from[k], was.from[k], "{k}: {was:?} then {next:?}");
                }
            }
            let last = tries.last().ok_or("no transfer try recorded")?;
            assert_eq!(last.verdict, d.verdict);
            assert_eq!(last.evidence, evidence(&on, name)?);
            let from = last.from.clone();
            let transferred = from.clone().map(|f| f != kept_off);
            assert_ne!(transferred, [false; 3]);
            let t = eval(&on, name)?;
            let te = evidence(&on, name)?;
            for (k, from) in from.iter().enumerate() {
                assert_eq!(t[k].to_bits(), eval(&on, from)?[k].to_bits(), "{k} {from}");
                let fe = evidence(&on, from)?;
                assert_eq!(
                    EvidenceRule::donor_signal(k, &te),
                    EvidenceRule::donor_signal(k, &fe),
                    "{k} {from}"
                );
                if k == 0 {
                    assert_eq!(te.flip_px[0], fe.flip_px[0]);
                }
            }
            let meta = adacrop_model::checkpoint::load_meta(
                &AdaptRun::new(fx.root.join("on")).checkpoint(),
            )?;
            let trunks = [
                meta.decoder.vp_trunk,
                meta.decoder.left_trunk,
                meta.decoder.right_trunk,
            ];
            if d.verdict.kept {
                assert_eq!(on.kept.map(|k| k.step), Some(name.to_string()));
                assert_eq!(trunks, transferred);
            } else {
                assert_eq!(on.kept.map(|k| k.step), Some(kept_off));
                assert_eq!(trunks, [false; 3]);
                assert_eq!(weights("on")?, weights("off")?);
            }
        }
    }
    // A composed checkpoint is not adapted further: a one-line error, nothing written.
    let mut composed = crate::model::TrainedModel::load(&fx.source(), &default_autodiff_device())?;
    composed.decoder = composed
        .decoder
        .with_vp_of(&composed.decoder)
        .ok_or("same architecture")?;
    let dir = fx.root.join("composed");
    composed.save(&dir)?;
    let err = fx
        .run_from(&dir, &c, "from-composed", false, None)
        .err()
        .ok_or("a composed source was adapted")?;
    assert!(
        matches!(err, crate::TrainError::ComposedSource { .. }),
        "{err}"
    );
    assert!(!fx.root.join("from-composed").exists());
    Ok(())
}

/// The evidence keep rule loosened to keep a step whose scores rose (`max_worse` 100, no flip
/// veto), with `hold_unimproved` and without the transfers of undone steps.
fn loose_rule_config() -> AdaptConfig {
    let mut c = tiny_config(Method::Geometric);
    c.stage2.keep = super::KeepRule::Evidence;
    c.stage2.evidence.max_worse = 100.0;
    c.stage2.evidence.flip_veto = false;
    c.stage2.evidence.vp_transfer = false;
    c.stage2.evidence.intercept_transfer = false;
    c.stage2.evidence.hold_unimproved = true;
    c
}

/// `stage2.evidence.hold_unimproved`: with a rule that keeps a step whose intercept scores rose
/// (`max_worse` 100), each keypoint whose score a kept step raised stays at its weights before
/// the step: the end of the run composes them (step `transfer`), whose evaluation of each held
/// keypoint is that of the step it is held at, and of every other keypoint the kept step's, bit
/// for bit. Without the hold the same run keeps the step whole.
#[test]
fn a_kept_step_does_not_get_the_keypoints_it_made_worse() -> R {
    let _serial = one_at_a_time();
    let fx = Fixture::new()?;
    let mut c = loose_rule_config();
    c.stage2.evidence.hold_unimproved = false;
    let off = fx.run(&c, "off", false, None)?;
    c.stage2.evidence.hold_unimproved = true;
    let on = fx.run(&c, "on", false, None)?;
    let state: super::ProgressState = read_json(&AdaptRun::new(fx.root.join("on")).progress())?;
    let kept_off = off.kept.map(|k| k.step).ok_or("a kept step")?;
    assert_ne!(kept_off, "before", "the loose rule keeps a step");
    assert!(
        state.held.iter().any(Option::is_some),
        "no keypoint held: {:?}",
        on.notes
    );
    let eval = recorded_eval;
    let t = eval(&on, "transfer")?;
    for (k, held) in state.held.iter().enumerate() {
        let from = held.map_or(kept_off.clone(), |s| s.to_string());
        assert_eq!(t[k].to_bits(), eval(&on, &from)?[k].to_bits(), "{k} {from}");
    }
    let decision = on
        .decisions
        .iter()
        .find(|d| d.step == "transfer")
        .ok_or("a transfer decision")?;
    assert!(decision.verdict.kept, "{}", decision.verdict.why);
    assert_eq!(on.kept.map(|k| k.step).as_deref(), Some("transfer"));
    assert!(on.notes.iter().any(|n| n.contains(" held at ")));
    let meta =
        adacrop_model::checkpoint::load_meta(&AdaptRun::new(fx.root.join("on")).checkpoint())?;
    let trunks = [
        meta.decoder.vp_trunk,
        meta.decoder.left_trunk,
        meta.decoder.right_trunk,
    ];
    assert_eq!(trunks, state.held.map(|h| h.is_some()));
    Ok(())
}

/// `stage2.label_with_donors`: with keypoints held before stage 2 (the loose rule of the test
/// above), iteration 1 predicts its pseudo-labels with the composition and says so; the steps
/// before it are judged exactly as without the option, and without it no iteration labels with
/// a composition.
#[test]
fn stage_2_labels_with_the_composition_when_asked() -> R {
    let _serial = one_at_a_time();
    let fx = Fixture::new()?;
    let mut c = loose_rule_config();
    c.stage2.label_with_donors = false;
    let off = fx.run(&c, "off", false, None)?;
    c.stage2.label_with_donors = true;
    let on = fx.run(&c, "on", false, None)?;
    let labels_note = |r: &AdaptReport| {
        r.notes
            .iter()
            .position(|n| n.starts_with("stage 2 iteration 1 pseudo-labels with "))
    };
    assert_eq!(labels_note(&off), None, "{:?}", off.notes);
    let at = labels_note(&on).ok_or_else(|| format!("no labelling note: {:?}", on.notes))?;
    // Something was held before iteration 1, and the note names it.
    let held_before = on.notes[..at].iter().any(|n| n.contains(" held at "));
    assert!(held_before, "{:?}", on.notes);
    assert!(on.notes[at].contains("(held)"), "{}", on.notes[at]);
    let before_stage2 = |r: &AdaptReport| {
        r.decisions
            .iter()
            .take_while(|d| !d.step.starts_with("iteration"))
            .cloned()
            .collect::<Vec<_>>()
    };
    assert_eq!(before_stage2(&on), before_stage2(&off));
    Ok(())
}

#[test]
fn a_failed_transfer_part_falls_back_one_layer() {
    let donor = Part::Donor {
        replaces: super::Evidence {
            vp_disparity_px: Some(10.0),
            flip_px: [5.0; 3],
            intercept_disparity_px: Some([10.0; 2]),
            base_width_px: 20.0,
            canonical_base_width_px: Some(20.0),
        },
    };
    // VP from a donor failed, left held weights passed, right is the kept model's.
    let (mut held, mut donors) = ([true; 3], [true; 3]);
    let parts = [donor, Part::Held, Part::Kept];
    assert!(drop_failed(
        parts,
        [false, true, true],
        &mut held,
        &mut donors
    ));
    assert_eq!((held, donors), ([true; 3], [false, true, true]));
    // Then the VP's held weights fail: the VP is the kept model's from now on.
    assert!(drop_failed(
        [Part::Held, Part::Held, Part::Kept],
        [false, true, true],
        &mut held,
        &mut donors
    ));
    assert_eq!((held, donors), ([false, true, true], [false, true, true]));
    // Nothing that passed, and nothing of the kept model's, is dropped.
    assert!(!drop_failed(parts, [true; 3], &mut held, &mut donors));
    assert!(!drop_failed(
        [Part::Kept; 3],
        [true; 3],
        &mut held,
        &mut donors
    ));
    assert_eq!((held, donors), ([false, true, true], [false, true, true]));
}
