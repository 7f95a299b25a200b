//! The demo's `report.json` (every measured number of the run) and its `report.md` rendering:
//! Table I per target, the stage-1 gate decisions, pseudo-labels accepted per iteration and the
//! timing of every phase.

use adacrop_train::adapt::{GateDecision, LabelCounts};
use adacrop_train::metrics::KEYPOINT_LABELS;
use serde::{Deserialize, Deserializer, Serialize};

use crate::plan::Plan;

/// Format tag of the demo's `report.json`.
pub const DEMO_REPORT_FORMAT: &str = "adacrop-demo-report/1";

/// The source model as trained by the demo.
#[derive(Debug, Clone, Serialize, Deserialize)]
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
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IterationDigest {
    /// 1-based iteration.
    pub iteration: usize,
    /// Counts as logged by `adapt`.
    pub counts: LabelCounts,
}

/// One adaptation method on one target.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MethodResult {
    /// `geometric`, `entropy` or `oracle`.
    pub method: String,
    /// Its run folder, relative to the demo folder.
    pub run: String,
    /// Mean L1 per keypoint on the target's val split after adaptation, px (`adacrop eval`).
    pub after_l1_px: [f64; 3],
    /// Median L1 per keypoint after adaptation, px (robust to a few far-off intercepts).
    pub after_median_l1_px: [f64; 3],
    /// `after / before` per keypoint (NaN, written as `null`, where `before` is 0).
    #[serde(deserialize_with = "triple_null_as_nan")]
    pub ratio: [f64; 3],
    /// The stage-1 gate on the source model (`null` where it does not apply, e.g. `oracle`).
    pub gate: Option<GateDecision>,
    /// Stage 1 status: `ran` or why it was skipped.
    pub stage1: Option<String>,
    /// Stage-1 mean VP disparity of the last step's batch, px (when it ran).
    pub stage1_final_disparity_px: Option<f64>,
    /// With `stage1.border_reference = best_fit`: the border reference stage 1 continued with
    /// and each candidate's worst evidence ratio (e.g. `adapted (adapted worst signal x0.84,
    /// source worst signal x3.56)`), or with another keep rule its median prior misfit.
    pub border_reference: Option<String>,
    /// Pseudo-labels per stage-2 iteration.
    pub iterations: Vec<IterationDigest>,
    /// Why stage 2 stopped early, if it did.
    pub stopped: Option<String>,
    /// Seconds of the `adapt` call.
    pub seconds: f64,
}

/// One target field.
#[derive(Debug, Clone, Serialize, Deserialize)]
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
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Timing {
    /// What ran.
    pub phase: String,
    /// Seconds.
    pub seconds: f64,
}

/// `report.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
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
    /// Whether `geometric` lowered the mean (over the three keypoints) L1 on every target
    /// (`cargo xtask seeds` counts the seeds where it did). A mean can fall while one keypoint
    /// gets worse: the per-keypoint verdict is `geometric_improves_every_keypoint`.
    pub geometric_improves_every_target: bool,
    /// Whether `geometric` lowered the mean L1 of every keypoint of every target.
    pub geometric_improves_every_keypoint: bool,
    /// Every keypoint of every target whose mean L1 `geometric` did not lower, in target order
    /// (empty when `geometric_improves_every_keypoint`).
    pub geometric_not_improved: Vec<KeypointChange>,
    /// Every phase, in order.
    pub timings: Vec<Timing>,
    /// Wall time of the whole demo, seconds.
    pub total_seconds: f64,
}

/// A number serde_json wrote as `null` (it has no NaN) read back as NaN.
fn null_as_nan<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// [`null_as_nan`] for each keypoint.
fn triple_null_as_nan<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 3], D::Error> {
    Ok(<[Option<f64>; 3]>::deserialize(d)?.map(|x| x.unwrap_or(f64::NAN)))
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

/// Short keypoint names, in table order (VP, left, right).
pub const KEYPOINT_SHORT: [&str; 3] = ["VP", "left", "right"];

/// How one keypoint's mean L1 on one target changed under one method.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeypointChange {
    /// The target's domain.
    pub target: String,
    /// `VP`, `left` or `right` ([`KEYPOINT_SHORT`]).
    pub keypoint: String,
    /// Mean L1 before adaptation, px.
    pub before_px: f64,
    /// Mean L1 after adaptation, px.
    pub after_px: f64,
    /// `after / before` (NaN, written as `null`, where `before` is 0).
    #[serde(deserialize_with = "null_as_nan")]
    pub ratio: f64,
}

impl KeypointChange {
    /// Whether the error fell.
    pub fn improved(&self) -> bool {
        self.after_px < self.before_px
    }

    /// Whether the error rose.
    pub fn worse(&self) -> bool {
        self.after_px > self.before_px
    }

    /// `x0.32`, or `x-` where the ratio is undefined.
    fn factor(&self) -> String {
        if self.ratio.is_finite() {
            format!("x{:.2}", self.ratio)
        } else {
            "x-".into()
        }
    }

    /// `VP 37.1 -> 12.0 px (x0.32)`, with `, worse` or `, unchanged` in the brackets when the
    /// error did not fall.
    pub fn describe(&self) -> String {
        let tag = if self.improved() {
            ""
        } else if self.worse() {
            ", worse"
        } else {
            ", unchanged"
        };
        format!(
            "{} {:.1} -> {:.1} px ({}{tag})",
            self.keypoint,
            self.before_px,
            self.after_px,
            self.factor()
        )
    }
}

/// The change of each keypoint (VP, left, right) of `target` under `method`, if it ran.
pub fn keypoint_changes(target: &TargetResult, method: &str) -> Option<[KeypointChange; 3]> {
    let m = target.method(method)?;
    let r = ratio(&m.after_l1_px, &target.before_l1_px);
    Some([0, 1, 2].map(|k| KeypointChange {
        target: target.domain.clone(),
        keypoint: KEYPOINT_SHORT[k].to_string(),
        before_px: target.before_l1_px[k],
        after_px: m.after_l1_px[k],
        ratio: r[k],
    }))
}

/// Every keypoint of every target whose mean L1 `method` did not lower, in target order.
/// A target `method` did not run on contributes nothing here; [`improves_every_keypoint`]
/// refuses it.
pub fn not_improved(targets: &[TargetResult], method: &str) -> Vec<KeypointChange> {
    targets
        .iter()
        .filter_map(|t| keypoint_changes(t, method))
        .flat_map(|changes| changes.into_iter().filter(|c| !c.improved()))
        .collect()
}

/// Whether `method` ran on every target (at least one) and lowered the mean L1 of each of its
/// three keypoints.
pub fn improves_every_keypoint(targets: &[TargetResult], method: &str) -> bool {
    !targets.is_empty()
        && targets.iter().all(|t| {
            keypoint_changes(t, method).is_some_and(|c| c.iter().all(KeypointChange::improved))
        })
}

/// One line per target: `late-green-corn: VP 37.1 -> 12.0 px (x0.32), left 28.9 -> 49.0 px
/// (x1.70, worse), right ...`, or that `method` did not run there.
pub fn keypoint_lines(targets: &[TargetResult], method: &str) -> Vec<String> {
    targets
        .iter()
        .map(|t| match keypoint_changes(t, method) {
            Some(changes) => format!(
                "{}: {}",
                t.domain,
                changes
                    .iter()
                    .map(KeypointChange::describe)
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            None => format!("{}: {method} did not run", t.domain),
        })
        .collect()
}

/// `yes`, or `no (late-green-corn left x1.70, orchard right x1.03)`: whether `method` lowered
/// the mean L1 of every keypoint of every target, and where it did not.
pub fn keypoint_verdict(targets: &[TargetResult], method: &str) -> String {
    if improves_every_keypoint(targets, method) {
        return "yes".into();
    }
    let mut reasons: Vec<String> = targets
        .iter()
        .filter(|t| t.method(method).is_none())
        .map(|t| format!("{} not run", t.domain))
        .collect();
    reasons.extend(not_improved(targets, method).iter().map(|c| {
        let unchanged = if c.worse() { "" } else { " unchanged" };
        format!("{} {} {}{unchanged}", c.target, c.keypoint, c.factor())
    }));
    if targets.is_empty() {
        reasons.push("no target".into());
    }
    format!("no ({})", reasons.join(", "))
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
        p.sizes.source_frames,
        p.sizes.source_val,
        p.sizes.target_adapt,
        p.sizes.target_val,
        p.sizes.epochs,
        p.sizes.stage1_steps,
        p.sizes.stage1_batch_pairs,
        p.sizes.stage2_iterations,
        p.sizes.stage2_epochs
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
         Lower is better; the last row is after / before for the shipped method (`geometric`: the paper's method with the additions of `configs/adapt.json`).\n\n",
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
    s.push_str("Per keypoint, before -> after the shipped method (`geometric`), mean L1:\n\n");
    for line in keypoint_lines(&r.targets, "geometric") {
        s.push_str(&format!("- {line}\n"));
    }
    s.push_str(&format!(
        "\nEvery keypoint of every target improved under the shipped method: **{}**.\n\n",
        keypoint_verdict(&r.targets, "geometric")
    ));
    s.push_str(&median_table(r));

    s.push_str("## Stage-1 gate (source model's left/right VP disparity)\n\n");
    s.push_str(
        "Border reference: whose border points stage 1's tethers held (`stage1.border_reference = \
         best_fit`), chosen by the label-free evidence: the candidate whose worst veto signal \
         changed least against the model stage 1 started from (`stage2.keep = evidence`; the \
         median prior misfit with another keep rule).\n\n",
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
    let iterations = p.sizes.stage2_iterations;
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
    s.push_str("geometric per keypoint, before -> after (mean L1):\n");
    for line in keypoint_lines(&r.targets, "geometric") {
        s.push_str(&format!("  {line}\n"));
    }
    s.push_str(&format!(
        "every keypoint of every target improved (geometric): {}; total {}\n",
        keypoint_verdict(&r.targets, "geometric"),
        fmt_duration(r.total_seconds)
    ));
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::{Plan, Preset};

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

    fn report(targets: Vec<TargetResult>) -> DemoReport {
        DemoReport {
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
            geometric_improves_every_target: improves_every_target(&targets, "geometric"),
            geometric_improves_every_keypoint: improves_every_keypoint(&targets, "geometric"),
            geometric_not_improved: not_improved(&targets, "geometric"),
            targets,
            timings: vec![Timing {
                phase: "synth".into(),
                seconds: 1.25,
            }],
            total_seconds: 75.0,
        }
    }

    #[test]
    fn mean_flag_and_markdown_tables() {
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
        let report = report(vec![better, worse]);
        assert!(!report.geometric_improves_every_target);
        let md = markdown(&report);
        assert!(md.contains("| Source model, before adaptation | 10.00 | 20.00 | 30.00 | 20.00 |"));
        assert!(md.contains("| AdaCropFollow (geometric prior) | 5.00 | 10.00 | 15.00 | 10.00 |"));
        assert!(md.contains("| after / before (geometric) | 0.50 | 0.50 | 0.50 | 0.50 |"));
        assert!(
            md.contains(
                "- late-brown-corn: VP 10.0 -> 5.0 px (x0.50), left 20.0 -> 10.0 px (x0.50), \
                 right 30.0 -> 15.0 px (x0.50)\n"
            ),
            "{md}"
        );
        assert!(md.contains(
            "- orchard: VP 10.0 -> 10.0 px (x1.00, unchanged), left 20.0 -> 20.0 px (x1.00, \
             unchanged), right 30.0 -> 31.0 px (x1.03, worse)\n"
        ));
        assert!(
            md.contains(
                "Every keypoint of every target improved under the shipped method: **no (orchard \
                 VP x1.00 unchanged, orchard left x1.00 unchanged, orchard right x1.03)**."
            ),
            "{md}"
        );
        assert!(!md.contains("lowers the mean L1"), "no mean verdict: {md}");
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
    }

    /// A mean that falls while one keypoint gets worse: the mean flag says yes, the
    /// per-keypoint verdict names the keypoint and its factor, in the report and on stdout.
    #[test]
    fn a_lower_mean_does_not_hide_a_worse_keypoint() -> Result<(), serde_json::Error> {
        let green = target("late-green-corn", [37.1, 28.9, 40.0], [12.0, 49.0, 20.0]);
        let brown = target("late-brown-corn", [100.0, 50.0, 40.0], [20.0, 25.0, 60.0]);
        let targets = vec![green, brown];
        // Means: 35.33 -> 27.0 and 63.33 -> 35.0, both lower.
        assert!(improves_every_target(&targets, "geometric"));
        assert!(!improves_every_keypoint(&targets, "geometric"));
        let worse: Vec<(String, String)> = not_improved(&targets, "geometric")
            .into_iter()
            .map(|c| (c.target, c.keypoint))
            .collect();
        assert_eq!(
            worse,
            [
                ("late-green-corn".to_string(), "left".to_string()),
                ("late-brown-corn".to_string(), "right".to_string())
            ]
        );
        let lines = keypoint_lines(&targets, "geometric");
        assert_eq!(
            lines,
            [
                "late-green-corn: VP 37.1 -> 12.0 px (x0.32), left 28.9 -> 49.0 px (x1.70, \
                 worse), right 40.0 -> 20.0 px (x0.50)",
                "late-brown-corn: VP 100.0 -> 20.0 px (x0.20), left 50.0 -> 25.0 px (x0.50), \
                 right 40.0 -> 60.0 px (x1.50, worse)"
            ]
        );
        let verdict = "no (late-green-corn left x1.70, late-brown-corn right x1.50)";
        assert_eq!(keypoint_verdict(&targets, "geometric"), verdict);

        let report = report(targets);
        assert!(report.geometric_improves_every_target);
        assert!(!report.geometric_improves_every_keypoint);
        assert_eq!(report.geometric_not_improved.len(), 2);
        let md = markdown(&report);
        assert!(md.contains(&format!("- {}\n", lines[0])), "{md}");
        assert!(md.contains(&format!("- {}\n", lines[1])), "{md}");
        assert!(md.contains(&format!("under the shipped method: **{verdict}**.")));
        let summary = summary_table(&report);
        // Title, column header, two targets, the per-keypoint header, two per-keypoint lines and
        // the verdict.
        assert_eq!(summary.lines().count(), 8, "{summary}");
        assert!(summary.contains("12.0 / 49.0 / 20.0"), "{summary}");
        assert!(summary.contains(&format!("  {}\n", lines[0])), "{summary}");
        assert!(summary.contains(&format!("  {}\n", lines[1])), "{summary}");
        assert!(
            summary.contains(&format!(
                "every keypoint of every target improved (geometric): {verdict}; total 1 min 15 s"
            )),
            "{summary}"
        );
        let json = serde_json::to_value(&report)?;
        assert_eq!(json["geometric_improves_every_target"], true);
        assert_eq!(json["geometric_improves_every_keypoint"], false);
        assert_eq!(json["geometric_not_improved"][0]["keypoint"], "left");
        assert_eq!(json["geometric_not_improved"][1]["ratio"], 1.5);
        Ok(())
    }

    #[test]
    fn every_keypoint_improved_is_yes_and_a_missing_method_is_named() {
        let targets = vec![
            target("late-green-corn", [10.0, 20.0, 30.0], [9.0, 19.0, 29.0]),
            target("orchard", [10.0, 20.0, 30.0], [1.0, 2.0, 3.0]),
        ];
        assert!(improves_every_keypoint(&targets, "geometric"));
        assert!(not_improved(&targets, "geometric").is_empty());
        assert_eq!(keypoint_verdict(&targets, "geometric"), "yes");
        let summary = summary_table(&report(targets.clone()));
        assert!(
            summary.contains("improved (geometric): yes; total"),
            "{summary}"
        );
        // A method that did not run on a target is no success there.
        let mut missing = targets;
        missing[1].methods.clear();
        assert!(!improves_every_keypoint(&missing, "geometric"));
        assert_eq!(
            keypoint_verdict(&missing, "geometric"),
            "no (orchard not run)"
        );
        assert_eq!(
            keypoint_lines(&missing, "geometric")[1],
            "orchard: geometric did not run"
        );
        assert!(!improves_every_keypoint(&[], "geometric"));
        assert_eq!(keypoint_verdict(&[], "geometric"), "no (no target)");
        // An undefined ratio (a perfect source model) prints as x-.
        let perfect = target("early-corn", [0.0, 20.0, 30.0], [1.0, 2.0, 3.0]);
        assert_eq!(
            keypoint_verdict(std::slice::from_ref(&perfect), "geometric"),
            "no (early-corn VP x-)"
        );
    }

    /// `report.json` reads back into the same report, a NaN ratio (written as `null`) included.
    #[test]
    fn report_json_reads_back() -> Result<(), serde_json::Error> {
        let perfect = target("early-corn", [0.0, 20.0, 30.0], [1.0, 2.0, 3.0]);
        let report = report(vec![
            perfect,
            target("orchard", [10.0, 20.0, 30.0], [10.0, 20.0, 31.0]),
        ]);
        assert!(report.targets[0].methods[0].ratio[0].is_nan());
        let json = serde_json::to_string_pretty(&report)?;
        assert!(json.contains("null"), "NaN is written as null");
        let back: DemoReport = serde_json::from_str(&json)?;
        assert!(back.targets[0].methods[0].ratio[0].is_nan());
        assert!(back.geometric_not_improved[0].ratio.is_nan());
        let names = |r: &DemoReport| -> Vec<(String, String)> {
            r.geometric_not_improved
                .iter()
                .map(|c| (c.target.clone(), c.keypoint.clone()))
                .collect()
        };
        assert_eq!(names(&back), names(&report));
        assert_eq!(back.plan, report.plan);
        // serde_json reads a float back to within an ulp.
        let (a, b) = (&back.targets[1].methods[0], &report.targets[1].methods[0]);
        for k in 0..3 {
            assert!((a.after_median_l1_px[k] - b.after_median_l1_px[k]).abs() < 1e-12);
        }
        assert_eq!(a.iterations[0].counts, b.iterations[0].counts);
        Ok(())
    }
}
