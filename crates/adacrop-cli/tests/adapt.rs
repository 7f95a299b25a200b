//! Integration tests of `adacrop adapt` driving the real binary: a tiny early-corn source
//! (encoder input 56x84, 2 epochs) adapted to a tiny late-brown-corn target — run folder, report,
//! plots, table, source bytes unchanged, resume after a stop, method and config errors, camera
//! mismatch refused, monocular target.

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::path::{Path, PathBuf};

use common::{R, fails, ok, s};

const TINY_SOURCE: &str = r#"{
  "encoder": {"name": "builtin", "weights": null, "input_size": [56, 84]},
  "epochs": 2,
  "batch_size": 4,
  "seed": 7
}"#;

/// Gate always open, few steps.
const TINY_ADAPT: &str = r#"{
  "gate": {"vp_disparity_px": 0.0, "min_fraction": 0.0},
  "stage1": {"steps": 4, "batch_pairs": 4},
  "stage2": {"iterations": 2, "epochs_per_iteration": 1, "batch_size": 4}
}"#;

fn synth(domain: &str, frames: &str, splits: &str, out: &Path, rig: Option<&Path>) -> R {
    let mut args = vec![
        "synth",
        "--domain",
        domain,
        "--frames",
        frames,
        "--seed",
        "5",
        "--splits",
        splits,
        "--supersample",
        "1",
        "--out",
        s(out),
    ];
    if let Some(rig) = rig {
        args.extend_from_slice(&["--rig", s(rig)]);
    }
    ok(&args)?;
    Ok(())
}

fn files(dir: &Path) -> Result<Vec<(PathBuf, Vec<u8>)>, std::io::Error> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        if e.file_type()?.is_file() {
            out.push((e.path(), std::fs::read(e.path())?));
        }
    }
    out.sort();
    Ok(out)
}

#[test]
fn adapt_cli_end_to_end() -> R {
    let tmp = tempfile::tempdir()?;
    let root = tmp.path();
    let src = root.join("src");
    let tgt = root.join("tgt");
    synth("early-corn", "6", "val=2", &src, None)?;
    synth("late-brown-corn", "7", "adapt=5,val=2", &tgt, None)?;
    let cfg = root.join("source.json");
    std::fs::write(&cfg, TINY_SOURCE)?;
    let source = root.join("source");
    ok(&[
        "train-source",
        "--data",
        s(&src),
        "--config",
        s(&cfg),
        "--out",
        s(&source),
    ])?;
    let source_ckpt = source.join("checkpoint");
    let before = files(&source_ckpt)?;
    let acfg = root.join("adapt.json");
    std::fs::write(&acfg, TINY_ADAPT)?;

    // Oracle run (labels every iteration), stopped after stage 1 + iteration 1, then resumed.
    let out = root.join("oracle");
    let args = |extra: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = [
            "adapt",
            "--checkpoint",
            s(&source),
            "--target",
            s(&tgt),
            "--out",
            s(&out),
            "--eval",
            s(&tgt),
        ]
        .iter()
        .map(|x| x.to_string())
        .collect();
        a.extend(extra.iter().map(|x| x.to_string()));
        a
    };
    let run = |extra: &[&str]| -> Result<String, Box<dyn std::error::Error>> {
        let a = args(extra);
        let r: Vec<&str> = a.iter().map(String::as_str).collect();
        ok(&r)
    };
    run(&[
        "--config",
        s(&acfg),
        "--method",
        "oracle",
        "--stop-after-steps",
        "2",
    ])?;
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json"))?)?;
    assert_eq!(report["iterations"].as_array().map(Vec::len), Some(1));
    let stdout = run(&["--resume"])?;
    assert!(stdout.contains("iteration 2:"), "{stdout}");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json"))?)?;
    assert_eq!(report["method"], "oracle");
    assert_eq!(report["iterations"].as_array().map(Vec::len), Some(2));
    assert_eq!(report["pairs"], 5);
    // before, AdaBN, 2 iterations (oracle skips stage 1).
    let steps: Vec<&str> = report["eval"]
        .as_array()
        .map(|a| a.iter().filter_map(|e| e["after"].as_str()).collect())
        .unwrap_or_default();
    assert_eq!(steps, ["before", "AdaBN", "iteration 1", "iteration 2"]);
    for name in [
        "config.json",
        "table.md",
        "labels.png",
        "checkpoint/checkpoint.json",
        "checkpoint/decoder.safetensors",
    ] {
        assert!(out.join(name).is_file(), "{name} missing");
    }
    let table = std::fs::read_to_string(out.join("table.md"))?;
    assert!(table.contains("| Vanishing point |"), "{table}");
    // The adapted checkpoint loads in `eval`.
    let e = ok(&[
        "eval",
        "--checkpoint",
        s(&out),
        "--data",
        s(&tgt),
        "--metric",
        "l1",
    ])?;
    assert!(!e.is_empty());

    // Geometric with stage 1 forced: the stage-1 curve and its plot exist.
    let geo = root.join("geo");
    ok(&[
        "adapt",
        "--checkpoint",
        s(&source),
        "--target",
        s(&tgt),
        "--config",
        s(&acfg),
        "--out",
        s(&geo),
    ])?;
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(geo.join("report.json"))?)?;
    assert_eq!(report["stage1"]["status"], "ran");
    assert_eq!(report["stage1"]["steps"].as_array().map(Vec::len), Some(4));
    assert!(report["gate"]["fraction"].as_f64().is_some_and(|f| f > 0.0));
    assert!(geo.join("stage1.png").is_file());

    // The source checkpoint never changed.
    assert_eq!(files(&source_ckpt)?, before);

    // Errors: unknown method, unknown config field (named), existing run without --resume.
    let err = fails(&[
        "adapt",
        "--checkpoint",
        s(&source),
        "--target",
        s(&tgt),
        "--out",
        s(&root.join("x")),
        "--method",
        "tent",
    ])?;
    assert!(err.contains("tent"), "{err}");
    let bad = root.join("bad.json");
    std::fs::write(&bad, r#"{"stage1": {"tether": 1}}"#)?;
    let err = fails(&[
        "adapt",
        "--checkpoint",
        s(&source),
        "--target",
        s(&tgt),
        "--out",
        s(&root.join("y")),
        "--config",
        s(&bad),
    ])?;
    assert!(err.contains("tether"), "{err}");
    let err = fails(&[
        "adapt",
        "--checkpoint",
        s(&source),
        "--target",
        s(&tgt),
        "--out",
        s(&geo),
    ])?;
    assert!(err.contains("--resume"), "{err}");

    // A target with another camera is refused.
    let rig = root.join("rig.json");
    std::fs::write(
        &rig,
        r#"{"camera": {"width": 320, "height": 224, "fx": 150.0, "fy": 150.0, "cx": 160.0, "cy": 112.0, "baseline_m": 0.12},
            "mount": {"height_m": 0.35, "tilt_down_deg": 5.0},
            "field": {"row_spacing_m": 0.76, "robot_width_m": 0.32}}"#,
    )?;
    let other = root.join("other");
    synth("late-brown-corn", "3", "adapt=3", &other, Some(&rig))?;
    let err = fails(&[
        "adapt",
        "--checkpoint",
        s(&source),
        "--target",
        s(&other),
        "--out",
        s(&root.join("z")),
    ])?;
    assert!(err.contains("target"), "{err}");

    // A monocular target: stage 1 and the disparity constraint are skipped, and it says so.
    let mono_rig = root.join("mono.json");
    std::fs::write(
        &mono_rig,
        r#"{"camera": {"width": 320, "height": 224, "fx": 177.0, "fy": 177.0, "cx": 160.0, "cy": 112.0},
            "mount": {"height_m": 0.35, "tilt_down_deg": 5.0},
            "field": {"row_spacing_m": 0.76, "robot_width_m": 0.32}}"#,
    )?;
    let mono = root.join("mono");
    synth("late-brown-corn", "3", "adapt=3", &mono, Some(&mono_rig))?;
    let mono_out = root.join("mono-run");
    let stdout = ok(&[
        "adapt",
        "--checkpoint",
        s(&source),
        "--target",
        s(&mono),
        "--config",
        s(&acfg),
        "--out",
        s(&mono_out),
    ])?;
    assert!(stdout.contains("monocular"), "{stdout}");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(mono_out.join("report.json"))?)?;
    assert_eq!(report["stereo"], false);
    assert!(
        report["stage1"]["status"]
            .as_str()
            .is_some_and(|s| s.contains("monocular"))
    );
    Ok(())
}
