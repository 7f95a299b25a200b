//! Integration tests of `adacrop inspect`, driving the real binary: the paper's parameter counts
//! for a fresh decoder and for a saved checkpoint, and clear errors.

use std::path::Path;
use std::process::{Command, Output};

use adacrop_geometry::Intrinsics;
use adacrop_model::backend::default_device;
use adacrop_model::checkpoint::{CheckpointMeta, save_checkpoint};
use adacrop_model::codec::HeatmapCodecConfig;
use adacrop_model::decoder::KeypointDecoderConfig;
use adacrop_model::encoder::{EncoderId, EncoderSpec};
use serde_json::Value;

type TestResult = Result<(), Box<dyn std::error::Error>>;

fn adacrop(args: &[&str]) -> Result<Output, std::io::Error> {
    Command::new(env!("CARGO_BIN_EXE_adacrop"))
        .args(args)
        .output()
}

fn inspect_json(extra: &[&str]) -> Result<Value, Box<dyn std::error::Error>> {
    let mut args = vec!["inspect", "--json"];
    args.extend_from_slice(extra);
    let out = adacrop(&args)?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "adacrop {args:?} failed: {stderr}");
    Ok(serde_json::from_slice(&out.stdout)?)
}

fn count(report: &Value, key: &str) -> Option<u64> {
    report["param_counts"][key].as_u64()
}

fn phase<'a>(report: &'a Value, name: &str) -> Option<&'a Value> {
    report["phases"]
        .as_array()?
        .iter()
        .find(|p| p["name"] == name)
}

/// The counts the paper reports for the D = 384 decoder.
fn assert_paper_counts(report: &Value) -> TestResult {
    assert_eq!(count(report, "block1"), Some(590_336));
    assert_eq!(count(report, "block2"), Some(110_848));
    assert_eq!(count(report, "head"), Some(195));
    assert_eq!(count(report, "total"), Some(590_336 + 110_848 + 195));
    assert_eq!(report["paper_stage2_without_head"].as_u64(), Some(111_360));
    let stage2 = phase(report, "adapt-stage2").ok_or("no adapt-stage2 phase")?;
    assert_eq!(stage2["params"].as_u64(), Some(111_555));
    let tensors: Vec<&str> = stage2["tensors"]
        .as_array()
        .ok_or("no tensors")?
        .iter()
        .filter_map(Value::as_str)
        .collect();
    // Stage 2 updates block-1 batch norms but never block-1 convolutions.
    assert!(tensors.contains(&"block1.bn1.gamma") && tensors.contains(&"block1.bn2.beta"));
    assert!(tensors.contains(&"head.bias") && tensors.contains(&"block2.conv1.weight"));
    assert!(
        !tensors.iter().any(|t| t.starts_with("block1.conv")),
        "{tensors:?}"
    );
    for name in ["source", "adapt-stage1"] {
        let p = phase(report, name).ok_or("missing phase")?;
        assert_eq!(p["params"].as_u64(), Some(701_379), "{name}");
    }
    // The parameter list adds up to the total and excludes running statistics.
    let params = report["parameters"].as_array().ok_or("no parameters")?;
    let sum: u64 = params
        .iter()
        .filter_map(|p| p["num_elements"].as_u64())
        .sum();
    assert_eq!(Some(sum), count(report, "total"));
    assert!(
        !params
            .iter()
            .any(|p| p["path"].as_str().is_some_and(|s| s.contains("running")))
    );
    Ok(())
}

#[test]
fn fresh_builtin_decoder_has_the_papers_counts() -> TestResult {
    let report = inspect_json(&["--encoder", "builtin"])?;
    assert_eq!(report["origin"], "fresh");
    assert_eq!(report["feature_dim"].as_u64(), Some(384));
    assert_eq!(report["token_grid"], serde_json::json!([16, 22]));
    assert_eq!(report["heatmap_size"], serde_json::json!([64, 88]));
    assert_paper_counts(&report)?;
    // The table names the same numbers.
    let out = adacrop(&["inspect"])?;
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout)?;
    for needle in [
        "590,336",
        "110,848",
        "195",
        "111,555",
        "111,360",
        "adapt-stage2",
    ] {
        assert!(text.contains(needle), "missing {needle} in\n{text}");
    }
    Ok(())
}

#[test]
fn input_size_changes_the_grid_not_the_counts() -> TestResult {
    let report = inspect_json(&["--encoder", "builtin", "--input-size", "224x224"])?;
    assert_eq!(report["token_grid"], serde_json::json!([16, 16]));
    assert_eq!(report["heatmap_size"], serde_json::json!([64, 64]));
    assert_paper_counts(&report)
}

fn save_run(run: &Path, d: usize) -> TestResult {
    save_run_of(run, d, false)
}

/// A checkpoint of a fresh decoder for D = `d`; `composed`: with a VP and a left trunk
/// (adapt's transfer).
fn save_run_of(run: &Path, d: usize, composed: bool) -> TestResult {
    let config = KeypointDecoderConfig::new().with_in_channels(d);
    let mut decoder = config.init(&default_device());
    if composed {
        decoder = decoder
            .with_vp_of(&config.init(&default_device()))
            .and_then(|d| d.with_keypoint_of(1, &config.init(&default_device())))
            .ok_or("same architecture")?;
    }
    let encoder_id = EncoderId {
        name: "builtin".into(),
        weights_hash: "test".into(),
        input_height: 224,
        input_width: 308,
    };
    let camera = Intrinsics {
        width: 320,
        height: 224,
        fx: 177.0,
        fy: 177.0,
        cx: 160.0,
        cy: 112.0,
    };
    let meta = CheckpointMeta::new(
        config,
        HeatmapCodecConfig::new((320, 224), (64, 88)),
        encoder_id,
        EncoderSpec::default(),
        camera,
    );
    save_checkpoint(&run.join("checkpoint"), &decoder, &meta)?;
    Ok(())
}

#[test]
fn checkpoint_counts_come_from_the_saved_decoder() -> TestResult {
    let dir = tempfile::tempdir()?;
    let run384 = dir.path().join("run384");
    save_run(&run384, 384)?;
    let run384_arg = run384.to_string_lossy().into_owned();
    let report = inspect_json(&["--checkpoint", &run384_arg])?;
    assert_eq!(report["origin"], "checkpoint");
    assert_eq!(report["encoder"]["weights_hash"], "test");
    assert_paper_counts(&report)?;

    // A wider encoder (D = 768): only the first convolution grows.
    let run768 = dir.path().join("run768");
    save_run(&run768, 768)?;
    let run768_arg = run768.join("checkpoint").to_string_lossy().into_owned();
    let report = inspect_json(&["--checkpoint", &run768_arg])?;
    assert_eq!(report["feature_dim"].as_u64(), Some(768));
    assert_eq!(
        count(&report, "block1"),
        Some(768 * 128 * 9 + 128 * 128 * 9 + 512)
    );
    assert_eq!(count(&report, "block2"), Some(110_848));
    let stage2 = phase(&report, "adapt-stage2").ok_or("no stage 2")?;
    assert_eq!(stage2["params"].as_u64(), Some(111_555));
    Ok(())
}

/// A composed checkpoint: the paper's counts for the main trunk, the other trunks named beside
/// them, and training phases that never update them.
#[test]
fn a_composed_checkpoint_names_its_trunks() -> TestResult {
    let dir = tempfile::tempdir()?;
    let run = dir.path().join("composed");
    save_run_of(&run, 384, true)?;
    let arg = run.to_string_lossy().into_owned();
    let report = inspect_json(&["--checkpoint", &arg])?;
    assert_eq!(report["decoder"]["vp_trunk"], true);
    assert_eq!(report["decoder"]["left_trunk"], true);
    assert_eq!(report["decoder"]["right_trunk"], false);
    assert_eq!(count(&report, "block1"), Some(590_336));
    assert_eq!(count(&report, "total"), Some(3 * (590_336 + 110_848 + 195)));
    let stage2 = phase(&report, "adapt-stage2").ok_or("no adapt-stage2 phase")?;
    assert_eq!(stage2["params"].as_u64(), Some(111_555));
    let out = adacrop(&["inspect", "--checkpoint", &arg])?;
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("VP + left trunk (other models')") && text.contains("1,402,758"),
        "{text}"
    );
    assert!(text.contains("2,104,137"), "{text}");
    assert!(
        text.contains("the VP and left from other models' trunks"),
        "{text}"
    );
    Ok(())
}

#[test]
fn errors_are_one_clear_line() -> TestResult {
    let dir = tempfile::tempdir()?;
    let missing = dir.path().to_string_lossy().into_owned();
    for (args, needle) in [
        (
            vec!["inspect", "--checkpoint", missing.as_str()],
            "checkpoint.json",
        ),
        (vec!["inspect", "--encoder", "dinov2-small"], "--weights"),
        (vec!["inspect", "--encoder", "resnet"], "unknown encoder"),
    ] {
        let out = adacrop(&args)?;
        assert!(!out.status.success(), "{args:?} succeeded");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(needle), "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    }
    Ok(())
}
