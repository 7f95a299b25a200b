//! Integration tests of `adacrop train-source`, `eval` and `predict` driving the real binary on
//! a tiny synthetic early-corn set (6 frames, encoder input 56x84, 2 epochs).

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::path::PathBuf;

use common::{R, fails, ok, read_json, s};

struct Trained {
    _tmp: tempfile::TempDir,
    root: PathBuf,
    data: PathBuf,
    run: PathBuf,
}

const TINY_CONFIG: &str = r#"{
  "encoder": {"name": "builtin", "weights": null, "input_size": [56, 84]},
  "epochs": 2,
  "batch_size": 4,
  "seed": 7
}"#;

/// Synthesize a tiny dataset and train on it.
fn trained() -> Result<Trained, Box<dyn std::error::Error>> {
    let tmp = tempfile::tempdir()?;
    let root = tmp.path().to_path_buf();
    let data = root.join("data");
    ok(&[
        "synth",
        "--domain",
        "early-corn",
        "--frames",
        "6",
        "--seed",
        "3",
        "--splits",
        "val=2",
        "--supersample",
        "1",
        "--out",
        s(&data),
    ])?;
    let config = root.join("tiny.json");
    std::fs::write(&config, TINY_CONFIG)?;
    let run = root.join("runs").join("tiny");
    ok(&[
        "train-source",
        "--data",
        s(&data),
        "--config",
        s(&config),
        "--out",
        s(&run),
    ])?;
    Ok(Trained {
        _tmp: tmp,
        root,
        data,
        run,
    })
}

#[test]
fn train_eval_predict_workflow() -> R {
    let t = trained()?;
    // Run folder.
    for f in [
        "config.json",
        "encoder.json",
        "log.json",
        "loss.png",
        "checkpoint/checkpoint.json",
        "checkpoint/decoder.safetensors",
        "state/state.json",
    ] {
        assert!(t.run.join(f).is_file(), "{f} missing from the run folder");
    }
    let config = read_json(&t.run.join("config.json"))?;
    assert_eq!(config["epochs"], 2);
    assert_eq!(config["seed"], 7);
    assert_eq!(
        config["flip"], true,
        "defaults are resolved into config.json"
    );
    let encoder = read_json(&t.run.join("encoder.json"))?;
    assert_eq!(encoder["name"], "builtin");
    assert_eq!(encoder["input_height"], 56);
    let log = read_json(&t.run.join("log.json"))?;
    let epochs = log["epochs"].as_array().ok_or("epochs")?;
    assert_eq!(epochs.len(), 2);
    assert_eq!(log["train_samples"], 8);
    for e in epochs {
        let loss = e["train_loss"].as_f64().ok_or("loss")?;
        assert!(loss.is_finite() && loss > 0.0);
        for v in e["val_l1_px"].as_array().ok_or("val")? {
            let v = v.as_f64().ok_or("val value")?;
            assert!(v.is_finite() && (0.0..1000.0).contains(&v), "val L1 {v}");
        }
    }
    let best = log["best_epoch"].as_u64().ok_or("best epoch")? as usize;
    let best_l1 = epochs[best - 1]["val_l1_px"]
        .as_array()
        .ok_or("best val")?
        .clone();

    // eval --json: stable keys, and the same numbers as the best epoch's validation.
    let out = ok(&[
        "eval",
        "--checkpoint",
        s(&t.run),
        "--data",
        s(&t.data),
        "--metric",
        "all",
        "--json",
    ])?;
    let eval: serde_json::Value = serde_json::from_str(&out)?;
    for key in [
        "checkpoint",
        "data",
        "split",
        "encoder",
        "images",
        "keypoints",
    ] {
        assert!(eval.get(key).is_some(), "eval JSON lacks `{key}`");
    }
    assert_eq!(eval["split"], "val");
    assert_eq!(eval["images"], 2);
    let kps = eval["keypoints"].as_array().ok_or("keypoints")?;
    let names: Vec<&str> = kps.iter().filter_map(|k| k["name"].as_str()).collect();
    assert_eq!(
        names,
        ["vanishing_point", "left_intercept", "right_intercept"]
    );
    for (k, kp) in kps.iter().enumerate() {
        let mean = kp["mean_l1_px"].as_f64().ok_or("mean")?;
        let logged = best_l1[k].as_f64().ok_or("logged")?;
        assert!(
            (mean - logged).abs() < 1e-3,
            "eval {mean} vs training val {logged}"
        );
        assert!(kp["median_l1_px"].as_f64().is_some());
        let pck: Vec<f64> = kp["pck"]
            .as_array()
            .ok_or("pck")?
            .iter()
            .filter_map(|p| p["fraction"].as_f64())
            .collect();
        assert_eq!(pck.len(), 3);
        assert!(
            pck.windows(2).all(|w| w[0] <= w[1]),
            "PCK grows with the threshold"
        );
    }

    // The table, and overlays.
    let overlays = t.root.join("overlays");
    let table = ok(&[
        "eval",
        "--checkpoint",
        s(&t.run),
        "--data",
        s(&t.data),
        "--metric",
        "l1",
        "--overlays",
        s(&overlays),
    ])?;
    assert!(
        table.contains("Vanishing point") && table.contains("Right intercept"),
        "{table}"
    );
    let vp_mean = kps[0]["mean_l1_px"].as_f64().ok_or("vp")?;
    assert!(
        table.contains(&format!("{vp_mean:.2}")),
        "table lacks the VP mean {vp_mean:.2}:\n{table}"
    );
    assert!(!table.contains("PCK"), "--metric l1 prints no PCK");
    let pngs = std::fs::read_dir(&overlays)?.count();
    assert_eq!(pngs, 2);

    // predict on the dataset: left and right of both val frames.
    let pred_dir = t.root.join("pred");
    ok(&[
        "predict",
        "--checkpoint",
        s(&t.run),
        "--data",
        s(&t.data),
        "--out",
        s(&pred_dir),
    ])?;
    let pred = read_json(&pred_dir.join("predictions.json"))?;
    let images = pred["images"].as_array().ok_or("images")?;
    assert_eq!(images.len(), 4);
    for p in images {
        for key in [
            "frame_id",
            "side",
            "keypoints",
            "confidence",
            "heading_deg",
            "lateral_offset_m",
        ] {
            assert!(p.get(key).is_some(), "prediction lacks `{key}`");
        }
        let bottom = p["keypoints"]["left_intercept"][1].as_f64().ok_or("v")?;
        assert!(
            (bottom - 223.0).abs() < 1e-9,
            "intercepts lie on the bottom row"
        );
    }
    assert_eq!(std::fs::read_dir(pred_dir.join("overlays"))?.count(), 4);

    // predict on loose images, with a rig for the navigation output.
    let a = t.data.join("left/000000.png");
    let b = t.data.join("left/000001.png");
    let rig = t.root.join("rig.json");
    let dataset = read_json(&t.data.join("dataset.json"))?;
    std::fs::write(&rig, serde_json::to_string(&dataset["rig"])?)?;
    let files_dir = t.root.join("pred-files");
    ok(&[
        "predict",
        "--checkpoint",
        s(&t.run),
        "--images",
        s(&a),
        s(&b),
        "--rig",
        s(&rig),
        "--out",
        s(&files_dir),
    ])?;
    let pred = read_json(&files_dir.join("predictions.json"))?;
    assert_eq!(pred["images"].as_array().map(Vec::len), Some(2));

    // --resume of a finished run trains nothing more and keeps the log.
    ok(&[
        "train-source",
        "--data",
        s(&t.data),
        "--out",
        s(&t.run),
        "--resume",
    ])?;
    let again = read_json(&t.run.join("log.json"))?;
    assert_eq!(again["epochs"], log["epochs"]);
    Ok(())
}

#[test]
fn clear_errors_for_bad_config_encoder_and_camera() -> R {
    let t = trained()?;
    // A config error names the field.
    let bad = t.root.join("bad.json");
    std::fs::write(&bad, r#"{"epochs": 0}"#)?;
    let err = fails(&[
        "train-source",
        "--data",
        s(&t.data),
        "--config",
        s(&bad),
        "--out",
        s(&t.root.join("x")),
    ])?;
    assert!(err.contains("`epochs`"), "{err}");
    std::fs::write(&bad, r#"{"optimizer": {"lr": 0.1, "momentum": 0.9}}"#)?;
    let err = fails(&[
        "train-source",
        "--data",
        s(&t.data),
        "--config",
        s(&bad),
        "--out",
        s(&t.root.join("x")),
    ])?;
    assert!(err.contains("momentum"), "{err}");

    // Another encoder (input size) than the checkpoint's.
    let err = fails(&[
        "eval",
        "--checkpoint",
        s(&t.run),
        "--data",
        s(&t.data),
        "--encoder",
        "builtin",
        "--input-size",
        "70x98",
    ])?;
    assert!(err.contains("encoder"), "{err}");

    // A dataset from another camera (focal length changed).
    let path = t.data.join("dataset.json");
    let mut dataset = read_json(&path)?;
    dataset["rig"]["camera"]["fx"] = serde_json::json!(160.0);
    std::fs::write(&path, serde_json::to_string(&dataset)?)?;
    let err = fails(&["eval", "--checkpoint", s(&t.run), "--data", s(&t.data)])?;
    assert!(err.contains("camera") && err.contains("fx"), "{err}");

    // An image of another size.
    let small = t.root.join("small.png");
    image::RgbImage::new(160, 112).save(&small)?;
    let err = fails(&[
        "predict",
        "--checkpoint",
        s(&t.run),
        "--images",
        s(&small),
        "--out",
        s(&t.root.join("p")),
    ])?;
    assert!(err.contains("160x112"), "{err}");
    Ok(())
}
