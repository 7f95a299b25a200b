//! `cargo xtask seeds`: run `adacrop demo` for several seeds and summarise the spread of its
//! Table I over them (mean +- sample standard deviation of each after / before ratio, and in how
//! many seeds each keypoint improved), so that a claim about the adaptation is not read off a
//! single run.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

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
        let value: Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", report.display()))?;
        // A report left in the folder by another sweep (another preset, or copied from another
        // seed) must not be averaged in.
        let want_preset = if opts.quick { "quick" } else { "default" };
        let (preset, report_seed) = (&value["plan"]["preset"], &value["plan"]["seed"]);
        if preset.as_str() != Some(want_preset) || report_seed.as_u64() != Some(seed) {
            bail!(
                "{} is of preset {preset} and seed {report_seed}, not of preset {want_preset:?} and \
                 seed {seed}: remove it or choose another --out",
                report.display()
            );
        }
        reports.push((seed, value));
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

fn triple(v: &Value, field: &str, context: &str) -> anyhow::Result<[f64; 3]> {
    let a = v
        .get(field)
        .and_then(Value::as_array)
        .with_context(|| format!("{context}: no `{field}` array"))?;
    match a.as_slice() {
        [x, y, z] => {
            let f = |e: &Value| {
                e.as_f64()
                    .with_context(|| format!("{context}: `{field}` holds a non-number"))
            };
            Ok([f(x)?, f(y)?, f(z)?])
        }
        _ => bail!("{context}: `{field}` does not have 3 entries"),
    }
}

/// The `targets` array of a demo report.
fn targets_of(r: &Value, seed: u64) -> anyhow::Result<&[Value]> {
    r.get("targets")
        .and_then(Value::as_array)
        .map(Vec::as_slice)
        .with_context(|| format!("seed {seed}: report has no `targets`"))
}

/// Summarise demo `report.json`s (`adacrop-demo-report/1`), given with their seeds. Every
/// report must have the same targets and methods, in the same order.
pub fn summarize(reports: &[(u64, Value)]) -> anyhow::Result<Summary> {
    let Some((_, first)) = reports.first() else {
        bail!("no demo report to summarise");
    };
    let layout = |r: &Value, seed: u64| -> anyhow::Result<Vec<(String, Vec<String>)>> {
        targets_of(r, seed)?
            .iter()
            .map(|t| {
                let domain = t.get("domain").and_then(Value::as_str).unwrap_or("?");
                let methods = t
                    .get("methods")
                    .and_then(Value::as_array)
                    .map(|ms| {
                        ms.iter()
                            .map(|m| {
                                m.get("method")
                                    .and_then(Value::as_str)
                                    .unwrap_or("?")
                                    .to_string()
                            })
                            .collect()
                    })
                    .unwrap_or_default();
                Ok((domain.to_string(), methods))
            })
            .collect()
    };
    let expected = layout(first, reports[0].0)?;
    for (seed, r) in reports {
        if layout(r, *seed)? != expected {
            bail!(
                "seed {seed}: its targets or methods differ from seed {}'s",
                reports[0].0
            );
        }
    }
    let seeds: Vec<u64> = reports.iter().map(|(s, _)| *s).collect();
    let preset = first
        .pointer("/plan/preset")
        .and_then(Value::as_str)
        .unwrap_or("?");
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
        let mut befores = Vec::new();
        for (seed, r) in reports {
            let t = &targets_of(r, *seed)?[k];
            befores.push(triple(t, "before_l1_px", &format!("seed {seed} {domain}"))?);
        }
        let mut json_methods = Vec::new();
        for (j, method) in methods.iter().enumerate() {
            let mut ratios: Vec<[f64; 3]> = Vec::new();
            for ((seed, r), before) in reports.iter().zip(&befores) {
                let m = &targets_of(r, *seed)?[k]["methods"][j];
                let after = triple(m, "after_l1_px", &format!("seed {seed} {domain} {method}"))?;
                ratios.push([0, 1, 2].map(|i| after[i] / before[i]));
            }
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
            for (seed, r) in reports {
                let ms = &targets_of(r, *seed)?[k]["methods"];
                let ctx = format!("seed {seed} {domain}");
                let ga = triple(&ms[g], "after_l1_px", &ctx)?;
                let ea = triple(&ms[e], "after_l1_px", &ctx)?;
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
        .filter(|(_, r)| {
            r.get("geometric_improves_every_target")
                .and_then(Value::as_bool)
                .unwrap_or(false)
        })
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

    fn report(before: [f64; 3], geometric: [f64; 3], entropy: [f64; 3], every: bool) -> Value {
        json!({
            "format": "adacrop-demo-report/1",
            "plan": { "preset": "default" },
            "targets": [{
                "domain": "late-brown-corn",
                "before_l1_px": before,
                "methods": [
                    { "method": "geometric", "after_l1_px": geometric },
                    { "method": "entropy", "after_l1_px": entropy }
                ]
            }],
            "geometric_improves_every_target": every
        })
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
        other["targets"][0]["domain"] = json!("orchard");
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
