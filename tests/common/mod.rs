//! Helpers shared by the integration tests that drive the real `adacrop` binary (`tests/*.rs`
//! and, through `#[path]`, `crates/adacrop-cli/tests/*.rs`): run it, check that a failure is one
//! clear line, synthesise tiny datasets, snapshot output folders.

#![allow(dead_code)] // each test file uses a different subset

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Test result.
pub type R = Result<(), Box<dyn std::error::Error>>;
/// Fallible value.
pub type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// Run `adacrop args...` (stdout and stderr captured, no terminal: no progress bars).
pub fn adacrop(args: &[&str]) -> Res<Output> {
    Ok(Command::new(env!("CARGO_BIN_EXE_adacrop"))
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .output()?)
}

/// Run and require success; returns stdout.
pub fn ok(args: &[&str]) -> Res<String> {
    let out = adacrop(args)?;
    if !out.status.success() {
        return Err(format!(
            "adacrop {args:?} failed ({}):\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        )
        .into());
    }
    Ok(String::from_utf8(out.stdout)?)
}

/// Run and require failure; returns stderr.
pub fn fails(args: &[&str]) -> Res<String> {
    let out = adacrop(args)?;
    if out.status.success() {
        return Err(format!("adacrop {args:?} should have failed").into());
    }
    Ok(String::from_utf8_lossy(&out.stderr).into_owned())
}

/// Run and require a clean failure: a non-zero exit, and stderr exactly one line starting with
/// `error:` with no panic message or backtrace. Returns that line.
pub fn fails_cleanly(args: &[&str]) -> Res<String> {
    let out = adacrop(args)?;
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    if out.status.success() {
        return Err(format!("adacrop {args:?} should have failed; stderr:\n{stderr}").into());
    }
    if out.status.code() != Some(1) {
        return Err(format!(
            "adacrop {args:?}: exit status {} (not 1):\n{stderr}",
            out.status
        )
        .into());
    }
    let lower = stderr.to_lowercase();
    if lower.contains("panicked") || lower.contains("backtrace") || lower.contains("rust_backtrace")
    {
        return Err(format!("adacrop {args:?} panicked:\n{stderr}").into());
    }
    let lines: Vec<&str> = stderr.trim().lines().collect();
    if lines.len() != 1 || !lines[0].starts_with("error: ") {
        return Err(format!("adacrop {args:?}: expected one `error:` line, got:\n{stderr}").into());
    }
    Ok(lines[0].to_string())
}

/// A path as `&str` (temp paths are UTF-8 here).
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap_or_default()
}

/// Read a JSON file.
pub fn read_json(path: &Path) -> Res<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(serde_json::from_str(&text)?)
}

/// Every file under `dir` (relative path) with its bytes, to compare a folder before and after.
pub fn snapshot(dir: &Path) -> Res<BTreeMap<PathBuf, Vec<u8>>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d)? {
            let p = entry?.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir)?.to_path_buf();
                out.insert(rel, std::fs::read(&p)?);
            }
        }
    }
    Ok(out)
}

/// Render a tiny dataset of `domain` (supersample 1).
pub fn synth(domain: &str, frames: usize, splits: &str, seed: u64, out: &Path) -> R {
    let frames = frames.to_string();
    let seed = seed.to_string();
    ok(&[
        "synth",
        "--domain",
        domain,
        "--frames",
        &frames,
        "--seed",
        &seed,
        "--splits",
        splits,
        "--supersample",
        "1",
        "--out",
        s(out),
    ])?;
    Ok(())
}

/// A tiny source model in `root`: 4 early-corn frames of `seed` (2 in val) in `root/data`,
/// trained for one epoch with [`tiny_train_config`] into `root/run`. Returns both folders.
pub fn tiny_source(root: &Path, seed: u64) -> Res<(PathBuf, PathBuf)> {
    let data = root.join("data");
    synth("early-corn", 4, "val=2", seed, &data)?;
    let config = root.join("tiny.json");
    tiny_train_config(&config, 1)?;
    let run = root.join("run");
    ok(&[
        "train-source",
        "--data",
        s(&data),
        "--config",
        s(&config),
        "--out",
        s(&run),
    ])?;
    Ok((data, run))
}

/// A tiny source-training config: built-in encoder at 56x84, `epochs` epochs of batch 4.
pub fn tiny_train_config(path: &Path, epochs: usize) -> R {
    std::fs::write(
        path,
        format!(
            r#"{{"encoder": {{"name": "builtin", "weights": null, "input_size": [56, 84]}},
  "epochs": {epochs}, "batch_size": 4, "seed": 5}}"#
        ),
    )?;
    Ok(())
}

/// A tiny adaptation config: 3 stage-1 steps of 4 pairs, 2 stage-2 iterations of one epoch.
pub fn tiny_adapt_config(path: &Path) -> R {
    std::fs::write(
        path,
        r#"{"seed": 3,
  "stage1": {"steps": 3, "batch_pairs": 4},
  "stage2": {"iterations": 2, "epochs_per_iteration": 1, "batch_size": 4}}"#,
    )?;
    Ok(())
}

/// Mean L1 per keypoint from `adacrop eval --json` output.
pub fn eval_l1(json: &str) -> Res<[f64; 3]> {
    let v: serde_json::Value = serde_json::from_str(json)?;
    let kps = v["keypoints"].as_array().ok_or("eval JSON: no keypoints")?;
    if kps.len() != 3 {
        return Err(format!("eval JSON: {} keypoints", kps.len()).into());
    }
    let mut out = [0.0; 3];
    for (k, kp) in kps.iter().enumerate() {
        out[k] = kp["mean_l1_px"].as_f64().ok_or("eval JSON: mean_l1_px")?;
    }
    Ok(out)
}

/// Mean of three.
pub fn mean3(x: &[f64; 3]) -> f64 {
    (x[0] + x[1] + x[2]) / 3.0
}
