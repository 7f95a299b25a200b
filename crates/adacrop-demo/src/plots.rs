//! The plots of a source-training run (`loss.png`) and of an adaptation run (`stage1.png`,
//! `labels.png`), drawn with [`adacrop_plot::line_panels`]; `adacrop train-source`,
//! `adacrop adapt` and the demo draw them after every epoch or step.

use std::path::Path;

use adacrop_plot::{Panel, PlotError, Series, line_panels};
use adacrop_train::adapt::report::Stage1Step;
use adacrop_train::adapt::{AdaptReport, AdaptRun, LabelCounts};
use adacrop_train::runlog::TrainLog;

/// Draw `log` as two panels: train loss per epoch (log scale) and val mean L1 per keypoint
/// (VP blue, left intercept orange, right intercept green) against the epoch.
pub fn plot_train_log(path: &Path, log: &TrainLog) -> Result<(), PlotError> {
    let loss = Series {
        name: "train loss (mean over the epoch)".into(),
        points: log
            .epochs
            .iter()
            .map(|e| (e.epoch as f64, e.train_loss))
            .collect(),
    };
    let val: Vec<Series> = (0..3)
        .map(|k| Series {
            name: adacrop_train::metrics::KEYPOINT_NAMES[k].replace('_', " "),
            points: log
                .epochs
                .iter()
                .filter_map(|e| e.val_l1_px.map(|l| (e.epoch as f64, l[k])))
                .collect(),
        })
        .collect();
    line_panels(
        path,
        &[
            Panel {
                title: "Source training: train loss per epoch".into(),
                x_label: "epoch".into(),
                y_label: "loss (log scale)".into(),
                series: vec![loss],
                log_y: true,
            },
            Panel {
                title: format!(
                    "Validation mean L1 per keypoint ({} images)",
                    log.val_images
                ),
                x_label: "epoch".into(),
                y_label: "mean L1 (px)".into(),
                series: val,
                log_y: false,
            },
        ],
    )?;
    Ok(())
}

/// Draw `stage1.png` (per step: the loss; the batch's mean VP disparity and tether; the
/// fraction of the batch over the gate threshold) and `labels.png` (per iteration: images
/// labelled, intercept labels, both / left-only / right-only pairs, transferred labels; the
/// training loss).
pub fn plot_adapt_report(run: &AdaptRun, report: &AdaptReport) -> Result<(), PlotError> {
    let target = Path::new(&report.target).file_name().map_or_else(
        || report.target.clone(),
        |n| n.to_string_lossy().into_owned(),
    );
    if let Some(s1) = report.stage1.as_ref().filter(|s| !s.steps.is_empty()) {
        let series = |name: &str, f: &dyn Fn(&Stage1Step) -> f64| Series {
            name: name.into(),
            points: s1.steps.iter().map(|s| (s.step as f64, f(s))).collect(),
        };
        let threshold = report
            .gate
            .as_ref()
            .map(|g| format!(" ({} px)", g.threshold_px))
            .unwrap_or_default();
        line_panels(
            &run.stage1_plot(),
            &[
                Panel {
                    title: format!("Stage 1 on {target}: loss per step"),
                    x_label: "step".into(),
                    y_label: "loss".into(),
                    series: vec![series("loss", &|s| s.loss)],
                    log_y: false,
                },
                Panel {
                    title: format!("Stage 1 on {target}: batch mean VP disparity and tether"),
                    x_label: "step".into(),
                    y_label: "mean L1 (px)".into(),
                    series: vec![
                        series("VP disparity, left vs right", &|s| s.disparity_px),
                        series("tether to the source VP", &|s| s.tether_px),
                    ],
                    log_y: false,
                },
                Panel {
                    title: format!("Stage 1 on {target}: pairs over the gate threshold{threshold}"),
                    x_label: "step".into(),
                    y_label: "fraction of the batch".into(),
                    series: vec![series("VP disparity over the threshold", &|s| {
                        s.fraction_over_threshold
                    })],
                    log_y: false,
                },
            ],
        )?;
    }
    if !report.iterations.is_empty() {
        let series = |name: &str, f: &dyn Fn(&LabelCounts) -> usize| Series {
            name: name.into(),
            points: report
                .iterations
                .iter()
                .map(|i| (i.iteration as f64, f(&i.counts) as f64))
                .collect(),
        };
        let loss = Series {
            name: "loss (last epoch)".into(),
            points: report
                .iterations
                .iter()
                .filter_map(|i| i.loss.last().map(|l| (i.iteration as f64, *l)))
                .collect(),
        };
        line_panels(
            &run.labels_plot(),
            &[
                Panel {
                    title: format!("Stage 2 on {target}: pseudo-labels per iteration"),
                    x_label: "iteration".into(),
                    y_label: "count".into(),
                    series: vec![
                        series("images labelled", &|c| c.images),
                        series("intercept labels", &|c| c.intercepts),
                        series("pairs, both accepted", &|c| c.both),
                        series("pairs, left only", &|c| c.left_only),
                        series("pairs, right only", &|c| c.right_only),
                        series("labels transferred", &|c| c.transferred),
                    ],
                    log_y: false,
                },
                Panel {
                    title: format!("Stage 2 on {target}: training loss per iteration"),
                    x_label: "iteration".into(),
                    y_label: "loss (log scale)".into(),
                    series: vec![loss],
                    log_y: true,
                },
            ],
        )?;
    }
    Ok(())
}

/// Draw `follow.png` of a follow run: mean L1 per keypoint in windows over the drive (where
/// the drive has labels), the model version predicting each frame (each step is a swap), and
/// each frame's prediction latency, split by whether a background job was running.
pub fn plot_follow_report(
    path: &Path,
    report: &adacrop_follow::FollowReport,
    lines: &[adacrop_follow::PredictionLine],
) -> Result<(), PlotError> {
    let drive = Path::new(&report.source).file_name().map_or_else(
        || report.source.clone(),
        |n| n.to_string_lossy().into_owned(),
    );
    let t0 = lines.first().map_or(0, |l| l.stamp_ns);
    let secs = |l: &adacrop_follow::PredictionLine| (l.stamp_ns - t0) as f64 * 1e-9;
    let window = adacrop_follow::report::WINDOW_S;
    let accuracy: Vec<Series> = (0..3)
        .map(|k| Series {
            name: adacrop_train::metrics::KEYPOINT_NAMES[k].replace('_', " "),
            points: report
                .windows
                .iter()
                .filter_map(|w| w.mean_l1_px.map(|l| (0.5 * (w.start_s + w.end_s), l[k])))
                .collect(),
        })
        .collect();
    let swaps = match report.swaps.as_slice() {
        [] => "no swap".to_string(),
        [one] => format!("1 swap, at {:.1} s", one.at_s),
        many => format!("{} swaps, the first at {:.1} s", many.len(), many[0].at_s),
    };
    let version = Series {
        name: "version (0 = source)".into(),
        points: lines
            .iter()
            .map(|l| (secs(l), l.model_version as f64))
            .collect(),
    };
    let latency = |adapting: bool, name: &str| Series {
        name: name.into(),
        points: lines
            .iter()
            // The first frame warms up (one-time set-up); the report leaves it out too.
            .skip(1)
            .filter(|l| l.adapting == adapting)
            .filter_map(|l| l.latency_ms.map(|ms| (secs(l), ms)))
            .collect(),
    };
    let mode = match (report.adapt, report.realtime) {
        (false, _) => "no adaptation",
        (true, true) => "adapting, real time",
        (true, false) => "adapting, as fast as predicted",
    };
    line_panels(
        path,
        &[
            Panel {
                title: format!("Mean L1 per keypoint in {window:.0}-s windows ({swaps})"),
                x_label: "time into the drive, window centre (s)".into(),
                y_label: "mean L1 (px)".into(),
                series: accuracy,
                log_y: false,
            },
            Panel {
                title: format!("Model predicting each frame of {drive} ({mode})"),
                x_label: "time into the drive (s)".into(),
                y_label: "model version (a step = a swap)".into(),
                series: vec![version],
                log_y: false,
            },
            Panel {
                title: format!(
                    "Prediction latency per frame ({} of {} frames dropped)",
                    report.dropped, report.frames
                ),
                x_label: "time into the drive (s)".into(),
                y_label: "encoder + decoder + geometry (ms)".into(),
                series: vec![
                    latency(false, "no job running"),
                    latency(true, "an adaptation job running"),
                ],
                log_y: false,
            },
        ],
    )
}
