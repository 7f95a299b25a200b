//! Running the demo: synthesise the source field and three target fields, train the source
//! model, evaluate it on each target, adapt to each target with every planned method, evaluate
//! again, and write the report, the figure and the plots into one self-contained folder. Each
//! step is a library call (`adacrop_synth::generate`, `train_source`, `evaluate_split`,
//! `adapt`); this module only sequences them and measures their time.

use std::path::{Path, PathBuf};
use std::time::Instant;

use adacrop_data::{Progress, Split};
use adacrop_geometry::Rig;
use adacrop_model::backend::default_device;
use adacrop_synth::{Domain, GenerateSpec, PoseRanges, RenderOptions, SplitPlan, Synthesizer};
use adacrop_train::adapt::{AdaptOptions, Method, adapt, border_choice};
use adacrop_train::evaluate::{Evaluation, evaluate_split};
use adacrop_train::metrics::{KeypointMetrics, Metrics};
use adacrop_train::model::TrainedModel;
use adacrop_train::runlog::RunFolder;
use adacrop_train::source::{SourceOptions, train_source};

use crate::error::DemoError;
use crate::figure;
use crate::folder::DemoFolder;
use crate::plan::{ORCHARD_RIG_JSON, Plan, TargetPlan};
use crate::plots::{plot_adapt_report, plot_train_log};
use crate::report::{
    self, DEMO_REPORT_FORMAT, DemoReport, IterationDigest, MethodResult, SourceSummary,
    TargetResult, Timing, improves_every_keypoint, improves_every_target, not_improved, ratio,
};

/// A phase of the demo starting or ending, as [`run_demo`] reports it to its caller (the CLI
/// prints `[3/12] train-source on early-corn (16 epochs)` and `done in 151.4 s`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Phase<'a> {
    /// Phase `step` of `steps` (1-based) starts.
    Started {
        /// 1-based index of the phase.
        step: usize,
        /// Phases in the whole run.
        steps: usize,
        /// What the phase does.
        name: &'a str,
    },
    /// The phase that started last is done.
    Finished {
        /// What the phase did.
        name: &'a str,
        /// Its wall time, seconds.
        seconds: f64,
    },
}

/// Wall-clock bookkeeping of the phases, reported as they start and finish.
struct Clock<'a> {
    start: Instant,
    timings: Vec<Timing>,
    step: usize,
    steps: usize,
    on_phase: &'a mut dyn FnMut(Phase<'_>),
}

impl Clock<'_> {
    fn phase<T>(
        &mut self,
        name: &str,
        f: impl FnOnce() -> Result<T, DemoError>,
    ) -> Result<T, DemoError> {
        self.step += 1;
        (self.on_phase)(Phase::Started {
            step: self.step,
            steps: self.steps,
            name,
        });
        let t = Instant::now();
        let out = f()?;
        let seconds = t.elapsed().as_secs_f64();
        (self.on_phase)(Phase::Finished { name, seconds });
        self.timings.push(Timing {
            phase: name.to_string(),
            seconds,
        });
        Ok(out)
    }
}

/// One dataset the demo renders.
struct SynthJob<'a> {
    /// Domain name.
    domain: &'a str,
    /// The rig it is seen with.
    rig: &'a Rig,
    /// Frames in all.
    frames: usize,
    /// The split plan, e.g. `val=30`.
    splits: String,
    /// Seed of the dataset.
    seed: u64,
}

fn synthesize(
    job: &SynthJob,
    supersample: usize,
    out: &Path,
    progress: &dyn Progress,
) -> Result<adacrop_data::Dataset, DemoError> {
    let domain_name = job.domain;
    let domain = Domain::resolve(domain_name)?;
    let synth = Synthesizer::new(domain, job.rig, RenderOptions { supersample })?;
    let spec = GenerateSpec {
        frames: job.frames,
        seed: job.seed,
        splits: SplitPlan::parse(&job.splits)?,
        poses: PoseRanges::default(),
    };
    adacrop_synth::generate(&synth, &spec, out, progress).map_err(|source| DemoError::Render {
        domain: domain_name.to_string(),
        path: out.to_path_buf(),
        source,
    })
}

fn target_rig(plan: &TargetPlan) -> Result<Rig, DemoError> {
    Ok(match plan.rig.as_deref() {
        Some(name) if name.ends_with("orchard.json") => Rig::from_json_str(ORCHARD_RIG_JSON, name)?,
        Some(name) => Rig::from_json_file(Path::new(name))?,
        None => Rig::default_rig(),
    })
}

/// Write `bytes` to `path` atomically.
fn write_file(path: &Path, bytes: &[u8]) -> Result<(), DemoError> {
    adacrop_data::write_atomic(path, bytes).map_err(|source| DemoError::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// Check what can fail in a plan before any work: its training config, and that its encoder
/// loads (a missing weight file, a name that does not match the checkpoint, a bad input size).
/// [`run_demo`] calls it first; a caller can call it before preparing the output folder.
pub fn check_plan(plan: &Plan) -> Result<(), DemoError> {
    plan.train_config()
        .validate()
        .map_err(adacrop_train::TrainError::from)?;
    adacrop_model::encoder::build_encoder(&plan.encoder.spec(), &default_device())?;
    Ok(())
}

/// Run the whole demo into `folder` (from [`crate::prepare_folder`]) with `plan`. `progress`
/// renders the progress within each phase, `on_phase` hears each phase start and finish.
/// Returns the report (also written as `report.json` and `report.md`).
pub fn run_demo(
    plan: &Plan,
    folder: &DemoFolder,
    progress: &dyn Progress,
    on_phase: &mut dyn FnMut(Phase<'_>),
) -> Result<DemoReport, DemoError> {
    write_file(
        &folder.marker(),
        serde_json::to_string_pretty(plan)?.as_bytes(),
    )?;
    let n_targets = plan.targets.len();
    let mut clock = Clock {
        start: Instant::now(),
        timings: Vec::new(),
        step: 0,
        steps: 1 + n_targets + 1 + 1 + n_targets * plan.methods.len() + 1,
        on_phase,
    };
    let source_rig = Rig::default_rig();
    check_plan(plan)?;

    // 1. Data.
    let sizes = &plan.sizes;
    let source_dir = folder.data(&plan.source_domain);
    clock.phase(
        &format!(
            "synth {} (source, {} frames)",
            plan.source_domain, sizes.source_frames
        ),
        || {
            let job = SynthJob {
                domain: &plan.source_domain,
                rig: &source_rig,
                frames: sizes.source_frames,
                splits: format!("val={}", sizes.source_val),
                seed: plan.seed,
            };
            synthesize(&job, sizes.supersample, &source_dir, progress)
        },
    )?;
    let mut target_rigs = Vec::new();
    for (k, t) in plan.targets.iter().enumerate() {
        let rig = target_rig(t)?;
        let dataset = clock.phase(
            &format!(
                "synth {} (target, {} adapt + {} val)",
                t.domain, sizes.target_adapt, sizes.target_val
            ),
            || {
                let job = SynthJob {
                    domain: &t.domain,
                    rig: &rig,
                    frames: sizes.target_adapt + sizes.target_val,
                    splits: format!("adapt={},val={}", sizes.target_adapt, sizes.target_val),
                    seed: plan.seed.wrapping_mul(1000).wrapping_add(k as u64 + 1),
                };
                synthesize(&job, sizes.supersample, &folder.data(&t.domain), progress)
            },
        )?;
        target_rigs.push(dataset.rig);
    }

    // 2. Source training.
    let train_config = plan.train_config();
    let source_run = folder.source_run();
    let log = clock.phase(
        &format!(
            "train-source on {} ({} epochs)",
            plan.source_domain, sizes.epochs
        ),
        || {
            let options = SourceOptions {
                data_dir: &source_dir,
                out: &source_run,
                resume: false,
                progress,
                stop_after_epochs: None,
            };
            let mut plot_error = None;
            let log = train_source(&train_config, &options, &mut |run, log| {
                if let Err(e) = plot_train_log(&run.plot(), log) {
                    plot_error = Some(e);
                }
            })?;
            if let Some(source) = plot_error {
                return Err(DemoError::Plot {
                    what: "the source loss plot",
                    source,
                });
            }
            Ok(log)
        },
    )?;
    let source_model =
        TrainedModel::load(&source_run, &default_device()).map_err(|source| DemoError::Load {
            path: RunFolder::new(&source_run).checkpoint(),
            source: Box::new(source),
        })?;
    let best = log
        .epochs
        .iter()
        .find(|e| Some(e.epoch) == log.best_epoch)
        .and_then(|e| e.val_l1_px);
    let source = SourceSummary {
        domain: plan.source_domain.clone(),
        train_samples: log.train_samples,
        val_images: log.val_images,
        epochs: log.epochs.len(),
        best_epoch: log.best_epoch,
        val_l1_px: best,
        encoder: source_model.meta.encoder_id.slug(),
    };

    // 3. The source model on every target.
    let before: Vec<Evaluation> = clock.phase("eval the source model on every target", || {
        plan.targets
            .iter()
            .map(|t| {
                Ok(evaluate_split(
                    &source_model,
                    &folder.data(&t.domain),
                    Split::Val,
                    None,
                    progress,
                )?)
            })
            .collect::<Result<Vec<_>, DemoError>>()
    })?;

    // 4. Adaptation, then eval of each adapted model.
    let mut targets = Vec::new();
    let mut geometric_evals: Vec<Option<Evaluation>> = Vec::new();
    for (k, t) in plan.targets.iter().enumerate() {
        let data = folder.data(&t.domain);
        let mut methods = Vec::new();
        let mut geometric_eval = None;
        for method_name in &plan.methods {
            let method = Method::parse(method_name)
                .ok_or_else(|| DemoError::UnknownMethod(method_name.clone()))?;
            let config = plan.adapt_config(method);
            let out = folder.adapt_run(&t.domain, method_name);
            let (report, eval, seconds) = clock.phase(
                &format!("adapt to {} ({method_name}) and eval", t.domain),
                || {
                    let t0 = Instant::now();
                    let options = AdaptOptions {
                        checkpoint: &source_run,
                        target: &data,
                        out: &out,
                        eval: Some(&data),
                        resume: false,
                        diagnose_labels: false,
                        progress,
                        stop_after_steps: None,
                    };
                    let mut plot_error = None;
                    let report = adapt(&config, &options, &mut |run, report| {
                        if let Err(e) = plot_adapt_report(run, report) {
                            plot_error = Some(e);
                        }
                    })?;
                    if let Some(source) = plot_error {
                        return Err(DemoError::Plot {
                            what: "the adaptation plots",
                            source,
                        });
                    }
                    let seconds = t0.elapsed().as_secs_f64();
                    let adapted = TrainedModel::load(&out, &default_device())?;
                    let eval = evaluate_split(&adapted, &data, Split::Val, None, progress)?;
                    Ok((report, eval, seconds))
                },
            )?;
            let before_l1 = per_keypoint(&before[k].metrics, |m| m.mean_l1_px)?;
            let after = per_keypoint(&eval.metrics, |m| m.mean_l1_px)?;
            methods.push(MethodResult {
                method: method_name.clone(),
                run: format!("runs/{}-{method_name}", t.domain),
                after_l1_px: after,
                after_median_l1_px: per_keypoint(&eval.metrics, |m| m.median_l1_px)?,
                ratio: ratio(&after, &before_l1),
                gate: report.gate.clone(),
                stage1: report.stage1.as_ref().map(|s| s.status.to_string()),
                stage1_final_disparity_px: report
                    .stage1
                    .as_ref()
                    .and_then(|s| s.steps.last())
                    .map(|s| s.disparity_px),
                border_reference: report
                    .stage1
                    .as_ref()
                    .and_then(|s| border_choice(&s.border_candidates)),
                iterations: report
                    .iterations
                    .iter()
                    .map(|i| IterationDigest {
                        iteration: i.iteration,
                        counts: i.counts.clone(),
                    })
                    .collect(),
                stopped: report.stopped.clone(),
                seconds,
            });
            if method == Method::Geometric {
                geometric_eval = Some(eval);
            }
        }
        targets.push(TargetResult {
            domain: t.domain.clone(),
            row_spacing_m: target_rigs[k].field.row_spacing_m,
            adapt_pairs: sizes.target_adapt,
            val_images: before[k].metrics.images,
            before_l1_px: per_keypoint(&before[k].metrics, |m| m.mean_l1_px)?,
            before_median_l1_px: per_keypoint(&before[k].metrics, |m| m.median_l1_px)?,
            methods,
        });
        geometric_evals.push(geometric_eval);
    }

    // 5. Figure.
    let figure_path = folder.figure();
    clock.phase("figure.png", || {
        let datas: Vec<PathBuf> = plan
            .targets
            .iter()
            .map(|t| folder.data(&t.domain))
            .collect();
        let mut panels = Vec::new();
        for (k, data) in datas.iter().enumerate() {
            let after = geometric_evals[k].as_ref().unwrap_or(&before[k]);
            let chosen = figure::spread(before[k].predictions.len(), plan.figure_images);
            let images = chosen
                .into_iter()
                .filter_map(|i| Some((before[k].predictions.get(i)?, after.predictions.get(i)?)))
                .collect();
            panels.push(figure::TargetPanel {
                name: &plan.targets[k].domain,
                data,
                images,
            });
        }
        figure::write(&figure_path, &panels)?;
        Ok(())
    })?;

    // 6. Report.
    let geometric_improves_every_target = improves_every_target(&targets, "geometric");
    let geometric_improves_every_keypoint = improves_every_keypoint(&targets, "geometric");
    let geometric_not_improved = not_improved(&targets, "geometric");
    let report = DemoReport {
        format: DEMO_REPORT_FORMAT.to_string(),
        plan: plan.clone(),
        threads: rayon::current_num_threads(),
        source,
        targets,
        geometric_improves_every_target,
        geometric_improves_every_keypoint,
        geometric_not_improved,
        timings: clock.timings.clone(),
        total_seconds: clock.start.elapsed().as_secs_f64(),
    };
    write_report(folder, &report)?;
    Ok(report)
}

/// Write `report.json` and `report.md` atomically.
pub fn write_report(folder: &DemoFolder, report: &DemoReport) -> Result<(), DemoError> {
    let json = serde_json::to_string_pretty(report)?;
    write_file(&folder.report_json(), json.as_bytes())?;
    write_file(&folder.report_md(), report::markdown(report).as_bytes())
}

/// One statistic of each of the three keypoints (VP, left, right) of an evaluation.
fn per_keypoint(
    metrics: &Metrics,
    stat: impl Fn(&KeypointMetrics) -> f64,
) -> Result<[f64; 3], DemoError> {
    match metrics.keypoints.as_slice() {
        [a, b, c] => Ok([stat(a), stat(b), stat(c)]),
        v => Err(DemoError::KeypointCount(v.len())),
    }
}
