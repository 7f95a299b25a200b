//! Project automation (`cargo xtask <task>`): `ci`, `tidy`, `bench`, `fixtures`, `seeds`,
//! `fields`.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, bail};

mod fields;
mod ranks;
mod seeds;

/// The README's test command; `.ci/run` and `cargo xtask ci` run exactly this.
const TEST_COMMAND: &[&str] = &["test", "--release", "--workspace"];

/// Benchmarks: (name, package, bench target).
const BENCHES: &[(&str, &str, &str)] = &[
    ("synth", "adacrop-synth", "synth"),
    ("encoders", "adacrop-model", "encoders"),
    ("decoder", "adacrop-model", "decoder"),
    ("dinov2", "adacrop-model", "dinov2"),
    ("adapt", "adacrop-train", "adapt"),
];

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let task = args.first().map(String::as_str).unwrap_or("help");
    match task {
        "ci" => ci(),
        "tidy" => {
            let problems = tidy(&workspace_root())?;
            report_tidy(&problems)
        }
        "bench" => bench(args.get(1).map(String::as_str).unwrap_or("all")),
        "fixtures" => fixtures(),
        "seeds" => seeds::run(&workspace_root(), &seeds::parse_args(&args[1..])?),
        "fields" => fields::run(&workspace_root(), &fields::parse_args(&args[1..])?),
        _ => {
            eprintln!(
                "usage: cargo xtask <task>\n\n\
                 tasks:\n  ci         fmt check, tidy, the README's test command ({}), clippy and rustdoc with warnings as errors, a check of the wgpu feature\n  \
                 tidy       check that every source file opens with a `//!` line\n  \
                 bench [synth|encoders|decoder|dinov2|adapt|all]  run the benchmarks (release)\n  \
                 fixtures   regenerate the DINOv2 reference fixtures (needs python3 with torch, transformers)\n  \
                 seeds [--seeds 1,2,3] [--quick] [--out DIR]  run `adacrop demo` per seed (resumable) and summarise the spread of Table I\n  \
                 fields --seeds A..B [--count C] [--quick] [--out DIR] [--source RUN] [--methods M,..]  adapt one source model to random fields\n             \
                 (`adacrop synth --domain random`) with paper, geometric, entropy and oracle, or the --methods named (resumable); summarise per method and keypoint",
                TEST_COMMAND.join(" ")
            );
            if task == "help" {
                Ok(())
            } else {
                bail!("unknown task `{task}`")
            }
        }
    }
}

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

fn cargo(args: &[&str]) -> anyhow::Result<()> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_string());
    let status = Command::new(&cargo)
        .args(args)
        .current_dir(workspace_root())
        .status()
        .with_context(|| format!("running {cargo} {}", args.join(" ")))?;
    if !status.success() {
        bail!("`cargo {}` failed ({status})", args.join(" "));
    }
    Ok(())
}

fn ci() -> anyhow::Result<()> {
    cargo(&["fmt", "--all", "--", "--check"])?;
    report_tidy(&tidy(&workspace_root())?)?;
    cargo(TEST_COMMAND)?;
    cargo(&[
        "clippy",
        "--release",
        "--workspace",
        "--all-targets",
        "--",
        "-D",
        "warnings",
    ])?;
    // Warnings as errors in the API docs, for this child only.
    let status = std::process::Command::new(env!("CARGO"))
        .args(["doc", "--release", "--no-deps", "--workspace"])
        .env("RUSTDOCFLAGS", "-D warnings")
        .status()
        .context("running cargo doc")?;
    anyhow::ensure!(status.success(), "cargo doc failed");
    // The optional GPU backend: nothing else builds it, so type-check it here (as `.ci/run`).
    cargo(&[
        "check",
        "--release",
        "-p",
        "adacrop-model",
        "--features",
        "wgpu",
    ])
}

fn bench(which: &str) -> anyhow::Result<()> {
    let selected: Vec<_> = BENCHES
        .iter()
        .filter(|(n, ..)| which == "all" || *n == which)
        .collect();
    if selected.is_empty() {
        bail!("unknown benchmark `{which}` (synth, encoders, decoder, dinov2, adapt, all)");
    }
    for (_, package, target) in selected {
        cargo(&["bench", "-p", package, "--bench", target])?;
    }
    Ok(())
}

fn fixtures() -> anyhow::Result<()> {
    let script = workspace_root().join("tests/fixtures/dinov2/make_fixtures.py");
    let status = Command::new("python3")
        .arg(&script)
        .current_dir(workspace_root())
        .status()
        .with_context(|| format!("running python3 {}", script.display()))?;
    if !status.success() {
        bail!("fixture script failed ({status})");
    }
    Ok(())
}

fn report_tidy(problems: &[String]) -> anyhow::Result<()> {
    if problems.is_empty() {
        println!("tidy: every source file opens with a `//!` line");
        return Ok(());
    }
    for p in problems {
        eprintln!("tidy: {p}");
    }
    bail!(
        "{} source file(s) do not open with a `//!` doc line",
        problems.len()
    )
}

/// Every `.rs` file under `crates/`, `xtask/` and `tests/` must open with a `//!` line saying
/// what it is for. Returns one message per offending file.
fn tidy(root: &Path) -> anyhow::Result<Vec<String>> {
    let mut files = Vec::new();
    for dir in ["crates", "xtask", "tests"] {
        collect_rs(&root.join(dir), &mut files)?;
    }
    files.sort();
    let mut problems = Vec::new();
    for file in files {
        let text = std::fs::read_to_string(&file)
            .with_context(|| format!("reading {}", file.display()))?;
        let first = text.lines().next().unwrap_or("");
        let rel = file
            .strip_prefix(root)
            .unwrap_or(&file)
            .display()
            .to_string();
        if !first.starts_with("//! ") || first.trim().len() < 8 {
            problems.push(format!(
                "{rel}: first line is {first:?}, expected `//! <what this file is for>`"
            ));
        }
    }
    Ok(problems)
}

fn collect_rs(dir: &Path, out: &mut Vec<PathBuf>) -> anyhow::Result<()> {
    if !dir.is_dir() {
        return Ok(());
    }
    for entry in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let path = entry?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if path.is_dir() {
            if name != "target" && !name.starts_with('.') {
                collect_rs(&path, out)?;
            }
        } else if name.ends_with(".rs") {
            out.push(path);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tidy check runs as an ordinary test, so `cargo test` enforces it.
    #[test]
    fn every_source_file_opens_with_a_doc_line() -> anyhow::Result<()> {
        let problems = tidy(&workspace_root())?;
        assert!(
            problems.is_empty(),
            "tidy problems:\n{}",
            problems.join("\n")
        );
        Ok(())
    }

    #[test]
    fn tidy_flags_a_file_without_doc_line() -> anyhow::Result<()> {
        let dir = std::env::temp_dir().join(format!("adacrop-tidy-{}", std::process::id()));
        let crates = dir.join("crates/x/src");
        std::fs::create_dir_all(&crates)?;
        std::fs::write(crates.join("good.rs"), "//! A good file.\nfn f() {}\n")?;
        std::fs::write(crates.join("bad.rs"), "// not a doc line\nfn f() {}\n")?;
        let problems = tidy(&dir)?;
        std::fs::remove_dir_all(&dir)?;
        assert_eq!(problems.len(), 1, "{problems:?}");
        assert!(problems[0].contains("bad.rs"));
        Ok(())
    }
}
