//! `adacrop synth --sequence --bag`: the drive written as a rosbag2 MCAP file and read back by
//! `adacrop import rosbag` gives the same frames (pixels, stamps), the same rig and the same
//! IMU roll; `--bag` needs `--sequence`.

use std::path::Path;
use std::process::{Command, Output};

use adacrop_data::{Dataset, NoProgress};

type TestResult = Result<(), Box<dyn std::error::Error>>;

fn adacrop(args: &[&str]) -> std::io::Result<Output> {
    Command::new(env!("CARGO_BIN_EXE_adacrop"))
        .args(args)
        .output()
}

fn stderr_of(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Render a drive with `--bag`, import the bag, and return both datasets' folders.
fn synth_and_import(
    dir: &Path,
    fps: &str,
    seconds: &str,
    rig: Option<&str>,
) -> Result<(Dataset, Dataset, std::path::PathBuf, std::path::PathBuf), Box<dyn std::error::Error>>
{
    let data = dir.join("drive");
    let bag = dir.join("drive.mcap");
    let data_s = data.to_str().ok_or("path")?;
    let bag_s = bag.to_str().ok_or("path")?;
    let mut args = vec![
        "synth",
        "--domain",
        "early-corn",
        "--sequence",
        "--seconds",
        seconds,
        "--fps",
        fps,
        "--seed",
        "5",
        "--supersample",
        "1",
        "--out",
        data_s,
        "--bag",
        bag_s,
    ];
    if let Some(rig) = rig {
        args.extend_from_slice(&["--rig", rig]);
    }
    let o = adacrop(&args)?;
    let err = stderr_of(&o);
    assert!(o.status.success(), "synth failed: {err}");
    assert!(err.contains(&format!("to {bag_s} (")), "{err}");
    assert!(bag.is_file());
    let names: Vec<String> = std::fs::read_dir(dir)?
        .filter_map(Result::ok)
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(names.is_empty(), "temporary files left: {names:?}");

    let source = Dataset::load(&data)?;
    // The rig parts: mount and field of the synthetic rig; the camera comes from camera_info.
    let mut parts = serde_json::to_value(source.rig)?;
    parts
        .as_object_mut()
        .ok_or("rig is not an object")?
        .remove("camera");
    let parts_path = dir.join("parts.json");
    std::fs::write(&parts_path, parts.to_string())?;
    let imported_dir = dir.join("imported");
    let o = adacrop(&[
        "import",
        "rosbag",
        bag_s,
        "--left",
        "/stereo/left/image_raw",
        "--right",
        "/stereo/right/image_raw",
        "--imu",
        "/imu/data",
        "--rig-parts",
        parts_path.to_str().ok_or("path")?,
        "--out",
        imported_dir.to_str().ok_or("path")?,
    ])?;
    let err = stderr_of(&o);
    assert!(o.status.success(), "import failed: {err}");
    assert!(err.contains("(from camera_info"), "{err}");
    let imported = Dataset::load(&imported_dir)?;
    Ok((source, imported, data, imported_dir))
}

#[test]
fn bag_imports_back_to_the_same_drive() -> TestResult {
    let dir = tempfile::tempdir()?;
    let (source, imported, data, imported_dir) = synth_and_import(dir.path(), "5", "1", None)?;
    assert_eq!(source.frames.len(), 5);
    assert_eq!(imported.frames.len(), source.frames.len());

    // The rig: camera intrinsics from camera_info, baseline from P[3] = -fx * B.
    let (a, b) = (source.rig.camera, imported.rig.camera);
    assert_eq!(
        (a.width, a.height, a.fx, a.fy, a.cx, a.cy),
        (b.width, b.height, b.fx, b.fy, b.cx, b.cy)
    );
    let (ba, bb) = (
        a.baseline_m.ok_or("baseline")?,
        b.baseline_m.ok_or("baseline")?,
    );
    assert!((ba - bb).abs() <= 1e-12 * ba, "baseline {ba} vs {bb}");
    assert_eq!(source.rig.mount, imported.rig.mount);
    assert_eq!(source.rig.field, imported.rig.field);

    let xs = source.load_all_frames(&data, &NoProgress)?;
    let ys = imported.load_all_frames(&imported_dir, &NoProgress)?;
    for (x, y) in xs.iter().zip(&ys) {
        let id = &x.frame.id;
        assert_eq!(x.frame.stamp_ns, y.frame.stamp_ns, "stamp of {id}");
        assert!(x.left == y.left, "left pixels of {id}");
        assert!(
            x.right.is_some() && x.right == y.right,
            "right pixels of {id}"
        );
        // 5 fps and 200 Hz: every frame stamp is an IMU stamp, where the importer's slerp and
        // the drive's linear interpolation both return the sample's roll.
        let (rx, ry) = (
            x.frame.imu_roll_deg.ok_or("roll")?,
            y.frame.imu_roll_deg.ok_or("imported roll")?,
        );
        assert!((rx - ry).abs() < 1e-6, "roll of {id}: {rx} vs {ry}");
    }
    Ok(())
}

#[test]
fn between_imu_samples_slerp_and_linear_roll_differ_by_second_order_terms() -> TestResult {
    // 15 fps and 200 Hz: frame stamps fall between IMU samples. The drive's imu_roll_deg is the
    // linear interpolation of the samples' rolls; the importer slerps their orientations, whose
    // roll differs from the linear one by a product of the roll and pitch steps between two
    // samples (a fraction of (0.5 deg noise)^2 in radians): small, but not zero.
    let dir = tempfile::tempdir()?;
    let rig = dir.path().join("rig.json");
    std::fs::write(
        &rig,
        r#"{
  "camera": {"width": 96, "height": 64, "fx": 53.0, "fy": 53.0, "cx": 47.5, "cy": 31.5, "baseline_m": 0.12},
  "mount": {"height_m": 0.35, "tilt_down_deg": 5.0},
  "field": {"row_spacing_m": 0.76, "robot_width_m": 0.32}
}"#,
    )?;
    let (source, imported, _, _) =
        synth_and_import(dir.path(), "15", "0.4", Some(rig.to_str().ok_or("path")?))?;
    assert_eq!(imported.frames.len(), 6);
    let mut worst = 0.0f64;
    for (x, y) in source.frames.iter().zip(&imported.frames) {
        let (rx, ry) = (
            x.imu_roll_deg.ok_or("roll")?,
            y.imu_roll_deg.ok_or("imported roll")?,
        );
        worst = worst.max((rx - ry).abs());
    }
    assert!(worst < 1e-3, "largest roll difference {worst} deg");
    Ok(())
}

#[test]
fn bag_needs_sequence_and_a_writable_place() -> TestResult {
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("x");
    let out_s = out.to_str().ok_or("path")?;
    let o = adacrop(&[
        "synth",
        "--domain",
        "early-corn",
        "--frames",
        "2",
        "--out",
        out_s,
        "--bag",
        "x.mcap",
    ])?;
    let err = stderr_of(&o);
    assert!(!o.status.success(), "accepted --bag without --sequence");
    assert!(err.contains("--sequence"), "{err}");
    assert!(err.contains("Usage"), "not a clap error: {err}");
    assert!(!out.exists());

    let missing = dir.path().join("no/such/folder/x.mcap");
    let o = adacrop(&[
        "synth",
        "--domain",
        "early-corn",
        "--sequence",
        "--seconds",
        "1",
        "--out",
        out_s,
        "--bag",
        missing.to_str().ok_or("path")?,
    ])?;
    let err = stderr_of(&o);
    assert!(!o.status.success());
    assert!(err.contains("does not exist"), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(
        !out.join("dataset.json").exists(),
        "rendered before failing"
    );
    Ok(())
}
