//! `cargo xtask fields`: adapt one early-corn source model to many randomly drawn target fields
//! (`adacrop synth --domain random`) with every adaptation method, and summarise the after /
//! before ratio of each method and keypoint over the fields (median, worst, fraction of fields
//! made more than 10 % worse), so that adaptation is judged on a distribution of fields rather
//! than on three hand-made ones; `fields.png` plots before against after per field. Resumable:
//! finished runs are skipped.

use std::collections::BTreeMap;
use std::ffi::OsString;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use adacrop_plot::{ScatterPanel, ScatterSeries};
use adacrop_train::SourceTrainConfig;
use adacrop_train::adapt::{AdaptConfig, AdaptReport, EvalPoint, KeptStep};
use adacrop_train::runlog::TrainLog;
use anyhow::{Context, bail, ensure};
use serde::{Deserialize, Serialize};

/// Format tag of `summary.json`.
pub const SUMMARY_FORMAT: &str = "adacrop-fields-summary/1";
/// Format tag of the sweep's `fields.json` (what the folder was started with).
pub const PLAN_FORMAT: &str = "adacrop-fields-plan/1";
/// A field counts as made worse by a method when its after / before ratio exceeds this.
pub const WORSE_RATIO: f64 = 1.1;
/// Seed of the source dataset, of source training and of every adaptation (the demo's seed 1).
pub const SEED: u64 = 1;
/// The keypoints, in the order of every `[f64; 3]`.
pub const KEYPOINTS: [&str; 3] = ["VP", "left", "right"];

/// Dataset, training and adaptation sizes (the demo's, [`adacrop_demo::Preset::sizes`]).
pub use adacrop_demo::Sizes;

/// Which sizes the sweep uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The end-to-end test's sizes (hidden `--tiny`).
    Tiny,
    /// The demo's `--quick` sizes.
    Quick,
    /// The demo's default sizes.
    Default,
}

impl Preset {
    /// Stable name.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Tiny => "tiny",
            Preset::Quick => "quick",
            Preset::Default => "default",
        }
    }

    /// The sizes of this preset: the demo's for `quick` and `default`.
    pub fn sizes(self) -> Sizes {
        match self {
            Preset::Default => adacrop_demo::Preset::Default.sizes(),
            Preset::Quick => adacrop_demo::Preset::Quick.sizes(),
            Preset::Tiny => Sizes {
                source_frames: 24,
                source_val: 8,
                target_adapt: 6,
                target_val: 4,
                supersample: 1,
                epochs: 2,
                stage1_steps: 2,
                stage1_batch_pairs: 4,
                stage2_iterations: 1,
                stage2_epochs: 1,
            },
        }
    }
}

/// One adaptation method of the sweep: its name, the shipped config it starts from and the
/// `adacrop adapt --method` it runs with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MethodSpec {
    /// Name in the summary and run folder name.
    pub name: &'static str,
    /// Config file under `configs/`.
    pub config: &'static str,
    /// `--method`.
    pub method: &'static str,
}

/// The methods, in the summary's order. `none` (the source model) is each field's `before`.
pub const METHODS: [MethodSpec; 4] = [
    MethodSpec {
        name: "paper",
        config: "adapt-paper.json",
        method: "geometric",
    },
    MethodSpec {
        name: "geometric",
        config: "adapt.json",
        method: "geometric",
    },
    MethodSpec {
        name: "entropy",
        config: "adapt.json",
        method: "entropy",
    },
    MethodSpec {
        name: "oracle",
        config: "adapt.json",
        method: "oracle",
    },
];

/// Parsed `cargo xtask fields` options.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldsOptions {
    /// First seed of `--seeds A..B`.
    pub first: u64,
    /// Last seed of `--seeds A..B` (inclusive).
    pub last: u64,
    /// How many seeds of the range are run (from `first` on).
    pub count: usize,
    /// Sizes.
    pub preset: Preset,
    /// Output folder (relative paths are taken from the workspace root).
    pub out: PathBuf,
    /// An existing source run to adapt instead of training one.
    pub source: Option<PathBuf>,
    /// The methods run, in [`METHODS`] order (`--methods`; all by default).
    pub methods: Vec<MethodSpec>,
    /// Capture the output of `adacrop` (shown only when a command fails) instead of passing it
    /// through; the tests set it.
    pub quiet: bool,
    /// The command line, for the summary.
    pub command: String,
}

impl FieldsOptions {
    /// The field seeds run, in order.
    pub fn seeds(&self) -> Vec<u64> {
        (self.first..=self.last).take(self.count).collect()
    }
}

const USAGE: &str = "--seeds A..B, --count C, --quick, --out DIR, --source RUN, --methods paper,geometric,entropy,oracle";

/// Parse `--seeds A..B [--count C] [--quick] [--out DIR] [--source RUN] [--methods M,..]` (and
/// the hidden `--tiny`).
pub fn parse_args(args: &[String]) -> anyhow::Result<FieldsOptions> {
    let mut range = None;
    let mut count = None;
    let mut preset = Preset::Default;
    let mut out = None;
    let mut source = None;
    let mut methods: Vec<MethodSpec> = METHODS.to_vec();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--quick" => preset = Preset::Quick,
            "--tiny" => preset = Preset::Tiny,
            "--seeds" => {
                let v = it
                    .next()
                    .context("--seeds needs a range, e.g. --seeds 1..20")?;
                range = Some(parse_range(v)?);
            }
            "--count" => {
                let v = it
                    .next()
                    .context("--count needs a number, e.g. --count 20")?;
                let c: usize = v
                    .parse()
                    .with_context(|| format!("--count: `{v}` is not a number"))?;
                ensure!(c >= 1, "--count must be at least 1");
                count = Some(c);
            }
            "--out" => out = Some(PathBuf::from(it.next().context("--out needs a folder")?)),
            "--source" => {
                source = Some(PathBuf::from(
                    it.next()
                        .context("--source needs a train-source run folder")?,
                ));
            }
            "--methods" => {
                let v = it
                    .next()
                    .context("--methods needs a list, e.g. --methods geometric,entropy")?;
                methods = parse_methods(v)?;
            }
            other => bail!("fields: unknown argument `{other}` ({USAGE})"),
        }
    }
    let (first, last) = range.context("fields: --seeds A..B is required, e.g. --seeds 1..20")?;
    let available = usize::try_from(last - first)
        .ok()
        .and_then(|n| n.checked_add(1))
        .context("--seeds: the range is too large")?;
    let count = count.unwrap_or(available);
    ensure!(
        count <= available,
        "--count {count}: the range {first}..{last} holds only {available} seed(s)"
    );
    let out = out.unwrap_or_else(|| {
        let suffix = match preset {
            Preset::Default => String::new(),
            p => format!("-{}", p.name()),
        };
        PathBuf::from(format!("runs/fields-{first}-{last}{suffix}"))
    });
    let mut command = String::from("cargo xtask fields");
    for a in args {
        command.push(' ');
        command.push_str(a);
    }
    Ok(FieldsOptions {
        first,
        last,
        count,
        preset,
        out,
        source,
        methods,
        quiet: false,
        command,
    })
}

/// Parse `--methods a,b,..`: names of [`METHODS`], each at most once; returned in
/// [`METHODS`] order, so summaries of one sweep list them alike.
fn parse_methods(v: &str) -> anyhow::Result<Vec<MethodSpec>> {
    let names: Vec<&str> = v.split(',').map(str::trim).collect();
    for name in &names {
        ensure!(
            METHODS.iter().any(|m| m.name == *name),
            "--methods: unknown method `{name}` (one of {})",
            METHODS.map(|m| m.name).join(", ")
        );
    }
    for (i, name) in names.iter().enumerate() {
        ensure!(
            !names[..i].contains(name),
            "--methods: `{name}` is named twice"
        );
    }
    Ok(METHODS
        .iter()
        .filter(|m| names.contains(&m.name))
        .copied()
        .collect())
}

/// Parse `A..B` (inclusive, `A <= B`).
fn parse_range(v: &str) -> anyhow::Result<(u64, u64)> {
    let (a, b) = v
        .split_once("..")
        .with_context(|| format!("--seeds `{v}`: expected a range A..B, e.g. 1..20"))?;
    let seed = |s: &str| {
        s.trim()
            .parse::<u64>()
            .with_context(|| format!("--seeds `{v}`: `{s}` is not a seed"))
    };
    let (a, b) = (seed(a)?, seed(b)?);
    ensure!(
        a <= b,
        "--seeds {v}: the range is empty (its first seed {a} is above its last {b})"
    );
    Ok((a, b))
}

/// `fields.json`: what a sweep folder was started with; a later run into the same folder must
/// use the same, so that no summary mixes runs of different sizes or sources.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepPlan {
    /// Always [`PLAN_FORMAT`].
    pub format: String,
    /// The preset.
    pub preset: Preset,
    /// Its sizes.
    pub sizes: Sizes,
    /// `--source` (absolute), or `None` when the sweep trains its own (`source/run`).
    pub source: Option<PathBuf>,
}

/// The head of a domain file (the fields the summary reads; the rest is ignored).
#[derive(Debug, Clone, Deserialize)]
struct DomainHead {
    name: String,
    #[serde(default)]
    description: String,
    plant: PlantHead,
}

/// The `plant` of a domain file: its `kind` (`corn`, `tree`, `marker`).
#[derive(Debug, Clone, Deserialize)]
struct PlantHead {
    kind: String,
}

/// The drawn kind of a field: the word after `random field N: ` in the description of a random
/// draw (`corn`, `orchard`), else the domain's plant kind.
pub fn field_kind(description: &str, plant_kind: &str) -> String {
    description
        .strip_prefix("random field ")
        .and_then(|rest| rest.split_once(": "))
        .and_then(|(_, rest)| rest.split(',').next())
        .map(str::trim)
        .filter(|k| !k.is_empty() && !k.contains(' '))
        .unwrap_or(plant_kind)
        .to_string()
}

/// The result of one method on one field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodResult {
    /// Method name ([`METHODS`]).
    pub method: String,
    /// The step whose weights the run kept (its `kept.step`, or its last eval point).
    pub kept_step: String,
    /// Mean L1 per keypoint (VP, left, right) on the field's val split at the kept step, px.
    pub after_l1_px: [f64; 3],
    /// `after_l1_px / before_l1_px` per keypoint.
    pub ratio: [f64; 3],
    /// Per keypoint, the lowest after / before among the run's eval points (`before`, 1,
    /// included): what a choice among the steps it computed could reach with the labels
    /// ([`best_step_ratio`]). `None` in a summary written before it was recorded.
    #[serde(default)]
    pub best_step_ratio: Option<[f64; 3]>,
}

/// One field of the sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldResult {
    /// `adacrop synth --domain random --seed`.
    pub seed: u64,
    /// The drawn domain's name.
    pub name: String,
    /// The drawn kind ([`field_kind`]: `corn` or `orchard` for a random draw).
    pub kind: String,
    /// The drawn domain's description.
    pub description: String,
    /// The source model's mean L1 per keypoint on the field's val split (method `none`), px.
    pub before_l1_px: [f64; 3],
    /// Seconds spent on the field (its synth and its adaptation runs, as recorded when they ran).
    pub seconds: f64,
    /// One entry per method, in [`METHODS`] order.
    pub methods: Vec<MethodResult>,
}

/// The aggregate of one method over the fields, per keypoint (VP, left, right).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodAggregate {
    /// Method name.
    pub method: String,
    /// Median after / before ratio.
    pub median_ratio: [f64; 3],
    /// Largest after / before ratio.
    pub worst_ratio: [f64; 3],
    /// The field seed of the largest ratio.
    pub worst_seed: [u64; 3],
    /// Fields whose ratio exceeds [`WORSE_RATIO`].
    pub fields_worse: [usize; 3],
    /// `fields_worse` / number of fields.
    pub fraction_worse: [f64; 3],
}

/// The source model of the sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceInfo {
    /// The source run folder adapted.
    pub run: PathBuf,
    /// Whether the sweep trained it (`false`: `--source`).
    pub trained_by_sweep: bool,
    /// Seconds its synth and training took (0 with `--source`).
    pub seconds: f64,
}

/// `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Always [`SUMMARY_FORMAT`].
    pub format: String,
    /// The command line.
    pub command: String,
    /// The preset.
    pub preset: Preset,
    /// Its sizes.
    pub sizes: Sizes,
    /// `--seeds A..B`: `[A, B]`.
    pub seed_range: [u64; 2],
    /// Fields run.
    pub count: usize,
    /// The source model.
    pub source: SourceInfo,
    /// The methods, in order; `none` is not among them: it is each field's `before_l1_px`.
    pub methods: Vec<String>,
    /// The ratio over which a field counts as made worse.
    pub worse_ratio: f64,
    /// Per field.
    pub fields: Vec<FieldResult>,
    /// Per method.
    pub aggregate: Vec<MethodAggregate>,
    /// Wall time of this invocation, seconds.
    pub wall_seconds: f64,
}

/// After / before per keypoint.
pub fn ratios(after: [f64; 3], before: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| after[i] / before[i])
}

/// Median (the mean of the two middle values for an even count); `None` when empty.
pub fn median(values: &[f64]) -> Option<f64> {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(v[n / 2]),
        _ => Some((v[n / 2 - 1] + v[n / 2]) / 2.0),
    }
}

/// The largest value and its index; `None` when empty.
pub fn worst(values: &[f64]) -> Option<(usize, f64)> {
    values
        .iter()
        .copied()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(&b.1))
}

/// How many values exceed `threshold`, and their fraction of all (0 when empty).
pub fn fraction_worse(values: &[f64], threshold: f64) -> (usize, f64) {
    let n = values.iter().filter(|&&r| r > threshold).count();
    let fraction = if values.is_empty() {
        0.0
    } else {
        n as f64 / values.len() as f64
    };
    (n, fraction)
}

/// The aggregate of every method over `fields` (each field must hold every method, in order).
pub fn aggregate(fields: &[FieldResult], methods: &[&str]) -> anyhow::Result<Vec<MethodAggregate>> {
    ensure!(!fields.is_empty(), "no field to summarise");
    methods
        .iter()
        .enumerate()
        .map(|(j, &method)| {
            let mut per_kp: [Vec<f64>; 3] = Default::default();
            for f in fields {
                let m = f
                    .methods
                    .get(j)
                    .filter(|m| m.method == method)
                    .with_context(|| format!("field {}: no result of `{method}`", f.seed))?;
                for (k, values) in per_kp.iter_mut().enumerate() {
                    values.push(m.ratio[k]);
                }
            }
            let mut agg = MethodAggregate {
                method: method.to_string(),
                median_ratio: [0.0; 3],
                worst_ratio: [0.0; 3],
                worst_seed: [0; 3],
                fields_worse: [0; 3],
                fraction_worse: [0.0; 3],
            };
            for (k, values) in per_kp.iter().enumerate() {
                agg.median_ratio[k] = median(values).unwrap_or(f64::NAN);
                let (at, w) = worst(values).unwrap_or((0, f64::NAN));
                agg.worst_ratio[k] = w;
                agg.worst_seed[k] = fields[at].seed;
                (agg.fields_worse[k], agg.fraction_worse[k]) = fraction_worse(values, WORSE_RATIO);
            }
            Ok(agg)
        })
        .collect()
}

/// The field's before (the `before` eval point), the kept step and its eval point, from an
/// adaptation report's `eval` points and `kept` step. The kept step is `kept.step`, or the last
/// eval point when `kept` is missing.
pub fn before_after(
    eval: &[EvalPoint],
    kept: Option<&KeptStep>,
) -> anyhow::Result<([f64; 3], String, [f64; 3])> {
    let point = |name: &str| eval.iter().find(|p| p.after == name).map(|p| p.mean_l1_px);
    let before = point("before").context("the report has no `before` eval point")?;
    let step = match kept {
        Some(k) => k.step.clone(),
        None => eval
            .last()
            .map(|p| p.after.clone())
            .context("the report has no eval point")?,
    };
    let after = point(&step)
        .with_context(|| format!("the report has no eval point of the kept `{step}`"))?;
    Ok((before, step, after))
}

/// Per keypoint, the lowest after / before over `eval`'s points (the source model's `before`,
/// ratio 1, among them): the best that a choice among the steps a run computed could keep for
/// that keypoint, picked by the labels, so out of reach of a label-free rule. The gap between
/// it and the kept ratio is what the choice of step loses; a best ratio near 1 means that no
/// step improved the keypoint.
pub fn best_step_ratio(eval: &[EvalPoint], before: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|k| {
        eval.iter()
            .map(|p| p.mean_l1_px[k] / before[k])
            .filter(|r| r.is_finite())
            .fold(1.0, f64::min)
    })
}

/// Seconds as `12.3 s` or `4 min 05 s`.
pub fn duration(seconds: f64) -> String {
    if seconds < 60.0 {
        format!("{seconds:.1} s")
    } else {
        let s = seconds.round() as u64;
        if s < 3600 {
            format!("{} min {:02} s", s / 60, s % 60)
        } else {
            format!("{} h {:02} min", s / 3600, (s % 3600) / 60)
        }
    }
}

/// `1 field`, `2 fields`.
fn fields_count(n: usize) -> String {
    format!("{n} field{}", if n == 1 { "" } else { "s" })
}

fn triple(v: [f64; 3], digits: usize) -> String {
    v.map(|x| format!("{x:.digits$}")).join(" / ")
}

/// `summary.md`.
pub fn markdown(s: &Summary) -> String {
    let mut md = String::new();
    let z = &s.sizes;
    let seeds = s.fields.iter().map(|f| f.seed).collect::<Vec<_>>();
    let (first, last) = (
        seeds.first().copied().unwrap_or(s.seed_range[0]),
        seeds.last().copied().unwrap_or(s.seed_range[1]),
    );
    let _ = writeln!(
        md,
        "# Adaptation over random fields: seeds {first}..{last} ({}, preset `{}`)\n",
        fields_count(s.count),
        s.preset.name()
    );
    let _ = writeln!(md, "Command: `{}`\n", s.command);
    let source = if s.source.trained_by_sweep {
        format!(
            "early-corn, {} frames ({} val), {} epochs, seed {SEED}, trained by the sweep ({})",
            z.source_frames,
            z.source_val,
            z.epochs,
            duration(s.source.seconds)
        )
    } else {
        "an existing run (`--source`)".to_string()
    };
    let _ = writeln!(
        md,
        "- Source model: {source}: `{}`.",
        s.source.run.display()
    );
    let _ = writeln!(
        md,
        "- Each field: `adacrop synth --domain random --seed N` (the first {} seed(s) of the \
         range {}..{}), {} adapt pairs + {} labelled val frames (supersampling {}); stage 1 {} \
         step(s) x {} pairs, stage 2 {} iteration(s) x {} epoch(s), seed {SEED}.",
        s.count,
        s.seed_range[0],
        s.seed_range[1],
        z.target_adapt,
        z.target_val,
        z.supersample,
        z.stage1_steps,
        z.stage1_batch_pairs,
        z.stage2_iterations,
        z.stage2_epochs
    );
    let field_seconds: Vec<f64> = s.fields.iter().map(|f| f.seconds).collect();
    let total: f64 = field_seconds.iter().sum();
    let _ = writeln!(
        md,
        "- Wall time of this invocation: {}. Per field (its synth and four adaptation runs, as \
         recorded when they ran): median {}, min {}, max {}; {} for all fields.",
        duration(s.wall_seconds),
        duration(median(&field_seconds).unwrap_or(0.0)),
        duration(field_seconds.iter().copied().fold(f64::INFINITY, f64::min)),
        duration(field_seconds.iter().copied().fold(0.0, f64::max)),
        duration(total)
    );
    let _ = writeln!(
        md,
        "\nAfter / before: mean L1 on each field's val split after adaptation (the eval point of \
         the step whose weights the run kept) over the source model's (`before`). Below 1 is \
         better. `none` is the source model itself: its figure is the `before` column, its ratio \
         1 by definition. `paper` is `configs/adapt-paper.json` (the paper's method with every \
         addition off), `geometric` `configs/adapt.json`, `entropy` and `oracle` the same config \
         with `--method entropy` / `--method oracle`.\n"
    );
    let _ = writeln!(
        md,
        "| Method | Keypoint | median after/before | worst (field) | fields > {WORSE_RATIO} |"
    );
    let _ = writeln!(md, "|---|---|---:|---:|---:|");
    for a in &s.aggregate {
        for (k, kp) in KEYPOINTS.iter().enumerate() {
            let _ = writeln!(
                md,
                "| {} | {kp} | {:.2} | {:.2} ({}) | {} of {} ({:.0} %) |",
                a.method,
                a.median_ratio[k],
                a.worst_ratio[k],
                a.worst_seed[k],
                a.fields_worse[k],
                s.fields.len(),
                100.0 * a.fraction_worse[k]
            );
        }
    }
    let _ = writeln!(
        md,
        "\nPer field: before mean L1 px (VP / left / right) and after / before per method (VP / \
         left / right).\n"
    );
    let _ = write!(md, "| Field | Kind | Before VP / left / right (px) |");
    for m in &s.methods {
        let _ = write!(md, " {m} |");
    }
    let _ = writeln!(md, " time |");
    let _ = write!(md, "|---:|---|---:|");
    for _ in &s.methods {
        let _ = write!(md, "---:|");
    }
    let _ = writeln!(md, "---:|");
    for f in &s.fields {
        let _ = write!(
            md,
            "| {} | {} | {} |",
            f.seed,
            f.kind,
            triple(f.before_l1_px, 1)
        );
        for m in &f.methods {
            let _ = write!(md, " {} |", triple(m.ratio, 2));
        }
        let _ = writeln!(md, " {} |", duration(f.seconds));
    }
    headroom_markdown(&mut md, s);
    let _ = writeln!(
        md,
        "\nDrawn fields, and the step whose weights each method kept:\n"
    );
    for f in &s.fields {
        let kept = f
            .methods
            .iter()
            .map(|m| format!("{} `{}`", m.method, m.kept_step))
            .collect::<Vec<_>>()
            .join(", ");
        let _ = writeln!(
            md,
            "- {} `{}`: {}; kept: {kept}",
            f.seed, f.name, f.description
        );
    }
    md
}

/// The headroom table of [`markdown`]: per method, the median kept ratio beside the median
/// best-step ratio ([`best_step_ratio`]); nothing when no field recorded it.
fn headroom_markdown(md: &mut String, s: &Summary) {
    let rows: Vec<(&str, [f64; 3], [f64; 3])> = s
        .aggregate
        .iter()
        .enumerate()
        .filter_map(|(j, a)| {
            let best: Vec<[f64; 3]> = s
                .fields
                .iter()
                .filter_map(|f| f.methods.get(j).and_then(|m| m.best_step_ratio))
                .collect();
            (!best.is_empty() && best.len() == s.fields.len()).then(|| {
                let med = |k: usize| {
                    median(&best.iter().map(|b| b[k]).collect::<Vec<_>>()).unwrap_or(f64::NAN)
                };
                (a.method.as_str(), a.median_ratio, [med(0), med(1), med(2)])
            })
        })
        .collect();
    if rows.is_empty() {
        return;
    }
    let _ = writeln!(
        md,
        "\nHeadroom of the choice of step: per method, the median after / before of the step it \
         kept, and the median of the best after / before among the steps its run computed (the \
         source model included), picked per keypoint with the labels, so out of reach of a \
         label-free rule. A gap between the two is the choice's to close; a best-step median near \
         1 means the steps themselves did not improve that keypoint.\n"
    );
    let _ = writeln!(
        md,
        "| Method | kept: median VP / left / right | best step: median VP / left / right |"
    );
    let _ = writeln!(md, "|---|---:|---:|");
    for (method, kept, best) in rows {
        let _ = writeln!(
            md,
            "| {method} | {} | {} |",
            triple(kept, 2),
            triple(best, 2)
        );
    }
}

/// The before / after scatter panels of `fields.png`: one panel per keypoint, one series per
/// method, one point per field (x: the source model's mean L1, y: the method's).
pub fn scatter_panels(s: &Summary) -> Vec<ScatterPanel> {
    ["vanishing point", "left intercept", "right intercept"]
        .iter()
        .enumerate()
        .map(|(k, caption)| ScatterPanel {
            caption: caption.to_string(),
            x_label: "mean L1 before adaptation (px)".to_string(),
            y_label: "after (px)".to_string(),
            series: s
                .methods
                .iter()
                .enumerate()
                .map(|(j, method)| ScatterSeries {
                    name: method.clone(),
                    points: s
                        .fields
                        .iter()
                        .filter_map(|f| {
                            let m = f.methods.get(j)?;
                            Some((f.before_l1_px[k], m.after_l1_px[k]))
                        })
                        .collect(),
                })
                .collect(),
        })
        .collect()
}

/// What one invocation did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Outcome {
    /// Phases run (synth, train-source, adapt).
    pub ran: usize,
    /// Phases skipped because they were finished.
    pub skipped: usize,
}

/// Build the release binary, then [`sweep`].
pub fn run(root: &Path, opts: &FieldsOptions) -> anyhow::Result<()> {
    crate::cargo(&["build", "--release", "-p", "adacrop-cli"])?;
    let target_dir = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join("target"));
    // The sweep runs a private copy, so a rebuild of the workspace while it runs (it takes
    // tens of minutes) cannot swap the binary between fields.
    let built = target_dir.join("release").join("adacrop");
    let binary = target_dir
        .join("release")
        .join(format!("adacrop-fields-{}", std::process::id()));
    std::fs::copy(&built, &binary)
        .with_context(|| format!("copying {} to {}", built.display(), binary.display()))?;
    let outcome = sweep(root, &binary, opts);
    let _ = std::fs::remove_file(&binary);
    let outcome = outcome?;
    println!(
        "{} phase(s) run, {} skipped (finished earlier)",
        outcome.ran, outcome.skipped
    );
    Ok(())
}

/// Runs `adacrop` and prints one line per phase.
struct Runner<'a> {
    binary: &'a Path,
    root: &'a Path,
    quiet: bool,
    start: Instant,
    outcome: Outcome,
}

impl Runner<'_> {
    fn say(&self, line: &str) {
        println!(
            "[{:>9}] {line}",
            duration(self.start.elapsed().as_secs_f64())
        );
    }

    /// Run `adacrop args`; returns the seconds it took.
    fn adacrop(&mut self, args: &[OsString]) -> anyhow::Result<f64> {
        let t = Instant::now();
        let mut cmd = Command::new(self.binary);
        cmd.args(args).current_dir(self.root);
        let shown = args
            .iter()
            .map(|a| a.to_string_lossy())
            .collect::<Vec<_>>()
            .join(" ");
        let context = || format!("running {} {shown}", self.binary.display());
        if self.quiet {
            let out = cmd.output().with_context(context)?;
            if !out.status.success() {
                let err = String::from_utf8_lossy(&out.stderr);
                let tail: Vec<&str> = err.lines().rev().take(5).collect();
                let tail: Vec<&str> = tail.into_iter().rev().collect();
                bail!(
                    "`adacrop {shown}` failed ({}): {}",
                    out.status,
                    tail.join(" | ")
                );
            }
        } else {
            let status = cmd.status().with_context(context)?;
            ensure!(status.success(), "`adacrop {shown}` failed ({status})");
        }
        self.outcome.ran += 1;
        Ok(t.elapsed().as_secs_f64())
    }
}

fn os(parts: &[&dyn AsRef<std::ffi::OsStr>]) -> Vec<OsString> {
    parts.iter().map(|p| p.as_ref().to_os_string()).collect()
}

fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> anyhow::Result<()> {
    write_atomic(path, serde_json::to_string_pretty(value)?.as_bytes())
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> anyhow::Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

fn remove(path: &Path) -> anyhow::Result<()> {
    if path.is_dir() {
        std::fs::remove_dir_all(path).with_context(|| format!("removing {}", path.display()))?;
    } else if path.exists() {
        std::fs::remove_file(path).with_context(|| format!("removing {}", path.display()))?;
    }
    Ok(())
}

/// Phase timings of a folder (`timing.json`: phase -> seconds), kept across invocations.
struct Timing {
    path: PathBuf,
    phases: BTreeMap<String, f64>,
}

impl Timing {
    fn open(path: PathBuf) -> Self {
        let phases = read_json(&path).unwrap_or_default();
        Self { path, phases }
    }
    fn record(&mut self, phase: &str, seconds: f64) -> anyhow::Result<()> {
        self.phases.insert(phase.to_string(), seconds);
        write_json(&self.path, &self.phases)
    }
    fn total(&self) -> f64 {
        self.phases.values().sum()
    }
}

/// Write the sweep's configs (the shipped ones with the sizes' steps) into `configs_dir`;
/// returns the path of each config by file name.
fn write_configs(
    root: &Path,
    sizes: &Sizes,
    configs_dir: &Path,
) -> anyhow::Result<BTreeMap<&'static str, PathBuf>> {
    std::fs::create_dir_all(configs_dir)
        .with_context(|| format!("creating {}", configs_dir.display()))?;
    let mut paths = BTreeMap::new();
    let shipped = root.join("configs/train-source.json");
    let mut train = SourceTrainConfig::load(&shipped)
        .with_context(|| format!("loading {}", shipped.display()))?;
    train.epochs = sizes.epochs;
    train.seed = SEED;
    train
        .validate()
        .with_context(|| format!("{} with {} epochs", shipped.display(), sizes.epochs))?;
    paths.insert(
        "train-source.json",
        keep_config(configs_dir, "train-source.json", &train.to_json())?,
    );
    for spec in METHODS {
        if paths.contains_key(spec.config) {
            continue;
        }
        let shipped = root.join("configs").join(spec.config);
        let mut c = AdaptConfig::load(&shipped)
            .with_context(|| format!("loading {}", shipped.display()))?;
        c.seed = SEED;
        c.stage1.steps = sizes.stage1_steps;
        c.stage1.batch_pairs = sizes.stage1_batch_pairs;
        c.stage2.iterations = sizes.stage2_iterations;
        c.stage2.epochs_per_iteration = sizes.stage2_epochs;
        c.validate()
            .with_context(|| format!("{} with the sweep's sizes", shipped.display()))?;
        paths.insert(
            spec.config,
            keep_config(configs_dir, spec.config, &c.to_json())?,
        );
    }
    Ok(paths)
}

/// Write the config `name` into `dir`, or check that the one written when the sweep started is
/// the same (so that no sweep mixes runs of two configs); returns its path.
fn keep_config(dir: &Path, name: &str, text: &str) -> anyhow::Result<PathBuf> {
    let path = dir.join(name);
    if path.is_file() {
        let earlier = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        ensure!(
            earlier == text,
            "{} differs from the config this sweep resolves now (configs/{name} or its defaults \
             changed since the sweep started): choose another --out",
            path.display()
        );
    } else {
        write_atomic(&path, text.as_bytes())?;
    }
    Ok(path)
}

/// A finished adaptation report in `run` (one with a kept step), or why there is none.
fn finished_report(run: &Path) -> Result<AdaptReport, String> {
    let path = run.join("report.json");
    if !path.is_file() {
        return Err("no report.json".into());
    }
    let report: AdaptReport = read_json(&path).map_err(|e| format!("{e:#}"))?;
    if report.kept.is_none() {
        return Err("report.json has no kept step yet".into());
    }
    Ok(report)
}

fn absolute(root: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        root.join(p)
    }
}

/// Run the sweep with `binary` (skipping every finished phase), then write `summary.json` and
/// `summary.md` (and `fields.png`) into the output folder.
pub fn sweep(root: &Path, binary: &Path, opts: &FieldsOptions) -> anyhow::Result<Outcome> {
    ensure!(
        binary.is_file(),
        "{}: no adacrop binary (cargo build --release -p adacrop-cli)",
        binary.display()
    );
    let start = Instant::now();
    let sizes = opts.preset.sizes();
    let out = absolute(root, &opts.out);
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let plan = SweepPlan {
        format: PLAN_FORMAT.to_string(),
        preset: opts.preset,
        sizes: sizes.clone(),
        source: opts.source.as_ref().map(|s| absolute(root, s)),
    };
    let plan_path = out.join("fields.json");
    if plan_path.is_file() {
        let earlier: SweepPlan = read_json(&plan_path)?;
        ensure!(
            earlier == plan,
            "{} was started with preset `{}` and source {}, not preset `{}` and source {}: \
             choose another --out",
            out.display(),
            earlier.preset.name(),
            earlier
                .source
                .as_ref()
                .map_or("trained by the sweep".to_string(), |p| p
                    .display()
                    .to_string()),
            plan.preset.name(),
            plan.source
                .as_ref()
                .map_or("trained by the sweep".to_string(), |p| p
                    .display()
                    .to_string()),
        );
    } else {
        write_json(&plan_path, &plan)?;
    }
    let configs = write_configs(root, &sizes, &out.join("configs"))?;
    let mut r = Runner {
        binary,
        root,
        quiet: opts.quiet,
        start,
        outcome: Outcome::default(),
    };

    // The source model.
    let (source_run, source_seconds) = match &plan.source {
        Some(run) => {
            ensure!(
                run.is_dir(),
                "--source {}: not a folder (expected a train-source run folder)",
                run.display()
            );
            r.say(&format!("source: {} (--source)", run.display()));
            (run.clone(), 0.0)
        }
        None => {
            let dir = out.join("source");
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            let mut timing = Timing::open(dir.join("timing.json"));
            let data = dir.join("data");
            if data.join("dataset.json").is_file() {
                r.say("source: early-corn data: skip (dataset.json exists)");
                r.outcome.skipped += 1;
            } else {
                remove(&data)?;
                r.say(&format!(
                    "source: synth early-corn, {} frames (val {})",
                    sizes.source_frames, sizes.source_val
                ));
                let s = r.adacrop(&os(&[
                    &"synth",
                    &"--domain",
                    &"early-corn",
                    &"--frames",
                    &sizes.source_frames.to_string(),
                    &"--splits",
                    &format!("val={}", sizes.source_val),
                    &"--seed",
                    &SEED.to_string(),
                    &"--supersample",
                    &sizes.supersample.to_string(),
                    &"--out",
                    &data,
                ]))?;
                timing.record("synth", s)?;
            }
            let run = dir.join("run");
            let done = read_json::<TrainLog>(&run.join("log.json"))
                .is_ok_and(|log| log.epochs.len() >= sizes.epochs)
                && run.join("checkpoint").is_dir();
            if done {
                r.say("source: train-source: skip (all epochs in log.json)");
                r.outcome.skipped += 1;
            } else {
                let resume = run.join("state").join("state.json").is_file();
                if !resume {
                    remove(&run)?;
                }
                r.say(&format!(
                    "source: train-source, {} epochs{}",
                    sizes.epochs,
                    if resume { " (resumed)" } else { "" }
                ));
                let mut args = os(&[
                    &"train-source",
                    &"--data",
                    &data,
                    &"--config",
                    &configs["train-source.json"],
                    &"--out",
                    &run,
                ]);
                if resume {
                    args.push("--resume".into());
                }
                let s = r.adacrop(&args)?;
                let before = timing.phases.get("train-source").copied().unwrap_or(0.0);
                timing.record("train-source", if resume { before + s } else { s })?;
            }
            (run, timing.total())
        }
    };

    // The fields.
    let seeds = opts.seeds();
    let mut fields = Vec::new();
    let mut changes = Vec::new();
    for (i, &seed) in seeds.iter().enumerate() {
        let tag = format!("field {seed} ({}/{})", i + 1, seeds.len());
        let dir = out.join(format!("field-{seed}"));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut timing = Timing::open(dir.join("timing.json"));
        let data = dir.join("data");
        let domain_file = dir.join("domain.json");
        if data.join("dataset.json").is_file() && domain_file.is_file() {
            r.say(&format!("{tag}: synth: skip (dataset.json exists)"));
            r.outcome.skipped += 1;
        } else {
            remove(&data)?;
            remove(&domain_file)?;
            r.say(&format!(
                "{tag}: synth random, {} adapt + {} val",
                sizes.target_adapt, sizes.target_val
            ));
            let s = r.adacrop(&os(&[
                &"synth",
                &"--domain",
                &"random",
                &"--seed",
                &seed.to_string(),
                &"--write-domain",
                &domain_file,
                &"--frames",
                &(sizes.target_adapt + sizes.target_val).to_string(),
                &"--splits",
                &format!("adapt={},val={}", sizes.target_adapt, sizes.target_val),
                &"--supersample",
                &sizes.supersample.to_string(),
                &"--out",
                &data,
            ]))?;
            timing.record("synth", s)?;
        }
        let domain: DomainHead = read_json(&domain_file)?;
        let mut before: Option<[f64; 3]> = None;
        let mut methods = Vec::new();
        for spec in &opts.methods {
            let run = dir.join(spec.name);
            let report = match finished_report(&run) {
                Ok(report) => {
                    r.say(&format!("{tag}: {}: skip (finished)", spec.name));
                    r.outcome.skipped += 1;
                    report
                }
                Err(why) => {
                    if run.exists() {
                        r.say(&format!(
                            "{tag}: {}: removing the unfinished run ({why})",
                            spec.name
                        ));
                        remove(&run)?;
                    }
                    r.say(&format!("{tag}: adapt {}", spec.name));
                    let s = r.adacrop(&os(&[
                        &"adapt",
                        &"--checkpoint",
                        &source_run,
                        &"--target",
                        &data,
                        &"--config",
                        &configs[spec.config],
                        &"--method",
                        &spec.method,
                        &"--eval",
                        &data,
                        &"--out",
                        &run,
                    ]))?;
                    timing.record(spec.name, s)?;
                    finished_report(&run)
                        .map_err(|why| anyhow::anyhow!("{tag} {}: after adapt, {why}", spec.name))?
                }
            };
            changes.extend(crate::ranks::step_changes(&report));
            let (b, kept_step, after) = before_after(&report.eval, report.kept.as_ref())
                .with_context(|| format!("{tag} {}", spec.name))?;
            match before {
                None => before = Some(b),
                Some(first) => ensure!(
                    (0..3).all(|k| (first[k] - b[k]).abs() <= 1e-3 * first[k].abs().max(1.0)),
                    "{tag}: the `before` of {} ({}) differs from the first method's ({}): its run \
                     adapted another source model; remove {}",
                    spec.name,
                    triple(b, 2),
                    triple(first, 2),
                    run.display()
                ),
            }
            methods.push(MethodResult {
                method: spec.name.to_string(),
                kept_step,
                after_l1_px: after,
                ratio: ratios(after, b),
                best_step_ratio: Some(best_step_ratio(&report.eval, b)),
            });
        }
        let before = before.context("no method ran")?;
        r.say(&format!(
            "{tag}: {} done ({}): before {} px; after/before {}",
            domain.name,
            duration(timing.total()),
            triple(before, 1),
            methods
                .iter()
                .map(|m| format!("{} {}", m.method, triple(m.ratio, 2)))
                .collect::<Vec<_>>()
                .join(", ")
        ));
        fields.push(FieldResult {
            seed,
            kind: field_kind(&domain.description, &domain.plant.kind),
            name: domain.name,
            description: domain.description,
            before_l1_px: before,
            seconds: timing.total(),
            methods,
        });
    }

    let names: Vec<&str> = opts.methods.iter().map(|m| m.name).collect();
    let summary = Summary {
        format: SUMMARY_FORMAT.to_string(),
        command: opts.command.clone(),
        preset: opts.preset,
        sizes,
        seed_range: [opts.first, opts.last],
        count: seeds.len(),
        source: SourceInfo {
            run: source_run,
            trained_by_sweep: plan.source.is_none(),
            seconds: source_seconds,
        },
        methods: names.iter().map(|s| s.to_string()).collect(),
        worse_ratio: WORSE_RATIO,
        aggregate: aggregate(&fields, &names)?,
        fields,
        wall_seconds: start.elapsed().as_secs_f64(),
    };
    write_json(&out.join("summary.json"), &summary)?;
    let mut md = markdown(&summary);
    let _ = write!(
        md,
        "\n## How well the label-free evidence ranks the true error\n\n\
         Every adaptation step of every run above ({} steps), each against the step it started \
         from: Spearman's rho between the change of a signal (log ratio) and the change of the \
         true mean L1 of each keypoint (log ratio), and the fraction of steps where both moved \
         the same way. rho near +1: the signal ranks the steps as the labels do.\n\n{}",
        changes.len(),
        crate::ranks::markdown(&crate::ranks::rank_signals(&changes))
    );
    write_atomic(&out.join("summary.md"), md.as_bytes())?;
    let title = format!(
        "{} (seeds {}..{}): mean L1 on val, before vs after adaptation",
        fields_count(summary.count),
        seeds.first().copied().unwrap_or(opts.first),
        seeds.last().copied().unwrap_or(opts.last)
    );
    adacrop_plot::before_after_panels(&out.join("fields.png"), &title, &scatter_panels(&summary))
        .with_context(|| format!("drawing {}", out.join("fields.png").display()))?;
    if !opts.quiet {
        println!("\n{md}");
    }
    r.say(&format!(
        "wrote {}/summary.md, summary.json and fields.png",
        out.display()
    ));
    Ok(r.outcome)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    fn err(v: &[&str]) -> String {
        match parse_args(&args(v)) {
            Ok(o) => panic!("{v:?} parsed as {o:?}"),
            Err(e) => format!("{e:#}"),
        }
    }

    #[test]
    fn arguments_and_their_errors() -> anyhow::Result<()> {
        let o = parse_args(&args(&["--seeds", "5..9"]))?;
        assert_eq!((o.first, o.last, o.count), (5, 9, 5));
        assert_eq!(o.seeds(), vec![5, 6, 7, 8, 9]);
        assert_eq!(o.preset, Preset::Default);
        assert_eq!(o.out, PathBuf::from("runs/fields-5-9"));
        assert_eq!(o.source, None);
        assert_eq!(o.command, "cargo xtask fields --seeds 5..9");
        let o = parse_args(&args(&[
            "--count", "2", "--seeds", "900..919", "--quick", "--out", "x", "--source", "s",
        ]))?;
        assert_eq!(o.seeds(), vec![900, 901]);
        assert_eq!(o.preset, Preset::Quick);
        assert_eq!(
            (o.out, o.source),
            (PathBuf::from("x"), Some(PathBuf::from("s")))
        );
        let o = parse_args(&args(&["--seeds", "3..3", "--quick"]))?;
        assert_eq!(
            (o.seeds(), o.out),
            (vec![3], PathBuf::from("runs/fields-3-3-quick"))
        );
        assert_eq!(
            parse_args(&args(&["--tiny", "--seeds", "1..2"]))?.preset,
            Preset::Tiny
        );

        let e = err(&["--seeds", "5..2"]);
        assert!(e.contains("5..2") && e.contains("empty"), "{e}");
        let e = err(&["--seeds", "1..20", "--count", "21"]);
        assert!(e.contains("--count 21") && e.contains("only 20"), "{e}");
        let e = err(&["--seeds", "1..2", "--bogus"]);
        assert!(e.contains("unknown argument `--bogus`"), "{e}");
        let e = err(&["--count", "3"]);
        assert!(e.contains("--seeds A..B is required"), "{e}");
        let e = err(&["--seeds", "1,2"]);
        assert!(e.contains("expected a range"), "{e}");
        let e = err(&["--seeds", "1..x"]);
        assert!(e.contains("`x` is not a seed"), "{e}");
        let e = err(&["--seeds", "1..4", "--count", "0"]);
        assert!(e.contains("at least 1"), "{e}");
        let e = err(&["--seeds"]);
        assert!(e.contains("needs a range"), "{e}");

        // --methods: a subset, in the summary's order whatever the order given.
        let all: Vec<&str> = parse_args(&args(&["--seeds", "1..2"]))?
            .methods
            .iter()
            .map(|m| m.name)
            .collect();
        assert_eq!(all, vec!["paper", "geometric", "entropy", "oracle"]);
        let o = parse_args(&args(&["--seeds", "1..2", "--methods", "oracle,geometric"]))?;
        let names: Vec<&str> = o.methods.iter().map(|m| m.name).collect();
        assert_eq!(names, vec!["geometric", "oracle"]);
        let e = err(&["--seeds", "1..2", "--methods", "geometric,bogus"]);
        assert!(e.contains("unknown method `bogus`"), "{e}");
        let e = err(&["--seeds", "1..2", "--methods", "oracle,oracle"]);
        assert!(e.contains("named twice"), "{e}");
        Ok(())
    }

    #[test]
    fn median_worst_and_fraction_worse() {
        assert_eq!(median(&[]), None);
        assert_eq!(median(&[3.0]), Some(3.0));
        assert_eq!(median(&[5.0, 1.0, 3.0]), Some(3.0));
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), Some(2.5));
        assert_eq!(worst(&[]), None);
        assert_eq!(worst(&[0.5, 2.0, 1.0]), Some((1, 2.0)));
        assert_eq!(fraction_worse(&[], 1.1), (0, 0.0));
        // 1.1 itself is not "more than 10 % worse".
        assert_eq!(fraction_worse(&[0.5, 1.1, 1.2, 3.0], 1.1), (2, 0.5));
        assert_eq!(
            ratios([10.0, 30.0, 5.0], [20.0, 30.0, 2.0]),
            [0.5, 1.0, 2.5]
        );
        assert_eq!(
            field_kind(
                "random field 7: orchard, growth 0.50, senescence 0.10, row spacing 4.20 m",
                "tree"
            ),
            "orchard"
        );
        assert_eq!(
            field_kind("random field 8: corn, growth 0.9", "corn"),
            "corn"
        );
        assert_eq!(
            field_kind("Orchard: tree trunks with canopies.", "tree"),
            "tree"
        );
        assert_eq!(duration(12.34), "12.3 s");
        assert_eq!(duration(125.0), "2 min 05 s");
        assert_eq!(duration(3725.0), "1 h 02 min");
    }

    fn field(seed: u64, before: [f64; 3], afters: &[(&str, [f64; 3])]) -> FieldResult {
        FieldResult {
            seed,
            name: format!("random-{seed}"),
            kind: if seed.is_multiple_of(2) {
                "orchard"
            } else {
                "corn"
            }
            .to_string(),
            description: "a drawn field".to_string(),
            before_l1_px: before,
            seconds: 10.0 * seed as f64,
            methods: afters
                .iter()
                .map(|(m, a)| MethodResult {
                    method: m.to_string(),
                    kept_step: "iteration 1".to_string(),
                    after_l1_px: *a,
                    ratio: ratios(*a, before),
                    best_step_ratio: Some(ratios(*a, before).map(|r| r.min(1.0) * 0.5)),
                })
                .collect(),
        }
    }

    #[test]
    fn aggregate_over_hand_made_fields() -> anyhow::Result<()> {
        // paper ratios per field: VP 0.5, 2.0, 1.0; left 1.0, 1.0, 1.2; right 0.25, 0.5, 0.75.
        let fields = vec![
            field(
                1,
                [100.0, 10.0, 40.0],
                &[("paper", [50.0, 10.0, 10.0]), ("oracle", [10.0, 1.0, 4.0])],
            ),
            field(
                2,
                [50.0, 20.0, 40.0],
                &[("paper", [100.0, 20.0, 20.0]), ("oracle", [5.0, 2.0, 4.0])],
            ),
            field(
                3,
                [10.0, 50.0, 40.0],
                &[("paper", [10.0, 60.0, 30.0]), ("oracle", [1.0, 5.0, 4.0])],
            ),
        ];
        let a = aggregate(&fields, &["paper", "oracle"])?;
        assert_eq!(a.len(), 2);
        let p = &a[0];
        assert_eq!(p.method, "paper");
        assert_eq!(p.median_ratio, [1.0, 1.0, 0.5]);
        assert_eq!(p.worst_ratio, [2.0, 1.2, 0.75]);
        assert_eq!(p.worst_seed, [2, 3, 3]);
        assert_eq!(p.fields_worse, [1, 1, 0]);
        assert!((p.fraction_worse[0] - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(a[1].median_ratio, [0.1, 0.1, 0.1]);
        assert_eq!(a[1].fields_worse, [0, 0, 0]);
        // A field without a method, or a method in another place, is refused.
        assert!(aggregate(&fields, &["oracle", "paper"]).is_err());
        assert!(aggregate(&[], &["paper"]).is_err());

        let summary = Summary {
            format: SUMMARY_FORMAT.to_string(),
            command: "cargo xtask fields --seeds 1..3".to_string(),
            preset: Preset::Default,
            sizes: Preset::Default.sizes(),
            seed_range: [1, 3],
            count: 3,
            source: SourceInfo {
                run: PathBuf::from("/o/source/run"),
                trained_by_sweep: true,
                seconds: 100.0,
            },
            methods: vec!["paper".into(), "oracle".into()],
            worse_ratio: WORSE_RATIO,
            aggregate: a,
            fields,
            wall_seconds: 160.0,
        };
        let md = markdown(&summary);
        assert!(
            md.contains("| paper | VP | 1.00 | 2.00 (2) | 1 of 3 (33 %) |"),
            "{md}"
        );
        assert!(
            md.contains("| paper | right | 0.50 | 0.75 (3) | 0 of 3 (0 %) |"),
            "{md}"
        );
        assert!(
            md.contains("| 2 | orchard | 50.0 / 20.0 / 40.0 | 2.00 / 1.00 / 0.50 | 0.10 / 0.10 / 0.10 | 20.0 s |"),
            "{md}"
        );
        assert!(
            md.contains("Command: `cargo xtask fields --seeds 1..3`"),
            "{md}"
        );
        assert!(
            md.contains("Wall time of this invocation: 2 min 40 s"),
            "{md}"
        );
        assert!(md.contains("median 20.0 s, min 10.0 s, max 30.0 s"), "{md}");
        assert!(md.contains("`none` is the source model itself"), "{md}");
        assert!(
            md.contains(
                "- 3 `random-3`: a drawn field; kept: paper `iteration 1`, oracle `iteration 1`"
            ),
            "{md}"
        );
        assert!(md.contains("(3 fields, preset `default`)"), "{md}");
        // Best step: half of min(ratio, 1) per field; paper's medians 0.5 / 0.5 / 0.25.
        assert!(
            md.contains("| paper | 1.00 / 1.00 / 0.50 | 0.50 / 0.50 / 0.25 |"),
            "{md}"
        );
        let panels = scatter_panels(&summary);
        assert_eq!(panels.len(), 3);
        assert_eq!(panels[1].caption, "left intercept");
        assert_eq!(panels[1].series.len(), 2);
        assert_eq!(panels[1].series[0].name, "paper");
        // left intercept, paper: (before, after) of fields 1, 2, 3.
        assert_eq!(
            panels[1].series[0].points,
            vec![(10.0, 10.0), (20.0, 20.0), (50.0, 60.0)]
        );
        let back: Summary = serde_json::from_str(&serde_json::to_string(&summary)?)?;
        assert_eq!(back, summary);
        Ok(())
    }

    #[test]
    fn before_and_after_come_from_the_kept_step() -> anyhow::Result<()> {
        let point = |after: &str, v: f64| EvalPoint {
            after: after.to_string(),
            mean_l1_px: [v, v + 1.0, v + 2.0],
        };
        let mut eval = vec![
            point("before", 100.0),
            point("AdaBN", 50.0),
            point("stage 1", 40.0),
            point("iteration 1", 30.0),
        ];
        let kept = |step: &str| KeptStep {
            step: step.into(),
            labels_accepted: Some(3),
            scores: vec![],
        };
        let (b, step, a) = before_after(&eval, Some(&kept("stage 1")))?;
        assert_eq!(b, [100.0, 101.0, 102.0]);
        assert_eq!((step.as_str(), a), ("stage 1", [40.0, 41.0, 42.0]));
        let (_, step, a) = before_after(&eval, None)?;
        assert_eq!((step.as_str(), a[0]), ("iteration 1", 30.0));
        assert!(before_after(&eval, Some(&kept("iteration 7"))).is_err());
        eval.remove(0);
        assert!(before_after(&eval, Some(&kept("stage 1"))).is_err());
        assert!(before_after(&[], None).is_err());
        Ok(())
    }

    #[test]
    fn the_best_step_is_picked_per_keypoint_and_never_above_the_source() {
        let point = |after: &str, v: [f64; 3]| EvalPoint {
            after: after.to_string(),
            mean_l1_px: v,
        };
        let before = [100.0, 50.0, 20.0];
        let eval = vec![
            point("before", before),
            point("AdaBN", [40.0, 60.0, 30.0]),
            point("stage 1", [80.0, 25.0, 40.0]),
        ];
        // VP from AdaBN, left from stage 1, right: no step improved it.
        assert_eq!(best_step_ratio(&eval, before), [0.4, 0.5, 1.0]);
        // Only steps worse than the source: the source's 1.
        assert_eq!(best_step_ratio(&eval[1..2], [10.0; 3]), [1.0; 3]);
        assert_eq!(best_step_ratio(&[], before), [1.0; 3]);
    }

    /// The whole sweep on the tiny sizes (two fields, four methods), then again: the second run
    /// must skip every phase.
    #[test]
    fn tiny_sweep_runs_and_resumes() -> anyhow::Result<()> {
        let root = crate::workspace_root();
        let target_dir = std::env::var_os("CARGO_TARGET_DIR")
            .map(PathBuf::from)
            .unwrap_or_else(|| root.join("target"));
        let binary = target_dir.join("release").join("adacrop");
        if !binary.is_file() {
            crate::cargo(&["build", "--release", "-p", "adacrop-cli"])?;
        }
        let out = std::env::temp_dir().join(format!("adacrop-fields-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let mut opts = parse_args(&args(&["--tiny", "--seeds", "1..5", "--count", "2"]))?;
        opts.out = out.clone();
        opts.quiet = true;
        let first = sweep(&root, &binary, &opts)?;
        // source synth + train, 2 x (synth + 4 adapt runs).
        assert_eq!(
            first,
            Outcome {
                ran: 12,
                skipped: 0
            }
        );
        let summary: Summary = read_json(&out.join("summary.json"))?;
        assert_eq!(summary.fields.len(), 2);
        assert_eq!(
            summary.fields.iter().map(|f| f.seed).collect::<Vec<_>>(),
            vec![1, 2]
        );
        for f in &summary.fields {
            assert!(f.before_l1_px.iter().all(|x| x.is_finite()), "{f:?}");
            assert_eq!(f.methods.len(), 4, "{f:?}");
            for m in &f.methods {
                assert!(m.after_l1_px.iter().all(|x| x.is_finite()), "{m:?}");
                assert!(m.ratio.iter().all(|x| x.is_finite()), "{m:?}");
            }
        }
        assert_eq!(summary.aggregate.len(), 4);
        for a in &summary.aggregate {
            assert!(
                a.median_ratio
                    .iter()
                    .chain(&a.worst_ratio)
                    .all(|x| x.is_finite())
            );
        }
        assert!(out.join("summary.md").is_file());
        assert!(out.join("fields.png").is_file());
        assert!(out.join("configs/adapt-paper.json").is_file());
        let report = out.join("field-1/paper/report.json");
        let modified = std::fs::metadata(&report)?.modified()?;

        let second = sweep(&root, &binary, &opts)?;
        assert_eq!(
            second,
            Outcome {
                ran: 0,
                skipped: 12
            }
        );
        assert_eq!(std::fs::metadata(&report)?.modified()?, modified);
        // The same fields (seconds are sums of parsed JSON numbers: equal to rounding).
        let without_seconds = |s: &Summary| {
            let mut fields = s.fields.clone();
            for f in &mut fields {
                f.seconds = 0.0;
            }
            fields
        };
        let again: Summary = read_json(&out.join("summary.json"))?;
        assert_eq!(without_seconds(&again), without_seconds(&summary));
        for (a, b) in again.fields.iter().zip(&summary.fields) {
            assert!((a.seconds - b.seconds).abs() < 1e-6, "{a:?} {b:?}");
        }

        // A run without a finished report is removed and run again; nothing else reruns.
        std::fs::remove_file(out.join("field-2/oracle/report.json"))?;
        let third = sweep(&root, &binary, &opts)?;
        assert_eq!(
            third,
            Outcome {
                ran: 1,
                skipped: 11
            }
        );
        assert!(out.join("field-2/oracle/report.json").is_file());

        // A changed config is refused.
        let paper = out.join("configs/adapt-paper.json");
        let text = std::fs::read_to_string(&paper)?;
        std::fs::write(&paper, text.replace("\"seed\": 1", "\"seed\": 2"))?;
        let e = sweep(&root, &binary, &opts)
            .err()
            .context("a changed config must be refused")?;
        assert!(
            format!("{e:#}").contains("adapt-paper.json differs"),
            "{e:#}"
        );
        std::fs::write(&paper, text)?;

        // Another preset into the same folder is refused.
        opts.preset = Preset::Quick;
        let e = sweep(&root, &binary, &opts)
            .err()
            .context("a quick sweep into a tiny folder must be refused")?;
        assert!(format!("{e:#}").contains("choose another --out"), "{e:#}");
        std::fs::remove_dir_all(&out)?;
        Ok(())
    }
}
