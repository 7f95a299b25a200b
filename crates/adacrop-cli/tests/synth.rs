//! `adacrop synth` end to end: a tiny run's dataset.json and PNGs, clear errors on bad input, and
//! random fields (`--domain random`, `--write-domain`, the orchard rig for orchard draws).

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

fn stderr_of(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// `(left/NAME or right/NAME, bytes)` of every image of a dataset folder.
type Images = Vec<(String, Vec<u8>)>;

/// Every file of a dataset folder's `left/` and `right/` images, by name.
fn images(dir: &Path) -> Result<Images, Box<dyn std::error::Error>> {
    let mut out = Vec::new();
    for side in ["left", "right"] {
        let mut names: Vec<_> = std::fs::read_dir(dir.join(side))?
            .filter_map(Result::ok)
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        for n in names {
            let bytes = std::fs::read(dir.join(side).join(&n))?;
            out.push((format!("{side}/{n}"), bytes));
        }
    }
    Ok(out)
}

#[test]
fn random_field_written_domain_reproduces_the_images() -> TestResult {
    let dir = tempfile::tempdir()?;
    let rig = write_rig(dir.path())?;
    let domain_file = dir.path().join("field.json");
    let domain_s = domain_file.to_str().ok_or("path")?;
    let a = dir.path().join("a");
    let b = dir.path().join("b");
    let common = [
        "--seed", "7", "--frames", "4", "--rig", &rig, "--splits", "val=1",
    ];
    let o = adacrop(
        &[
            &["synth", "--domain", "random", "--write-domain", domain_s][..],
            &common,
            &["--out", a.to_str().ok_or("path")?],
        ]
        .concat(),
    )?;
    assert!(o.status.success(), "{}", stderr_of(&o));
    let err = stderr_of(&o);
    let drawn = adacrop_synth::random_domain(7);
    let kind = if adacrop_synth::needs_orchard_rig(&drawn) {
        "orchard"
    } else {
        "corn"
    };
    let spacing = drawn
        .layout
        .row_spacing_m
        .ok_or("random fields set the row spacing")?;
    assert!(
        err.contains(&format!("(random {kind} field)"))
            && err.contains(&format!("row spacing {spacing} m")),
        "summary names the kind and row spacing: {err}"
    );
    assert!(err.contains(&drawn.description), "{err}");
    assert!(!err.contains("orchard rig"), "--rig given: {err}");
    // The written domain is the drawn one, and the dataset's domain.json holds it too.
    let written = adacrop_synth::Domain::from_file(&domain_file)?;
    assert_eq!(written, drawn);
    assert_eq!(
        adacrop_synth::Domain::from_file(&a.join("domain.json"))?,
        drawn
    );
    let o = adacrop(
        &[
            &["synth", "--domain", domain_s][..],
            &common,
            &["--out", b.to_str().ok_or("path")?],
        ]
        .concat(),
    )?;
    assert!(o.status.success(), "{}", stderr_of(&o));
    let (ia, ib) = (images(&a)?, images(&b)?);
    assert_eq!(ia.len(), 8, "4 stereo pairs");
    assert!(
        ia == ib,
        "--domain FILE renders byte-identical images to the random draw"
    );
    assert_eq!(
        std::fs::read_to_string(a.join("dataset.json"))?,
        std::fs::read_to_string(b.join("dataset.json"))?
    );
    // Another seed is another field.
    let c = dir.path().join("c");
    let o = adacrop(&[
        "synth",
        "--domain",
        "random",
        "--seed",
        "8",
        "--frames",
        "1",
        "--rig",
        &rig,
        "--out",
        c.to_str().ok_or("path")?,
    ])?;
    assert!(o.status.success(), "{}", stderr_of(&o));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(c.join("dataset.json"))?)?;
    assert_eq!(v["name"], "random-8");
    Ok(())
}

#[test]
fn random_orchard_uses_the_orchard_rig() -> TestResult {
    let seed = (0..1000u64)
        .find(|&s| adacrop_synth::needs_orchard_rig(&adacrop_synth::random_domain(s)))
        .ok_or("no orchard draw in 1000 seeds")?;
    let drawn = adacrop_synth::random_domain(seed);
    let spacing = drawn.layout.row_spacing_m.ok_or("row spacing")?;
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("o");
    let seed_s = seed.to_string();
    let o = adacrop(&[
        "synth",
        "--domain",
        "random",
        "--seed",
        &seed_s,
        "--frames",
        "1",
        "--supersample",
        "1",
        "--out",
        out.to_str().ok_or("path")?,
    ])?;
    let err = stderr_of(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("random orchard field, on the built-in orchard rig"),
        "{err}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("dataset.json"))?)?;
    let orchard: serde_json::Value = serde_json::from_str(adacrop_synth::ORCHARD_RIG_JSON)?;
    assert_eq!(v["rig"]["mount"], orchard["mount"]);
    assert_eq!(
        v["rig"]["field"]["robot_width_m"],
        orchard["field"]["robot_width_m"]
    );
    assert_eq!(v["rig"]["field"]["row_spacing_m"].as_f64(), Some(spacing));
    assert!((3.0..=6.0).contains(&spacing));
    Ok(())
}

#[test]
fn write_domain_into_a_missing_folder_fails_in_one_line() -> TestResult {
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("x");
    let bad = dir.path().join("no/such/folder/field.json");
    let o = adacrop(&[
        "synth",
        "--domain",
        "early-corn",
        "--frames",
        "1",
        "--write-domain",
        bad.to_str().ok_or("path")?,
        "--out",
        out.to_str().ok_or("path")?,
    ])?;
    let err = stderr_of(&o);
    assert!(!o.status.success());
    assert!(err.contains("writing the domain to"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
    assert!(!out.join("dataset.json").exists());
    Ok(())
}

#[test]
fn sequence_writes_stamped_frames_and_an_imu_file() -> TestResult {
    let dir = tempfile::tempdir()?;
    let rig = write_rig(dir.path())?;
    let out = dir.path().join("drive");
    let out_s = out.to_str().ok_or("path")?;
    let o = adacrop(&[
        "synth",
        "--domain",
        "early-corn",
        "--sequence",
        "--seconds",
        "0.4",
        "--fps",
        "15",
        "--seed",
        "3",
        "--rig",
        &rig,
        "--supersample",
        "1",
        "--out",
        out_s,
    ])?;
    assert!(o.status.success(), "synth failed: {}", stderr_of(&o));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("dataset.json"))?)?;
    let frames = v["frames"].as_array().ok_or("frames")?;
    assert_eq!(frames.len(), 6);
    let stamps: Vec<i64> = frames
        .iter()
        .filter_map(|f| f["stamp_ns"].as_i64())
        .collect();
    assert_eq!(stamps.len(), 6);
    for w in stamps.windows(2) {
        assert!((w[1] - w[0] - 66_666_667).abs() <= 1, "{w:?}");
    }
    assert!(frames.iter().all(|f| f["imu_roll_deg"].is_f64()));
    let imu = std::fs::read_to_string(out.join("imu.jsonl"))?;
    let lines: Vec<serde_json::Value> = imu
        .lines()
        .map(serde_json::from_str)
        .collect::<Result<_, _>>()?;
    assert!(lines.len() >= 67, "{} IMU samples", lines.len());
    assert_eq!(lines[1]["stamp_ns"], 5_000_000);
    assert!(lines[1]["roll_deg"].is_f64() && lines[1]["pitch_deg"].is_f64());

    // --frames with --sequence, --sequence without --seconds, and bad values fail in one line.
    let cases: [(&[&str], &str); 4] = [
        (
            &["--sequence", "--seconds", "1", "--frames", "3"],
            "cannot be used with",
        ),
        (&["--sequence"], "--seconds"),
        (
            &["--sequence", "--seconds", "1", "--fps", "0"],
            "--fps must",
        ),
        (
            &["--sequence", "--seconds", "1", "--imu-hz", "5"],
            "--imu-hz must",
        ),
    ];
    let bad_out = dir.path().join("bad");
    for (extra, want) in cases {
        let mut args = vec!["synth", "--domain", "early-corn", "--out"];
        args.push(bad_out.to_str().ok_or("path")?);
        args.extend_from_slice(extra);
        let o = adacrop(&args)?;
        let err = stderr_of(&o);
        assert!(!o.status.success(), "{extra:?} succeeded");
        assert!(err.contains(want), "{extra:?}: {err}");
        assert!(!bad_out.join("dataset.json").exists());
    }
    let o = adacrop(&[
        "synth",
        "--domain",
        "early-corn",
        "--out",
        out_s,
        "--sequence",
        "--seconds",
        "0",
    ])?;
    assert_eq!(
        stderr_of(&o).trim_end().lines().count(),
        1,
        "{}",
        stderr_of(&o)
    );
    assert!(!o.status.success());
    Ok(())
}
