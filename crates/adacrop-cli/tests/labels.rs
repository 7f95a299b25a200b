//! `adacrop labels export` / `labels import` end to end on a tiny synthetic dataset: export the
//! labels, clear them, import them back (CVAT and Label Studio), and the errors and reports of
//! hand-made files.

use std::path::Path;
use std::process::{Command, Output};

type TestResult = Result<(), Box<dyn std::error::Error>>;

const TINY_RIG: &str = r#"{
  "camera": {"width": 96, "height": 64, "fx": 53.0, "fy": 53.0, "cx": 47.5, "cy": 31.5, "baseline_m": 0.12},
  "mount": {"height_m": 0.35, "tilt_down_deg": 5.0},
  "field": {"row_spacing_m": 0.76, "robot_width_m": 0.32}
}"#;

fn adacrop(args: &[&str]) -> std::io::Result<Output> {
    Command::new(env!("CARGO_BIN_EXE_adacrop"))
        .args(args)
        .output()
}

fn ok(o: &Output, what: &str) -> Result<String, String> {
    if o.status.success() {
        Ok(String::from_utf8_lossy(&o.stdout).into_owned())
    } else {
        Err(format!(
            "{what} failed: {}",
            String::from_utf8_lossy(&o.stderr)
        ))
    }
}

/// A 6-frame synthetic dataset in `dir/data`.
fn synth(dir: &Path) -> Result<String, Box<dyn std::error::Error>> {
    let rig = dir.join("rig.json");
    std::fs::write(&rig, TINY_RIG)?;
    let data = dir.join("data");
    let o = adacrop(&[
        "synth",
        "--domain",
        "early-corn",
        "--frames",
        "6",
        "--seed",
        "4",
        "--rig",
        rig.to_str().ok_or("path")?,
        "--splits",
        "val=3,adapt=2",
        "--out",
        data.to_str().ok_or("path")?,
    ])?;
    ok(&o, "synth")?;
    Ok(data.to_str().ok_or("path")?.to_string())
}

fn read(data: &str) -> Result<serde_json::Value, Box<dyn std::error::Error>> {
    Ok(serde_json::from_str(&std::fs::read_to_string(
        Path::new(data).join("dataset.json"),
    )?)?)
}

fn clear_labels(data: &str) -> TestResult {
    let mut v = read(data)?;
    for f in v["frames"].as_array_mut().ok_or("frames")? {
        f["keypoints"] = serde_json::Value::Null;
    }
    std::fs::write(
        Path::new(data).join("dataset.json"),
        serde_json::to_string_pretty(&v)?,
    )?;
    Ok(())
}

/// The largest difference between the left labels of two dataset.json documents, px.
fn max_left_difference(a: &serde_json::Value, b: &serde_json::Value) -> Result<f64, String> {
    let (fa, fb) = (
        a["frames"].as_array().ok_or("frames")?,
        b["frames"].as_array().ok_or("frames")?,
    );
    assert_eq!(fa.len(), fb.len());
    let mut worst = 0.0f64;
    for (x, y) in fa.iter().zip(fb) {
        for key in ["vanishing_point", "left_intercept", "right_intercept"] {
            for i in 0..2 {
                let p = x["keypoints"]["left"][key][i]
                    .as_f64()
                    .ok_or("label missing")?;
                let q = y["keypoints"]["left"][key][i]
                    .as_f64()
                    .ok_or("label missing")?;
                worst = worst.max((p - q).abs());
            }
        }
    }
    Ok(worst)
}

#[test]
fn export_clear_import_gives_the_labels_back() -> TestResult {
    let dir = tempfile::tempdir()?;
    let data = synth(dir.path())?;
    let original = read(&data)?;
    for (format, file) in [("cvat", "rows.xml"), ("label-studio", "rows.json")] {
        let file = dir.path().join(file);
        let file = file.to_str().ok_or("path")?;
        let out = ok(
            &adacrop(&[
                "labels", "export", "--format", format, "--data", &data, "--out", file,
            ])?,
            "export",
        )?;
        assert!(
            out.contains("wrote 6 images (6 labelled, 0 without rows)"),
            "{out}"
        );
        clear_labels(&data)?;
        let out = ok(
            &adacrop(&[
                "labels", "import", "--format", format, file, "--data", &data,
            ])?,
            "import",
        )?;
        assert!(out.contains("6 labelled"), "{out}");
        assert!(out.contains("0 not in the dataset"), "{out}");
        let imported = read(&data)?;
        let worst = max_left_difference(&original, &imported)?;
        assert!(worst < 1e-6, "{format}: labels differ by {worst} px");
        // The dataset is still valid for every other command.
        ok(
            &adacrop(&[
                "show",
                "--data",
                &data,
                "--frames",
                "0",
                "--out",
                dir.path().join("show").to_str().ok_or("path")?,
            ])?,
            "show",
        )?;
    }
    Ok(())
}

#[test]
fn unknown_images_are_reported_and_one_row_is_an_error() -> TestResult {
    let dir = tempfile::tempdir()?;
    let data = synth(dir.path())?;
    // Frame 000001 gets rows (tool pixels: the image spans [0, 96] x [0, 64]), a stranger is
    // reported, an empty image is left alone.
    let good = r#"<annotations><version>1.1</version>
  <image id="0" name="000001.png" width="96" height="64">
    <polyline label="left_row" points="10.5,63.5;40.5,33.5"/>
    <polyline label="right_row" points="90.5,63.5;60.5,33.5"/>
  </image>
  <image id="1" name="elsewhere/zzz.png" width="96" height="64">
    <polyline label="left_row" points="10.5,63.5;40.5,33.5"/>
  </image>
  <image id="2" name="left/000002.png" width="96" height="64"/>
</annotations>"#;
    let file = dir.path().join("a.xml");
    std::fs::write(&file, good)?;
    let before = read(&data)?;
    let out = ok(
        &adacrop(&[
            "labels",
            "import",
            "--format",
            "cvat",
            file.to_str().ok_or("path")?,
            "--data",
            &data,
        ])?,
        "import",
    )?;
    assert!(out.contains("read 3 images"), "{out}");
    assert!(out.contains("1 labelled, 1 without rows"), "{out}");
    assert!(out.contains("unknown: elsewhere/zzz.png"), "{out}");
    let after = read(&data)?;
    let vp = &after["frames"][1]["keypoints"]["left"]["vanishing_point"];
    assert!((vp[0].as_f64().ok_or("vp")? - 50.0).abs() < 1e-9, "{vp}");
    assert!((vp[1].as_f64().ok_or("vp")? - 23.0).abs() < 1e-9, "{vp}");
    assert_eq!(
        after["frames"][1]["keypoints"]["right"],
        serde_json::Value::Null
    );
    assert_eq!(after["frames"][2], before["frames"][2]);

    // One row only: one line naming the image, nothing written.
    let bad = good.replace(
        r#"<polyline label="right_row" points="90.5,63.5;60.5,33.5"/>"#,
        "",
    );
    std::fs::write(&file, bad)?;
    let o = adacrop(&[
        "labels",
        "import",
        "--format",
        "cvat",
        file.to_str().ok_or("path")?,
        "--data",
        &data,
    ])?;
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(
        err.contains("\"000001.png\"") && err.contains("right_row"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(read(&data)?, after);

    // Rows that meet below the bottom row: no valid vanishing point.
    let below = good
        .replace("10.5,63.5;40.5,33.5", "10.5,33.5;40.5,63.5")
        .replace("90.5,63.5;60.5,33.5", "90.5,33.5;60.5,63.5");
    std::fs::write(&file, below)?;
    let o = adacrop(&[
        "labels",
        "import",
        "--format",
        "cvat",
        file.to_str().ok_or("path")?,
        "--data",
        &data,
    ])?;
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("\"000001.png\"") && err.contains("vanishing point"),
        "{err}"
    );
    Ok(())
}

#[test]
fn label_studio_keypoints_from_an_older_server() -> TestResult {
    let dir = tempfile::tempdir()?;
    let data = synth(dir.path())?;
    // Percent of 96 x 64: the same rows as above, two points per row.
    let pct = |x: f64, y: f64| (x / 96.0 * 100.0, y / 64.0 * 100.0);
    let point = |label: &str, x: f64, y: f64| {
        let (px, py) = pct(x, y);
        serde_json::json!({"type": "keypointlabels", "from_name": "kp", "to_name": "image",
            "original_width": 96, "original_height": 64,
            "value": {"x": px, "y": py, "width": 1.0, "keypointlabels": [label]}})
    };
    let tasks = serde_json::json!([{
        "id": 1,
        "data": {"image": "/data/upload/2/5f3a9c1e-000003.png"},
        "annotations": [{"result": [
            point("L", 10.5, 63.5), point("L", 25.5, 48.5), point("L", 40.5, 33.5),
            point("R", 90.5, 63.5), point("R", 60.5, 33.5)]}]
    }]);
    let file = dir.path().join("ls.json");
    std::fs::write(&file, tasks.to_string())?;
    let out = ok(
        &adacrop(&[
            "labels",
            "import",
            "--format",
            "label-studio",
            file.to_str().ok_or("path")?,
            "--data",
            &data,
            "--left-label",
            "L",
            "--right-label",
            "R",
        ])?,
        "import",
    )?;
    assert!(out.contains("1 labelled"), "{out}");
    let v = read(&data)?;
    let k = &v["frames"][3]["keypoints"]["left"];
    assert!(
        (k["left_intercept"][0].as_f64().ok_or("u")? - 10.0).abs() < 1e-9,
        "{k}"
    );
    assert!(
        (k["right_intercept"][0].as_f64().ok_or("u")? - 90.0).abs() < 1e-9,
        "{k}"
    );
    assert_eq!(k["left_intercept"][1].as_f64(), Some(63.0));
    Ok(())
}

#[test]
fn checkpoint_predictions_export_as_pre_annotations() -> TestResult {
    let dir = tempfile::tempdir()?;
    let data = synth(dir.path())?;
    let config = dir.path().join("tiny.json");
    std::fs::write(
        &config,
        r#"{"encoder": {"name": "builtin", "weights": null, "input_size": [56, 84]},
            "epochs": 1, "batch_size": 4, "seed": 7}"#,
    )?;
    let run = dir.path().join("run");
    let run = run.to_str().ok_or("path")?;
    ok(
        &adacrop(&[
            "train-source",
            "--data",
            &data,
            "--config",
            config.to_str().ok_or("path")?,
            "--out",
            run,
        ])?,
        "train-source",
    )?;
    let file = dir.path().join("pre.json");
    let file = file.to_str().ok_or("path")?;
    let out = ok(
        &adacrop(&[
            "labels",
            "export",
            "--format",
            "label-studio",
            "--data",
            &data,
            "--split",
            "val",
            "--checkpoint",
            run,
            "--out",
            file,
        ])?,
        "export",
    )?;
    assert!(out.contains("wrote 3 images ("), "{out}");
    let tasks: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(file)?)?;
    let tasks = tasks.as_array().ok_or("tasks")?;
    assert_eq!(tasks.len(), 3);
    for task in tasks {
        assert!(task.get("annotations").is_none(), "{task}");
        if let Some(p) = task.get("predictions") {
            assert_eq!(p[0]["model_version"], run);
            assert_eq!(p[0]["result"].as_array().map(Vec::len), Some(2));
            let score = p[0]["score"].as_f64().ok_or("score")?;
            assert!((0.0..=1.0).contains(&score), "{score}");
        }
    }
    Ok(())
}
