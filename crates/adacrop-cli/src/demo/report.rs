//! The demo's `report.json` (every measured number of the run) and its `report.md` rendering:
//! Table I per target, the stage-1 gate decisions, pseudo-labels accepted per iteration and the
//! timing of every phase.

use adacrop_train::adapt::{GateDecision, LabelCounts};
use adacrop_train::metrics::KEYPOINT_LABELS;
use serde::Serialize;

use super::plan::Plan;

/// Format tag of the demo's `report.json`.
pub const DEMO_REPORT_FORMAT: &str = "adacrop-demo-report/1";

/// The source model as trained by the demo.
#[derive(Debug, Clone, Serialize)]
pub struct SourceSummary {
    /// Source domain.
    pub domain: String,
    /// Training samples per epoch (left and right images of the `train` split).
    pub train_samples: usize,
    /// Labelled source val images.
    pub val_images: usize,
    /// Epochs trained.
    pub epochs: usize,
    /// The kept (best-validation) epoch.
    pub best_epoch: Option<usize>,
    /// Source val mean L1 per keypoint (VP, left, right) at the kept epoch, px.
    pub val_l1_px: Option<[f64; 3]>,
    /// The encoder id the decoder was trained on.
    pub encoder: String,
}

/// One stage-2 iteration's pseudo-labels.
#[derive(Debug, Clone, Serialize)]
pub struct IterationDigest {
    /// 1-based iteration.
    pub iteration: usize,
    /// Counts as logged by `adapt`.
    pub counts: LabelCounts,
}

/// One adaptation method on one target.
#[derive(Debug, Clone, Serialize)]
pub struct MethodResult {
    /// `geometric`, `entropy` or `oracle`.
    pub method: String,
    /// Its run folder, relative to the demo folder.
    pub run: String,
    /// Mean L1 per keypoint on the target's val split after adaptation, px (`adacrop eval`).
    pub after_l1_px: [f64; 3],
    /// Median L1 per keypoint after adaptation, px (robust to a few far-off intercepts).
    pub after_median_l1_px: [f64; 3],
    /// `after / before` per keypoint.
    pub ratio: [f64; 3],
    /// The stage-1 gate on the source model (`null` where it does not apply, e.g. `oracle`).
    pub gate: Option<GateDecision>,
    /// Stage 1 status: `ran` or why it was skipped.
    pub stage1: Option<String>,
    /// Stage-1 mean VP disparity of the last step's batch, px (when it ran).
    pub stage1_final_disparity_px: Option<f64>,
    /// With `stage1.border_reference = best_fit`: the border reference stage 1 continued with
    /// and each candidate's median prior misfit, e.g. `source (adapted 272.8 px, source 140.5
    /// px)`.
    pub border_reference: Option<String>,
    /// Pseudo-labels per stage-2 iteration.
    pub iterations: Vec<IterationDigest>,
    /// Why stage 2 stopped early, if it did.
    pub stopped: Option<String>,
    /// Seconds of the `adapt` call.
    pub seconds: f64,
}

/// One target field.
#[derive(Debug, Clone, Serialize)]
pub struct TargetResult {
    /// Domain name.
    pub domain: String,
    /// Row spacing of the target's rig, metres.
    pub row_spacing_m: f64,
    /// Adapt pairs.
    pub adapt_pairs: usize,
    /// Labelled val images.
    pub val_images: usize,
    /// The source model on the target's val split (before adaptation), px.
    pub before_l1_px: [f64; 3],
    /// Median L1 per keypoint before adaptation, px.
    pub before_median_l1_px: [f64; 3],
    /// Per method.
    pub methods: Vec<MethodResult>,
}

impl TargetResult {
    /// The result of `method`, if it ran.
    pub fn method(&self, method: &str) -> Option<&MethodResult> {
        self.methods.iter().find(|m| m.method == method)
    }
}

/// The wall time of one phase.
#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    /// What ran.
    pub phase: String,
    /// Seconds.
    pub seconds: f64,
}

/// `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    /// Always [`DEMO_REPORT_FORMAT`].
    pub format: String,
    /// The sizes and settings of the run.
    pub plan: Plan,
    /// Rayon threads used.
    pub threads: usize,
    /// The source model.
    pub source: SourceSummary,
    /// Every target.
    pub targets: Vec<TargetResult>,
    /// Whether `geometric` lowered the mean (over the three keypoints) L1 on every target.
    pub geometric_improves_every_target: bool,
    /// Every phase, in order.
    pub timings: Vec<Timing>,
    /// Wall time of the whole demo, seconds.
    pub total_seconds: f64,
}

fn mean3(x: &[f64; 3]) -> f64 {
    (x[0] + x[1] + x[2]) / 3.0
}

/// The after/before ratio per keypoint (NaN where `before` is 0).
pub fn ratio(after: &[f64; 3], before: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|k| {
        if before[k] > 0.0 {
            after[k] / before[k]
        } else {
            f64::NAN
        }
    })
}

/// Whether `method` lowered the three-keypoint mean L1 on every target.
pub fn improves_every_target(targets: &[TargetResult], method: &str) -> bool {
    !targets.is_empty()
        && targets.iter().all(|t| {
            t.method(method)
                .is_some_and(|m| mean3(&m.after_l1_px) < mean3(&t.before_l1_px))
        })
}

fn method_label(method: &str) -> &str {
    match method {
        "geometric" => "AdaCropFollow (geometric prior)",
        "entropy" => "Entropy / confidence baseline",
        "oracle" => "Oracle (true labels)",
        "none" => "No adaptation",
        other => other,
    }
}

fn row(label: &str, l1: &[f64; 3]) -> String {
    format!(
        "| {label} | {:.2} | {:.2} | {:.2} | {:.2} |\n",
        l1[0],
        l1[1],
        l1[2],
        mean3(l1)
    )
}

fn fmt_duration(seconds: f64) -> String {
    if seconds >= 60.0 {
        format!(
            "{:.0} min {:02.0} s",
            (seconds / 60.0).floor(),
            seconds % 60.0
        )
    } else {
        format!("{seconds:.1} s")
    }
}

/// `report.md`.
pub fn markdown(r: &DemoReport) -> String {
    let p = &r.plan;
    let mut s = String::new();
    s.push_str("# adacrop demo report\n\n");
    s.push_str(&format!(
        "Preset `{}`, seed {}, encoder `{}`, {} threads; the whole run took {}. Every number below \
         was measured by this run (`report.json` holds them all).\n\n",
        p.preset.name(),
        p.seed,
        r.source.encoder,
        r.threads,
        fmt_duration(r.total_seconds)
    ));
    s.push_str(&format!(
        "Source: `{}`, {} frames ({} val). Targets: {} `adapt` stereo pairs (labels unused) and {} \
         labelled `val` frames each. Source training {} epochs; stage 1 {} steps of {} pairs; \
         stage 2 {} iterations of {} epochs.\n\n",
        p.source_domain,
        p.source_frames,
        p.source_val,
        p.target_adapt,
        p.target_val,
        p.epochs,
        p.stage1_steps,
        p.stage1_batch_pairs,
        p.stage2_iterations,
        p.stage2_epochs
    ));
    s.push_str("## Source model\n\n");
    match (r.source.best_epoch, r.source.val_l1_px) {
        (Some(e), Some(l1)) => s.push_str(&format!(
            "Trained on {} samples per epoch; kept epoch {e} of {}. Source val mean L1: VP {:.2} px, \
             left {:.2} px, right {:.2} px ({} images).\n\n",
            r.source.train_samples, r.source.epochs, l1[0], l1[1], l1[2], r.source.val_images
        )),
        _ => s.push_str("No validated epoch.\n\n"),
    }

    s.push_str("## Table I: mean L1 error per keypoint (px) on each target's val split\n\n");
    s.push_str(
        "Measured as `adacrop eval --metric l1` does (|du| + |dv|, intercepts on the bottom row). \
         Lower is better; the last row is after / before for the paper's method.\n\n",
    );
    for t in &r.targets {
        s.push_str(&format!(
            "### {} (row spacing {} m, {} val images)\n\n",
            t.domain, t.row_spacing_m, t.val_images
        ));
        s.push_str("| Model | Vanishing point | Left intercept | Right intercept | Mean |\n");
        s.push_str("|---|---:|---:|---:|---:|\n");
        s.push_str(&row("Source model, before adaptation", &t.before_l1_px));
        for m in &t.methods {
            s.push_str(&row(method_label(&m.method), &m.after_l1_px));
        }
        if let Some(g) = t.method("geometric") {
            s.push_str(&format!(
                "| after / before (geometric) | {:.2} | {:.2} | {:.2} | {:.2} |\n",
                g.ratio[0],
                g.ratio[1],
                g.ratio[2],
                mean3(&g.after_l1_px) / mean3(&t.before_l1_px)
            ));
        }
        s.push('\n');
    }
    s.push_str(&format!(
        "The paper's method lowers the mean L1 on every target: **{}**.\n\n",
        if r.geometric_improves_every_target {
            "yes"
        } else {
            "no"
        }
    ));
    s.push_str(&median_table(r));

    s.push_str("## Stage-1 gate (source model's left/right VP disparity)\n\n");
    s.push_str(
        "Border reference: whose border points stage 1's tethers held, chosen by the median prior \
         misfit of each candidate's stage-1 result (`stage1.border_reference = best_fit`).\n\n",
    );
    s.push_str("| Target | Method | Pairs | Over threshold | Fraction | Threshold (px) | Mean disparity (px) | Decision | Stage 1 | Border reference |\n");
    s.push_str("|---|---|---:|---:|---:|---:|---:|---|---|---|\n");
    for t in &r.targets {
        for m in &t.methods {
            let status = m.stage1.clone().unwrap_or_else(|| "-".into());
            let border = m.border_reference.as_deref().unwrap_or("-");
            match &m.gate {
                Some(g) => s.push_str(&format!(
                    "| {} | {} | {} | {} | {:.2} | {} | {:.2} | {} | {} | {} |\n",
                    t.domain,
                    m.method,
                    g.pairs,
                    g.over_threshold,
                    g.fraction,
                    g.threshold_px,
                    g.mean_disparity_px,
                    if g.adapt { "adapt" } else { "skip" },
                    status,
                    border
                )),
                None => s.push_str(&format!(
                    "| {} | {} | - | - | - | - | - | - | {} | {} |\n",
                    t.domain, m.method, status, border
                )),
            }
        }
    }
    s.push('\n');

    s.push_str("## Pseudo-labels accepted per stage-2 iteration\n\n");
    s.push_str(
        "Images with a pseudo-label (of 2 x pairs) / intercept labels among them (two per fully \
         labelled image), split into left (L) and right (R) intercepts, and in brackets the \
         pairs with both images accepted / left only / right only, and the labels transferred \
         to the mate through the prior. An intercept that stays at L 0 (or R 0) under \
         `geometric` is usually one the network does not see on this target: its two \
         predictions never pass the stereo disparity test.\n\n",
    );
    let iterations = p.stage2_iterations;
    s.push_str("| Target | Method |");
    for k in 1..=iterations {
        s.push_str(&format!(" it. {k} |"));
    }
    s.push_str("\n|---|---|");
    for _ in 0..iterations {
        s.push_str("---:|");
    }
    s.push('\n');
    for t in &r.targets {
        for m in &t.methods {
            s.push_str(&format!("| {} | {} |", t.domain, m.method));
            for k in 1..=iterations {
                match m.iterations.iter().find(|i| i.iteration == k) {
                    Some(i) => {
                        let c = &i.counts;
                        s.push_str(&format!(
                            " {} / {} = L {} + R {} ({}/{}/{}, +{}) |",
                            c.images,
                            c.intercepts,
                            c.left_intercepts,
                            c.right_intercepts,
                            c.both,
                            c.left_only,
                            c.right_only,
                            c.transferred
                        ));
                    }
                    None => s.push_str(" - |"),
                }
            }
            s.push('\n');
        }
    }
    for t in &r.targets {
        for m in &t.methods {
            if let Some(stop) = &m.stopped {
                s.push_str(&format!("\n- {} / {}: {stop}", t.domain, m.method));
            }
        }
    }
    s.push_str("\n\n## Timings\n\n| Phase | Seconds |\n|---|---:|\n");
    for t in &r.timings {
        s.push_str(&format!("| {} | {:.1} |\n", t.phase, t.seconds));
    }
    s.push_str(&format!("| **total** | **{:.1}** |\n\n", r.total_seconds));

    s.push_str("## Files\n\n");
    s.push_str(
        "- `figure.png`: per target, rows of val images; in each row the labels (yellow), the \
         source model's prediction before adaptation (magenta) and the prediction after \
         `geometric` adaptation (magenta).\n\
         - `data/<domain>/`: the generated datasets (`adacrop show --data` draws them).\n\
         - `runs/source/`: the source run (`loss.png`, `log.json`, `checkpoint/`).\n\
         - `runs/<target>-<method>/`: each adaptation run (`report.json`, `table.md`, \
         `stage1.png`, `labels.png`, `checkpoint/`).\n",
    );
    s.push_str(&format!(
        "\nKeypoints in table order: {}.\n",
        KEYPOINT_LABELS.join(", ")
    ));
    s
}

/// The median L1 per keypoint of every model on every target, one row per target.
fn median_table(r: &DemoReport) -> String {
    let mut s = String::from(
        "### Median L1 per keypoint (px), VP / left / right\n\n\
         A mean is moved by a few images whose predicted row line leaves the image near the \
         vanishing point's height (its extension to the bottom row can land far off); the median \
         is not.\n\n",
    );
    let methods: Vec<&str> = r
        .targets
        .first()
        .map(|t| t.methods.iter().map(|m| m.method.as_str()).collect())
        .unwrap_or_default();
    s.push_str("| Target | Before |");
    for m in &methods {
        s.push_str(&format!(" {m} |"));
    }
    s.push_str("\n|---|---:|");
    for _ in &methods {
        s.push_str("---:|");
    }
    s.push('\n');
    let cell = |l: &[f64; 3]| format!("{:.1} / {:.1} / {:.1}", l[0], l[1], l[2]);
    for t in &r.targets {
        s.push_str(&format!(
            "| {} | {} |",
            t.domain,
            cell(&t.before_median_l1_px)
        ));
        for m in &methods {
            match t.method(m) {
                Some(res) => s.push_str(&format!(" {} |", cell(&res.after_median_l1_px))),
                None => s.push_str(" - |"),
            }
        }
        s.push('\n');
    }
    s.push('\n');
    s
}

/// The summary table printed at the end of the demo.
pub fn summary_table(r: &DemoReport) -> String {
    let mut s = String::from("mean L1 on target val (px): VP / left / right\n");
    s.push_str(&format!("{:<17} {:>23}", "target", "before"));
    let methods: Vec<String> = r
        .targets
        .first()
        .map(|t| t.methods.iter().map(|m| m.method.clone()).collect())
        .unwrap_or_default();
    for m in &methods {
        s.push_str(&format!(" {m:>23}"));
    }
    s.push('\n');
    let cell = |l: &[f64; 3]| format!("{:.1} / {:.1} / {:.1}", l[0], l[1], l[2]);
    for t in &r.targets {
        s.push_str(&format!("{:<17} {:>23}", t.domain, cell(&t.before_l1_px)));
        for m in &methods {
            match t.method(m) {
                Some(res) => s.push_str(&format!(" {:>23}", cell(&res.after_l1_px))),
                None => s.push_str(&format!(" {:>23}", "-")),
            }
        }
        s.push('\n');
    }
    s.push_str(&format!(
        "geometric improves every target: {}; total {}\n",
        if r.geometric_improves_every_target {
            "yes"
        } else {
            "no"
        },
        fmt_duration(r.total_seconds)
    ));
    s
}

#[cfg(test)]
mod tests {
    use super::super::plan::{Plan, Preset};
    use super::*;

    fn target(domain: &str, before: [f64; 3], after: [f64; 3]) -> TargetResult {
        TargetResult {
            domain: domain.into(),
            row_spacing_m: 0.76,
            adapt_pairs: 4,
            val_images: 2,
            before_l1_px: before,
            before_median_l1_px: before.map(|x| x / 2.0),
            methods: vec![MethodResult {
                method: "geometric".into(),
                run: format!("runs/{domain}-geometric"),
                after_l1_px: after,
                after_median_l1_px: after.map(|x| x * 0.3),
                ratio: ratio(&after, &before),
                gate: None,
                stage1: Some("ran".into()),
                stage1_final_disparity_px: Some(1.5),
                border_reference: Some("source (adapted 272.8 px, source 140.5 px)".into()),
                iterations: vec![IterationDigest {
                    iteration: 1,
                    counts: LabelCounts {
                        pairs: 4,
                        both: 2,
                        transferred: 1,
                        images: 5,
                        intercepts: 9,
                        left_intercepts: 5,
                        right_intercepts: 4,
                        ..LabelCounts::default()
                    },
                }],
                stopped: None,
                seconds: 1.0,
            }],
        }
    }

    #[test]
    fn improvement_flag_and_markdown_tables() {
        let better = target("late-brown-corn", [10.0, 20.0, 30.0], [5.0, 10.0, 15.0]);
        let worse = target("orchard", [10.0, 20.0, 30.0], [10.0, 20.0, 31.0]);
        assert_eq!(better.methods[0].ratio, [0.5, 0.5, 0.5]);
        assert!(improves_every_target(
            std::slice::from_ref(&better),
            "geometric"
        ));
        assert!(!improves_every_target(
            &[better.clone(), worse.clone()],
            "geometric"
        ));
        assert!(!improves_every_target(&[], "geometric"));
        assert!(!improves_every_target(
            std::slice::from_ref(&better),
            "entropy"
        ));
        let report = DemoReport {
            format: DEMO_REPORT_FORMAT.into(),
            plan: Plan::new(Preset::Quick, 1),
            threads: 2,
            source: SourceSummary {
                domain: "early-corn".into(),
                train_samples: 8,
                val_images: 2,
                epochs: 1,
                best_epoch: Some(1),
                val_l1_px: Some([1.0, 2.0, 3.0]),
                encoder: "builtin".into(),
            },
            targets: vec![better, worse],
            geometric_improves_every_target: false,
            timings: vec![Timing {
                phase: "synth".into(),
                seconds: 1.25,
            }],
            total_seconds: 75.0,
        };
        let md = markdown(&report);
        assert!(md.contains("| Source model, before adaptation | 10.00 | 20.00 | 30.00 | 20.00 |"));
        assert!(md.contains("| AdaCropFollow (geometric prior) | 5.00 | 10.00 | 15.00 | 10.00 |"));
        assert!(md.contains("| after / before (geometric) | 0.50 | 0.50 | 0.50 | 0.50 |"));
        assert!(md.contains("lowers the mean L1 on every target: **no**"));
        assert!(
            md.contains("| late-brown-corn | 5.0 / 10.0 / 15.0 | 1.5 / 3.0 / 4.5 |"),
            "median table: {md}"
        );
        assert!(md.contains("| orchard | 5.0 / 10.0 / 15.0 | 3.0 / 6.0 / 9.3 |"));
        assert!(
            md.contains(" 5 / 9 = L 5 + R 4 (2/0/0, +1) |"),
            "pseudo-label counts"
        );
        assert!(
            md.contains("| ran | source (adapted 272.8 px, source 140.5 px) |"),
            "border reference column: {md}"
        );
        assert!(md.contains("| synth | 1.2 |") || md.contains("| synth | 1.3 |"));
        assert!(md.contains("1 min 15 s"));
        let summary = summary_table(&report);
        assert_eq!(summary.lines().count(), 5, "{summary}");
        assert!(summary.contains("5.0 / 10.0 / 15.0"));
    }
}
