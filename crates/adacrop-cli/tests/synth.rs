//! `adacrop synth` end to end: a tiny run's dataset.json and PNGs, and clear errors on bad input.

use std::path::Path;
use std::process::Command;

type TestResult = Result<(), Box<dyn std::error::Error>>;

const TINY_RIG: &str = r#"{
  "camera": {"width": 96, "height": 64, "fx": 53.0, "fy": 53.0, "cx": 47.5, "cy": 31.5, "baseline_m": 0.12},
  "mount": {"height_m": 0.35, "tilt_down_deg": 5.0},
  "field": {"row_spacing_m": 0.76, "robot_width_m": 0.32}
}"#;

fn adacrop(args: &[&str]) -> std::io::Result<std::process::Output> {
    Command::new(env!("CARGO_BIN_EXE_adacrop"))
        .args(args)
        .output()
}

fn write_rig(dir: &Path) -> std::io::Result<String> {
    let path = dir.join("rig.json");
    std::fs::write(&path, TINY_RIG)?;
    Ok(path.display().to_string())
}

#[test]
fn tiny_run_writes_a_valid_dataset() -> TestResult {
    let dir = tempfile::tempdir()?;
    let rig = write_rig(dir.path())?;
    let out = dir.path().join("data");
    let o = adacrop(&[
        "synth",
        "--domain",
        "late-green-corn",
        "--frames",
        "3",
        "--seed",
        "9",
        "--rig",
        &rig,
        "--splits",
        "val=1,adapt=1",
        "--out",
        out.to_str().ok_or("path")?,
    ])?;
    assert!(
        o.status.success(),
        "synth failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("dataset.json"))?)?;
    assert_eq!(v["format"], "adacrop-dataset/1");
    assert_eq!(v["name"], "late-green-corn");
    assert_eq!(v["rig"]["camera"]["width"], 96);
    let frames = v["frames"].as_array().ok_or("frames")?;
    assert_eq!(frames.len(), 3);
    let splits: Vec<&str> = frames.iter().filter_map(|f| f["split"].as_str()).collect();
    assert_eq!(splits, ["val", "adapt", "train"]);
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f["id"], format!("{i:06}"));
        assert_eq!(f["left"], format!("left/{i:06}.png"));
        assert_eq!(f["right"], format!("right/{i:06}.png"));
        for side in ["left", "right"] {
            let rel = f[side].as_str().ok_or("image path")?;
            let img = image::open(out.join(rel))?;
            assert_eq!((img.width(), img.height()), (96, 64), "{rel}");
            let k = &f["keypoints"][side];
            for name in ["vanishing_point", "left_intercept", "right_intercept"] {
                let p = k[name].as_array().ok_or("keypoint")?;
                assert!(
                    p.iter().all(|x| x.as_f64().is_some_and(f64::is_finite)),
                    "{side}.{name}"
                );
            }
            assert_eq!(
                k["left_intercept"][1].as_f64(),
                Some(63.0),
                "intercepts lie on the bottom row"
            );
            // The right camera sits to the right: the same intercept is further left there.
        }
        let dl = f["keypoints"]["left"]["right_intercept"][0]
            .as_f64()
            .ok_or("u")?;
        let dr = f["keypoints"]["right"]["right_intercept"][0]
            .as_f64()
            .ok_or("u")?;
        assert!(
            dl - dr > 1.0,
            "frame {i}: bottom disparity {} should be positive",
            dl - dr
        );
        let pose = &f["pose"];
        let roll = pose["roll_deg"].as_f64().ok_or("roll")?;
        let imu = f["imu_roll_deg"].as_f64().ok_or("imu")?;
        assert!(
            roll.abs() <= 6.0
                && pose["heading_deg"]
                    .as_f64()
                    .is_some_and(|h| h.abs() <= 15.0)
        );
        assert!(
            pose["lateral_offset_m"]
                .as_f64()
                .is_some_and(|o| o.abs() <= 0.22 + 1e-9)
        );
        assert!(
            (imu - roll).abs() < 3.0,
            "IMU roll {imu} far from the true roll {roll}"
        );
    }
    assert!(out.join("domain.json").is_file());
    Ok(())
}

#[test]
fn orchard_dataset_carries_the_domain_row_spacing() -> TestResult {
    let dir = tempfile::tempdir()?;
    let rig = write_rig(dir.path())?;
    let out = dir.path().join("o");
    let o = adacrop(&[
        "synth",
        "--domain",
        "orchard",
        "--frames",
        "1",
        "--rig",
        &rig,
        "--out",
        out.to_str().ok_or("path")?,
    ])?;
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("dataset.json"))?)?;
    assert_eq!(v["rig"]["field"]["row_spacing_m"].as_f64(), Some(5.0));
    let offset = v["frames"][0]["pose"]["lateral_offset_m"]
        .as_f64()
        .ok_or("offset")?;
    assert!(offset.abs() <= 0.5 * (5.0 - 0.32));
    Ok(())
}

#[test]
fn bad_input_fails_with_a_clear_message() -> TestResult {
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("x");
    let out_s = out.to_str().ok_or("path")?;
    let bad_domain = dir.path().join("bad.json");
    std::fs::write(&bad_domain, r#"{"name": "bad"}"#)?;
    let bad_domain_s = bad_domain.to_str().ok_or("path")?;
    let cases: [(&[&str], &str); 6] = [
        (
            &[
                "synth",
                "--domain",
                "no-such-field",
                "--frames",
                "2",
                "--out",
                out_s,
            ],
            "unknown domain `no-such-field`",
        ),
        (
            &[
                "synth",
                "--domain",
                "early-corn",
                "--frames",
                "2",
                "--splits",
                "val:1",
                "--out",
                out_s,
            ],
            "NAME=COUNT",
        ),
        (
            &[
                "synth",
                "--domain",
                "early-corn",
                "--frames",
                "2",
                "--splits",
                "val=3",
                "--out",
                out_s,
            ],
            "only 2",
        ),
        (
            &[
                "synth",
                "--domain",
                "early-corn",
                "--frames",
                "0",
                "--out",
                out_s,
            ],
            "0 is not in 1..=10000000",
        ),
        (
            &[
                "synth",
                "--domain",
                "early-corn",
                "--frames",
                "2",
                "--max-offset-m",
                "5",
                "--out",
                out_s,
            ],
            "beyond the physical bound",
        ),
        (
            &[
                "synth",
                "--domain",
                bad_domain_s,
                "--frames",
                "1",
                "--out",
                out_s,
            ],
            "missing field `description`",
        ),
    ];
    for (args, needle) in cases {
        let o = adacrop(args)?;
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} should fail");
        assert!(
            err.contains(needle),
            "{args:?}: expected `{needle}` in: {err}"
        );
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
        assert!(
            !out.join("dataset.json").exists(),
            "{args:?} wrote a dataset"
        );
    }
    Ok(())
}
