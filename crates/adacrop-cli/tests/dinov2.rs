//! The DINOv2 path end to end through the real binary: `cache -> train-source -> eval -> adapt ->
//! eval -> predict` with `--encoder dinov2 --weights` on the committed tiny random checkpoint
//! (`tests/fixtures/dinov2/dinov2_tiny_d32_l2_h2.safetensors`, width 32, 2 blocks), tiny
//! synthetic fields and a 56x84 encoder input (4x6 tokens).

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::path::{Path, PathBuf};

use common::{R, Res, ok, read_json, s, synth};

/// Encoder input: multiples of the patch size 14, the rig's aspect ratio roughly.
const INPUT_SIZE: &str = "56x84";

/// One epoch of batch 4; the encoder comes from the command line.
const TINY_SOURCE: &str = r#"{"epochs": 1, "batch_size": 4, "seed": 7}"#;

/// Gate always open, one stage-1 step, one stage-2 iteration of one epoch.
const TINY_ADAPT: &str = r#"{
  "seed": 3,
  "gate": {"vp_disparity_px": 0.0, "min_fraction": 0.0},
  "stage1": {"steps": 1, "batch_pairs": 2},
  "stage2": {"iterations": 1, "epochs_per_iteration": 1, "batch_size": 4}
}"#;

fn weights() -> Res<PathBuf> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/dinov2/dinov2_tiny_d32_l2_h2.safetensors");
    Ok(path.canonicalize()?)
}

/// The encoder flags every command that builds or checks an encoder takes.
fn encoder_flags(weights: &Path) -> Vec<String> {
    vec![
        "--encoder".into(),
        "dinov2".into(),
        "--weights".into(),
        s(weights).into(),
        "--input-size".into(),
        INPUT_SIZE.into(),
    ]
}

fn run(args: &[&str], encoder: &[String]) -> Res<String> {
    let mut all: Vec<&str> = args.to_vec();
    all.extend(encoder.iter().map(String::as_str));
    ok(&all)
}

/// `eval --json`: the mean L1 per keypoint, each finite.
fn eval_finite(checkpoint: &Path, data: &Path, encoder: &[String]) -> Res<[f64; 3]> {
    let out = run(
        &[
            "eval",
            "--checkpoint",
            s(checkpoint),
            "--data",
            s(data),
            "--metric",
            "all",
            "--json",
        ],
        encoder,
    )?;
    let json: serde_json::Value = serde_json::from_str(&out)?;
    assert_eq!(json["images"], 2, "{out}");
    assert!(
        json["encoder"]
            .as_str()
            .is_some_and(|e| e.starts_with("dinov2-") && e.ends_with("-56x84")),
        "{out}"
    );
    let l1 = common::eval_l1(&out)?;
    for v in l1 {
        assert!(v.is_finite() && v >= 0.0, "eval L1 {v}: {out}");
    }
    for kp in json["keypoints"].as_array().ok_or("keypoints")? {
        let median = kp["median_l1_px"].as_f64().ok_or("median")?;
        assert!(median.is_finite(), "{out}");
    }
    Ok(l1)
}

#[test]
fn dinov2_cache_train_eval_adapt_eval_predict() -> R {
    let tmp = tempfile::tempdir()?;
    let root = tmp.path();
    let weights = weights()?;
    let enc = encoder_flags(&weights);
    let src = root.join("src");
    let tgt = root.join("tgt");
    synth("early-corn", 6, "val=2", 3, &src)?;
    synth("late-brown-corn", 5, "adapt=3,val=2", 5, &tgt)?;

    // cache: every entry computed once (left, right, flipped), then all present.
    let first = run(&["cache", "--data", s(&src)], &enc)?;
    assert!(
        first.starts_with("computed 24 entries, 0 already present"),
        "{first}"
    );
    assert!(first.contains("encoder dinov2-"), "{first}");
    let again = run(&["cache", "--data", s(&src)], &enc)?;
    assert!(
        again.starts_with("computed 0 entries, 24 already present"),
        "{again}"
    );

    // train-source with the encoder from the command line.
    let cfg = root.join("source.json");
    std::fs::write(&cfg, TINY_SOURCE)?;
    let source = root.join("source");
    let out = run(
        &[
            "train-source",
            "--data",
            s(&src),
            "--config",
            s(&cfg),
            "--out",
            s(&source),
        ],
        &enc,
    )?;
    assert!(out.contains("trained 1 epochs"), "{out}");
    let meta = read_json(&source.join("checkpoint/checkpoint.json"))?;
    assert_eq!(meta["encoder_spec"]["name"], "dinov2", "{meta}");
    assert_eq!(meta["encoder_spec"]["weights"], s(&weights), "{meta}");
    assert_eq!(meta["encoder_id"]["name"], "dinov2", "{meta}");
    assert_eq!(meta["encoder_id"]["input_height"], 56);
    assert_eq!(meta["encoder_id"]["input_width"], 84);
    assert_eq!(meta["decoder"]["in_channels"], 32, "the fixture's width");
    let config = read_json(&source.join("config.json"))?;
    assert_eq!(config["encoder"]["name"], "dinov2");
    assert_eq!(config["encoder"]["input_size"], serde_json::json!([56, 84]));

    // eval: with the checkpoint's own encoder, and with the same one named on the command line.
    let before = eval_finite(&source, &src, &[])?;
    assert_eq!(eval_finite(&source, &src, &enc)?, before);

    // adapt: report.json and checkpoint/.
    let acfg = root.join("adapt.json");
    std::fs::write(&acfg, TINY_ADAPT)?;
    let adapted = root.join("adapted");
    let out = ok(&[
        "adapt",
        "--checkpoint",
        s(&source),
        "--target",
        s(&tgt),
        "--config",
        s(&acfg),
        "--out",
        s(&adapted),
        "--method",
        "geometric",
    ])?;
    assert!(out.contains("method geometric on 3 pairs"), "{out}");
    let report = read_json(&adapted.join("report.json"))?;
    assert_eq!(report["method"], "geometric", "{report}");
    assert!(adapted.join("checkpoint/checkpoint.json").is_file());
    assert!(adapted.join("checkpoint/decoder.safetensors").is_file());
    let adapted_meta = read_json(&adapted.join("checkpoint/checkpoint.json"))?;
    assert_eq!(adapted_meta["encoder_id"], meta["encoder_id"]);

    // eval of the adapted checkpoint on the target's labelled val split.
    eval_finite(&adapted, &tgt, &enc)?;

    // predict: one entry per image of the split (left and right), with the latency summary.
    let pred = root.join("pred");
    let out = run(
        &[
            "predict",
            "--checkpoint",
            s(&adapted),
            "--data",
            s(&tgt),
            "--split",
            "val",
            "--out",
            s(&pred),
            "--latency",
        ],
        &enc,
    )?;
    assert!(out.contains("4 predictions"), "{out}");
    assert!(out.contains("latency"), "{out}");
    let json = read_json(&pred.join("predictions.json"))?;
    assert!(
        json["encoder"]
            .as_str()
            .is_some_and(|e| e.starts_with("dinov2-")),
        "{json}"
    );
    let images = json["images"].as_array().ok_or("images")?;
    assert_eq!(images.len(), 4);
    for image in images {
        let kps = image["keypoints"].as_object().ok_or("keypoints")?;
        assert_eq!(kps.len(), 3, "{image}");
        for c in image["confidence"].as_array().ok_or("confidence")? {
            assert!(c.as_f64().is_some_and(f64::is_finite), "{image}");
        }
        let name = format!(
            "{}_{}.png",
            image["frame_id"].as_str().ok_or("frame_id")?,
            image["side"].as_str().ok_or("side")?
        );
        assert!(pred.join("overlays").join(&name).is_file(), "{name}");
    }
    let latency = &json["latency"];
    assert_eq!(latency["frames"], 4, "{latency}");
    assert_eq!(latency["batch"], 1, "{latency}");
    for part in ["encoder_ms", "decoder_ms", "codec_geometry_ms", "total_ms"] {
        let p = &latency[part];
        let (p50, p99, max) = (
            p["p50"].as_f64().ok_or("p50")?,
            p["p99"].as_f64().ok_or("p99")?,
            p["max"].as_f64().ok_or("max")?,
        );
        assert!(
            p50.is_finite() && p50 >= 0.0 && p50 <= p99 && p99 <= max && max.is_finite(),
            "{part}: {p}"
        );
    }

    // Loose image files take the same path; without --latency there is no `latency` key.
    let first = images[0]["image"].as_str().ok_or("image")?;
    let loose = tgt.join(first);
    let pred_files = root.join("pred-files");
    let args = [
        "predict",
        "--checkpoint",
        s(&adapted),
        "--images",
        s(&loose),
        "--out",
        s(&pred_files),
    ];
    let out = run(&[&args[..], &["--latency"]].concat(), &[])?;
    assert!(out.contains("1 predictions"), "{out}");
    let json = read_json(&pred_files.join("predictions.json"))?;
    assert_eq!(json["latency"]["frames"], 1, "{json}");
    run(&args, &[])?;
    let json = read_json(&pred_files.join("predictions.json"))?;
    assert!(json.get("latency").is_none(), "{json}");
    Ok(())
}

#[test]
fn demo_with_a_missing_dinov2_checkpoint_fails_before_any_work() -> R {
    let tmp = tempfile::tempdir()?;
    let out = tmp.path().join("demo");
    let missing = tmp.path().join("nowhere/model.safetensors");
    let err = common::fails_cleanly(&[
        "demo",
        "--quick",
        "--out",
        s(&out),
        "--encoder",
        "dinov2-small",
        "--weights",
        s(&missing),
        "--input-size",
        "224x308",
    ])?;
    assert!(err.contains("nowhere/model.safetensors"), "{err}");
    assert!(!out.exists(), "the output folder was created");
    // A checkpoint whose width is not the size name's is refused as well.
    let err = common::fails_cleanly(&[
        "demo",
        "--quick",
        "--out",
        s(&out),
        "--encoder",
        "dinov2-small",
        "--weights",
        s(&weights()?),
    ])?;
    assert!(err.contains("dinov2-small"), "{err}");
    assert!(!out.exists(), "the output folder was created");
    Ok(())
}
