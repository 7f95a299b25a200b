//! `cargo xtask seeds`: run `adacrop demo` for several seeds and summarise the spread of its
//! Table I over them (mean +- sample standard deviation of each after / before ratio, and in how
//! many seeds each keypoint improved), so that a claim about the adaptation is not read off a
//! single run.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

use adacrop_demo::{DemoReport, Preset};
use anyhow::{Context, bail};
use serde_json::{Value, json};

/// Parsed `cargo xtask seeds` options.
#[derive(Debug, Clone, PartialEq)]
pub struct SeedsOptions {
    /// Demo seeds, in order.
    pub seeds: Vec<u64>,
    /// `adacrop demo --quick` instead of the default preset.
    pub quick: bool,
    /// Folder holding `seed-S/` (one demo folder per seed) and the summary.
    pub out: PathBuf,
}

/// Parse `[--seeds 1,2,3] [--quick] [--out DIR]`.
pub fn parse_args(args: &[String]) -> anyhow::Result<SeedsOptions> {
    let mut seeds = vec![1, 2, 3];
    let mut quick = false;
    let mut out = None;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--quick" => quick = true,
            "--seeds" => {
                let v = it
                    .next()
                    .context("--seeds needs a value, e.g. --seeds 1,2,3")?;
                seeds = v
                    .split(',')
                    .map(|s| {
                        s.trim()
                            .parse::<u64>()
                            .with_context(|| format!("--seeds: `{s}` is not a seed"))
                    })
                    .collect::<anyhow::Result<_>>()?;
                if seeds.is_empty() {
                    bail!("--seeds: no seed given");
                }
            }
            "--out" => {
                out = Some(PathBuf::from(it.next().context("--out needs a folder")?));
            }
            other => bail!("seeds: unknown argument `{other}` (--seeds LIST, --quick, --out DIR)"),
        }
    }
    let mut sorted = seeds.clone();
    sorted.sort_unstable();
    sorted.dedup();
    if sorted.len() != seeds.len() {
        bail!("--seeds: a seed is repeated");
    }
    let out = out.unwrap_or_else(|| {
        PathBuf::from(if quick {
            "runs/seeds-quick"
        } else {
            "runs/seeds"
        })
    });
    Ok(SeedsOptions { seeds, quick, out })
}

/// Build the release binary, run the demo for every seed whose folder has no `report.json` yet
/// (so an interrupted sweep resumes), then write `summary.md` and `summary.json` into `out`.
pub fn run(root: &Path, opts: &SeedsOptions) -> anyhow::Result<()> {
    crate::cargo(&["build", "--release", "-p", "adacrop-cli"])?;
    let target_dir = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join("target"));
    let binary = target_dir.join("release").join("adacrop");
    let out = if opts.out.is_absolute() {
        opts.out.clone()
    } else {
        root.join(&opts.out)
    };
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut reports = Vec::new();
    for &seed in &opts.seeds {
        let folder = out.join(format!("seed-{seed}"));
        let report = folder.join("report.json");
        if report.is_file() {
            println!("seed {seed}: {} exists, not rerun", report.display());
        } else {
            println!(
                "seed {seed}: adacrop demo --seed {seed} --out {}",
                folder.display()
            );
            let mut cmd = Command::new(&binary);
            cmd.args(["demo", "--seed", &seed.to_string(), "--out"])
                .arg(&folder)
                .current_dir(root);
            if opts.quick {
                cmd.arg("--quick");
            }
            let status = cmd
                .status()
                .with_context(|| format!("running {}", binary.display()))?;
            if !status.success() {
                bail!("the demo with seed {seed} failed ({status})");
            }
        }
        let text = std::fs::read_to_string(&report)
            .with_context(|| format!("reading {}", report.display()))?;
        let demo: DemoReport =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", report.display()))?;
        // A report left in the folder by another sweep (another preset, or copied from another
        // seed) must not be averaged in.
        let want_preset = if opts.quick {
            Preset::Quick
        } else {
            Preset::Default
        };
        let (preset, report_seed) = (demo.plan.preset, demo.plan.seed);
        if preset != want_preset || report_seed != seed {
            bail!(
                "{} is of preset {:?} and seed {report_seed}, not of preset {:?} and seed {seed}: \
                 remove it or choose another --out",
                report.display(),
                preset.name(),
                want_preset.name()
            );
        }
        reports.push((seed, demo));
    }
    let summary = summarize(&reports)?;
    write_atomic(&out.join("summary.md"), summary.markdown.as_bytes())?;
    write_atomic(
        &out.join("summary.json"),
        serde_json::to_string_pretty(&summary.json)?.as_bytes(),
    )?;
    println!("{}", summary.markdown);
    println!("wrote {}/summary.md and summary.json", out.display());
    Ok(())
}

fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

/// The summary of several demo reports.
#[derive(Debug, Clone)]
pub struct Summary {
    /// `summary.md`.
    pub markdown: String,
    /// `summary.json`: per target and method, the per-seed ratios and their mean and sd.
    pub json: Value,
}

/// Mean and sample standard deviation (`None` for fewer than two values).
fn mean_sd(values: &[f64]) -> (f64, Option<f64>) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let sd = (values.len() > 1)
        .then(|| (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt());
    (mean, sd)
}

/// Summarise demo `report.json`s (`adacrop-demo-report/1`), given with their seeds. Every
/// report must have the same targets and methods, in the same order.
pub fn summarize(reports: &[(u64, DemoReport)]) -> anyhow::Result<Summary> {
    let Some((first_seed, first)) = reports.first() else {
        bail!("no demo report to summarise");
    };
    let layout = |r: &DemoReport| -> Vec<(String, Vec<String>)> {
        r.targets
            .iter()
            .map(|t| {
                let methods = t.methods.iter().map(|m| m.method.clone()).collect();
                (t.domain.clone(), methods)
            })
            .collect()
    };
    let expected = layout(first);
    for (seed, r) in reports {
        if layout(r) != expected {
            bail!("seed {seed}: its targets or methods differ from seed {first_seed}'s");
        }
    }
    let seeds: Vec<u64> = reports.iter().map(|(s, _)| *s).collect();
    let preset = first.plan.preset.name();
    let mut md = String::new();
    let seed_list = seeds
        .iter()
        .map(u64::to_string)
        .collect::<Vec<_>>()
        .join(", ");
    writeln!(
        md,
        "# adacrop demo over seeds {seed_list} (preset `{preset}`)\n"
    )?;
    writeln!(
        md,
        "After / before mean L1 on each target's val split (Table I's ratio; below 1 is better), \
         mean +- sample standard deviation over the {} seeds, and in how many seeds each keypoint \
         improved; the `geometric < entropy` rows count the seeds where the paper's method ended \
         with a lower error than the confidence baseline. Each seed generates its own fields and \
         trains its own source model.\n",
        seeds.len()
    )?;
    writeln!(
        md,
        "| Target | Method | VP | Left intercept | Right intercept | seeds improved (VP / left / right) |"
    )?;
    writeln!(md, "|---|---|---:|---:|---:|---|")?;
    let fmt = |(m, sd): (f64, Option<f64>)| match sd {
        Some(sd) => format!("{m:.2} +- {sd:.2}"),
        None => format!("{m:.2}"),
    };
    let mut json_targets = Vec::new();
    for (k, (domain, methods)) in expected.iter().enumerate() {
        let befores: Vec<[f64; 3]> = reports
            .iter()
            .map(|(_, r)| r.targets[k].before_l1_px)
            .collect();
        let mut json_methods = Vec::new();
        for (j, method) in methods.iter().enumerate() {
            let ratios: Vec<[f64; 3]> = reports
                .iter()
                .zip(&befores)
                .map(|((_, r), before)| {
                    let after = r.targets[k].methods[j].after_l1_px;
                    [0, 1, 2].map(|i| after[i] / before[i])
                })
                .collect();
            let per_kp: Vec<Vec<f64>> = (0..3)
                .map(|i| ratios.iter().map(|r| r[i]).collect())
                .collect();
            let stats: Vec<(f64, Option<f64>)> = per_kp.iter().map(|v| mean_sd(v)).collect();
            let improved: Vec<usize> = per_kp
                .iter()
                .map(|v| v.iter().filter(|&&x| x < 1.0).count())
                .collect();
            writeln!(
                md,
                "| {domain} | {method} | {} | {} | {} | {} / {} / {} of {} |",
                fmt(stats[0]),
                fmt(stats[1]),
                fmt(stats[2]),
                improved[0],
                improved[1],
                improved[2],
                seeds.len()
            )?;
            json_methods.push(json!({
                "method": method,
                "ratios": ratios,
                "mean": stats.iter().map(|s| s.0).collect::<Vec<_>>(),
                "sd": stats.iter().map(|s| s.1).collect::<Vec<_>>(),
                "improved_seeds": improved,
            }));
        }
        // The paper's method against the confidence baseline: in how many seeds `geometric`
        // ends below `entropy`, per keypoint.
        let position = |name: &str| methods.iter().position(|m| m == name);
        let mut versus = Value::Null;
        if let (Some(g), Some(e)) = (position("geometric"), position("entropy")) {
            let mut wins = [0usize; 3];
            for (_, r) in reports {
                let ms = &r.targets[k].methods;
                let (ga, ea) = (ms[g].after_l1_px, ms[e].after_l1_px);
                for i in 0..3 {
                    wins[i] += usize::from(ga[i] < ea[i]);
                }
            }
            versus = json!(wins);
            writeln!(
                md,
                "| {domain} | geometric < entropy | | | | {} / {} / {} of {} |",
                wins[0],
                wins[1],
                wins[2],
                seeds.len()
            )?;
        }
        json_targets.push(json!({
            "domain": domain,
            "before_l1_px": befores,
            "methods": json_methods,
            "geometric_beats_entropy_seeds": versus,
        }));
    }
    let every: Vec<u64> = reports
        .iter()
        .filter(|(_, r)| r.geometric_improves_every_target)
        .map(|(s, _)| *s)
        .collect();
    writeln!(
        md,
        "\nThe paper's method lowered the mean L1 on every target in {} of {} seeds{}.",
        every.len(),
        seeds.len(),
        if every.is_empty() {
            String::new()
        } else {
            format!(
                " (seeds {})",
                every
                    .iter()
                    .map(u64::to_string)
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        }
    )?;
    Ok(Summary {
        markdown: md,
        json: json!({
            "format": "adacrop-seeds-summary/1",
            "preset": preset,
            "seeds": seeds,
            "targets": json_targets,
            "geometric_improves_every_target_seeds": every,
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    use adacrop_demo::report::{MethodResult, SourceSummary, TargetResult, ratio};
    use adacrop_demo::{DEMO_REPORT_FORMAT, Plan};

    /// A default-preset report of one target (late-brown-corn) with `geometric` and `entropy`.
    fn report(before: [f64; 3], geometric: [f64; 3], entropy: [f64; 3], every: bool) -> DemoReport {
        let method = |name: &str, after: [f64; 3]| MethodResult {
            method: name.into(),
            run: format!("runs/late-brown-corn-{name}"),
            after_l1_px: after,
            after_median_l1_px: after,
            ratio: ratio(&after, &before),
            gate: None,
            stage1: None,
            stage1_final_disparity_px: None,
            border_reference: None,
            iterations: Vec::new(),
            stopped: None,
            seconds: 1.0,
        };
        DemoReport {
            format: DEMO_REPORT_FORMAT.into(),
            plan: Plan::new(Preset::Default, 1),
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
            targets: vec![TargetResult {
                domain: "late-brown-corn".into(),
                row_spacing_m: 0.76,
                adapt_pairs: 4,
                val_images: 2,
                before_l1_px: before,
                before_median_l1_px: before,
                methods: vec![method("geometric", geometric), method("entropy", entropy)],
            }],
            geometric_improves_every_target: every,
            geometric_improves_every_keypoint: false,
            geometric_not_improved: Vec::new(),
            timings: Vec::new(),
            total_seconds: 1.0,
        }
    }

    #[test]
    fn ratios_mean_sd_and_improvement_counts() -> anyhow::Result<()> {
        let reports = vec![
            (
                1,
                report(
                    [100.0, 50.0, 40.0],
                    [20.0, 25.0, 60.0],
                    [50.0, 50.0, 40.0],
                    true,
                ),
            ),
            (
                2,
                report(
                    [200.0, 40.0, 80.0],
                    [60.0, 32.0, 40.0],
                    [100.0, 20.0, 120.0],
                    false,
                ),
            ),
        ];
        let s = summarize(&reports)?;
        // geometric ratios: VP 0.2, 0.3; left 0.5, 0.8; right 1.5, 0.5.
        let g = &s.json["targets"][0]["methods"][0];
        let mean: Vec<f64> = serde_json::from_value(g["mean"].clone())?;
        assert!((mean[0] - 0.25).abs() < 1e-12 && (mean[1] - 0.65).abs() < 1e-12);
        assert!((mean[2] - 1.0).abs() < 1e-12);
        let sd: Vec<f64> = serde_json::from_value(g["sd"].clone())?;
        // sample sd of {0.2, 0.3} = 0.0707...; of {1.5, 0.5} = 0.7071...
        assert!(
            (sd[0] - 0.05f64.sqrt() / 10f64.sqrt()).abs() < 1e-12,
            "{sd:?}"
        );
        assert!((sd[2] - 0.5f64.sqrt()).abs() < 1e-12, "{sd:?}");
        let improved: Vec<usize> = serde_json::from_value(g["improved_seeds"].clone())?;
        assert_eq!(improved, vec![2, 2, 1]);
        // entropy: VP 0.5, 0.5 (both improved), left 1.0 (not improved), 0.5; right 1.0, 1.5.
        let e = &s.json["targets"][0]["methods"][1];
        let improved: Vec<usize> = serde_json::from_value(e["improved_seeds"].clone())?;
        assert_eq!(improved, vec![2, 1, 0]);
        assert!(
            s.markdown
                .contains("| late-brown-corn | geometric | 0.25 +- 0.07 | 0.65 +- 0.21 | 1.00 +- 0.71 | 2 / 2 / 1 of 2 |"),
            "{}",
            s.markdown
        );
        assert!(s.markdown.contains("in 1 of 2 seeds (seeds 1)"));
        // geometric after vs entropy after: VP 20<50, 60<100; left 25<50, 32>20; right 60>40, 40<120.
        let wins: Vec<usize> =
            serde_json::from_value(s.json["targets"][0]["geometric_beats_entropy_seeds"].clone())?;
        assert_eq!(wins, vec![2, 1, 1]);
        assert!(
            s.markdown
                .contains("| late-brown-corn | geometric < entropy | | | | 2 / 1 / 1 of 2 |")
        );
        Ok(())
    }

    #[test]
    fn one_seed_has_no_sd_and_mismatched_reports_are_refused() -> anyhow::Result<()> {
        let one = vec![(
            7,
            report(
                [10.0, 10.0, 10.0],
                [5.0, 5.0, 20.0],
                [10.0, 10.0, 10.0],
                false,
            ),
        )];
        let s = summarize(&one)?;
        assert!(
            s.markdown
                .contains("| 0.50 | 0.50 | 2.00 | 1 / 1 / 0 of 1 |"),
            "{}",
            s.markdown
        );
        assert!(s.json["targets"][0]["methods"][0]["sd"][0].is_null());
        let mut other = report([10.0, 10.0, 10.0], [5.0, 5.0, 5.0], [1.0, 1.0, 1.0], false);
        other.targets[0].domain = "orchard".into();
        let err = summarize(&[one[0].clone(), (8, other)])
            .err()
            .context("reports with different targets must be refused")?;
        assert!(err.to_string().contains("seed 8"), "{err}");
        assert!(summarize(&[]).is_err());
        Ok(())
    }

    #[test]
    fn arguments() -> anyhow::Result<()> {
        let a = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let o = parse_args(&a(&[]))?;
        assert_eq!(
            (o.seeds, o.quick, o.out),
            (vec![1, 2, 3], false, PathBuf::from("runs/seeds"))
        );
        let o = parse_args(&a(&["--seeds", "4,5", "--quick", "--out", "x"]))?;
        assert_eq!(
            (o.seeds, o.quick, o.out),
            (vec![4, 5], true, PathBuf::from("x"))
        );
        assert!(parse_args(&a(&["--seeds", "1,x"])).is_err());
        assert!(parse_args(&a(&["--seeds", "1,1"])).is_err());
        assert!(parse_args(&a(&["--bogus"])).is_err());
        Ok(())
    }
}
