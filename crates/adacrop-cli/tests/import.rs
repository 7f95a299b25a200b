//! Integration tests of `adacrop import rosbag`, driving the real binary on small synthetic bags.

#[path = "../../adacrop-bag/tests/common/mod.rs"]
mod common;

use std::path::Path;
use std::process::{Command, Output};

use adacrop_data::{Dataset, Split};
use common::*;

fn adacrop(args: &[&str]) -> Result<Output, std::io::Error> {
    Command::new(env!("CARGO_BIN_EXE_adacrop"))
        .args(args)
        .output()
}

/// A bag of three frames and the rig parts file beside it.
fn fixture(dir: &Path) -> Result<(String, String), Box<dyn std::error::Error>> {
    let frames = render_frames(3)?;
    let bag = dir.join("run.mcap");
    write_mcap(&bag, &Recording::default().messages(&frames))?;
    let parts = dir.join("parts.json");
    std::fs::write(&parts, rig_parts_json(false))?;
    Ok((bag.display().to_string(), parts.display().to_string()))
}

/// Run `adacrop import rosbag` expecting failure; return stderr, checked to be one line.
fn import_error(args: &[&str]) -> Result<String, Box<dyn std::error::Error>> {
    let mut all = vec!["import", "rosbag"];
    all.extend_from_slice(args);
    let out = adacrop(&all)?;
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "succeeded: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(
        stderr.trim_end().lines().count(),
        1,
        "not one line: {stderr}"
    );
    Ok(stderr)
}

#[test]
fn imports_a_bag_and_prints_the_summary() -> TestResult {
    let dir = tempfile::tempdir()?;
    let (bag, parts) = fixture(dir.path())?;
    let out = dir.path().join("field");
    let out_s = out.display().to_string();
    let result = adacrop(&[
        "import",
        "rosbag",
        &bag,
        "--left",
        LEFT,
        "--right",
        RIGHT,
        "--imu",
        IMU_TOPIC,
        "--rig-parts",
        &parts,
        "--out",
        &out_s,
        "--splits",
        "adapt=0.67,val=0.33",
    ])?;
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(result.status.success(), "{stderr}");
    for line in [
        "read ",
        "pairs: 3 written of 3 paired (skew <= 5 ms)",
        "dropped: 0 left and 0 right images without a partner",
        "roll: 3 of 3 frames (100.0 %) from /imu/data",
        "splits: adapt 2, val 1",
        "rig: camera 64x48, fx 64 fy 64, cx 31.5 cy 23.5, baseline 0.1200 m (from camera_info",
        "wrote ",
    ] {
        assert!(stderr.contains(line), "missing {line:?} in {stderr}");
    }
    let dataset = Dataset::load(&out)?;
    assert_eq!(dataset.rig, test_rig());
    assert_eq!(dataset.frames[2].split, Split::Val);
    assert_eq!(dataset.frames[1].stamp_ns, Some(T0_NS + FRAME_NS));
    Ok(())
}

#[test]
fn bad_input_is_one_line_naming_the_bag() -> TestResult {
    let dir = tempfile::tempdir()?;
    let (bag, parts) = fixture(dir.path())?;
    let out = dir.path().join("o").display().to_string();
    let base = ["--rig-parts", parts.as_str(), "--out", out.as_str()];
    let with = |extra: &[&str]| {
        let mut v: Vec<String> = vec![bag.clone()];
        v.extend(extra.iter().map(|s| s.to_string()));
        v.extend(base.iter().map(|s| s.to_string()));
        v
    };
    let run = |args: Vec<String>| {
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        import_error(&refs)
    };
    let msg = run(with(&["--left", "/nope", "--right", RIGHT]))?;
    assert!(
        msg.starts_with(&format!("error: importing {bag}: topic /nope is not in the bag; it has: /imu/data (sensor_msgs/msg/Imu, ")),
        "{msg}"
    );
    let msg = run(with(&["--left", LEFT, "--right", RIGHT, "--imu", LEFT]))?;
    assert!(
        msg.contains("is sensor_msgs/msg/Image, expected sensor_msgs/msg/Imu"),
        "{msg}"
    );
    let msg = run(with(&[
        "--left",
        LEFT,
        "--right",
        RIGHT,
        "--imu-to-robot",
        "1,2",
    ]))?;
    assert!(
        msg.contains("--imu-to-robot: `1,2` is not three degrees"),
        "{msg}"
    );
    let msg = run(with(&[
        "--left",
        LEFT,
        "--right",
        RIGHT,
        "--splits",
        "adapt=0.5",
    ]))?;
    assert!(
        msg.contains("--splits: the fractions must add up to 1"),
        "{msg}"
    );
    let missing = dir.path().join("missing.mcap").display().to_string();
    let msg = import_error(&[
        &missing,
        "--left",
        LEFT,
        "--right",
        RIGHT,
        "--rig-parts",
        &parts,
        "--out",
        &out,
    ])?;
    assert!(
        msg.starts_with(&format!(
            "error: importing {missing}: {missing}: cannot read"
        )),
        "{msg}"
    );
    assert!(!Path::new(&out).exists());
    Ok(())
}

#[test]
fn resize_writes_the_smaller_images_and_a_bad_size_is_one_line() -> TestResult {
    let dir = tempfile::tempdir()?;
    let (bag, parts) = fixture(dir.path())?;
    let out = dir.path().join("half");
    let out_s = out.display().to_string();
    let args = |resize: &str, out: &str| {
        [
            "import",
            "rosbag",
            bag.as_str(),
            "--left",
            LEFT,
            "--right",
            RIGHT,
            "--rig-parts",
            parts.as_str(),
            "--out",
            out,
            "--resize",
            resize,
        ]
        .map(str::to_string)
    };
    for bad in ["0x10", "abc"] {
        let a = args(bad, &out_s);
        let refs: Vec<&str> = a[2..].iter().map(String::as_str).collect();
        let msg = import_error(&refs)?;
        assert!(msg.starts_with("error: --resize: "), "{bad}: {msg}");
        assert!(!out.exists());
    }
    let a = args("32x24", &out_s);
    let refs: Vec<&str> = a.iter().map(String::as_str).collect();
    let result = adacrop(&refs)?;
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(result.status.success(), "{stderr}");
    for line in [
        "rig: camera 32x24, fx 32 fy 32, cx 15.5 cy 11.5, baseline 0.1200 m (from camera_info",
        "resized: images 64x48 -> 32x24 after rectification",
    ] {
        assert!(stderr.contains(line), "missing {line:?} in {stderr}");
    }
    let dataset = Dataset::load(&out)?;
    assert_eq!(dataset.rig.camera.width, 32);
    let left = adacrop_data::read_rgb(&out.join(&dataset.frames[0].left))?;
    assert_eq!(left.dimensions(), (32, 24));
    Ok(())
}
