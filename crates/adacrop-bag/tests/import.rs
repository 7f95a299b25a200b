//! Import of synthetic recordings written as MCAP and sqlite3 bags: pixels, rig, roll, stamps,
//! pairing, filtering, and every bad input as a one-line error.

mod common;

use std::path::{Path, PathBuf};

use adacrop_bag::{BagError, ImportSpec, ImportSummary, ImuMount, RigParts, SplitPlan, import};
use adacrop_data::{Dataset, NoProgress, Split};
use approx::assert_relative_eq;
use common::*;
use image::RgbImage;

/// Frames rendered once for all tests.
fn frames() -> &'static [(RgbImage, RgbImage)] {
    static FRAMES: std::sync::OnceLock<Vec<(RgbImage, RgbImage)>> = std::sync::OnceLock::new();
    FRAMES.get_or_init(|| render_frames(6).unwrap_or_default())
}

fn write_bag(
    dir: &Path,
    rec: &Recording,
    db3: bool,
) -> Result<PathBuf, Box<dyn std::error::Error>> {
    let msgs = rec.messages(frames());
    let path = dir.join(if db3 { "rec.db3" } else { "rec.mcap" });
    if db3 {
        write_db3(&path, &msgs)?;
    } else {
        write_mcap(&path, &msgs)?;
    }
    Ok(path)
}

fn run(
    rec: &Recording,
    db3: bool,
    edit: impl FnOnce(&mut ImportSpec),
) -> Result<(tempfile::TempDir, Result<ImportSummary, BagError>), Box<dyn std::error::Error>> {
    let dir = tempfile::tempdir()?;
    let bag = write_bag(dir.path(), rec, db3)?;
    let mut spec = spec(dir.path(), bag)?;
    edit(&mut spec);
    let result = import(&spec, &NoProgress);
    Ok((dir, result))
}

fn error_of(
    rec: &Recording,
    db3: bool,
    edit: impl FnOnce(&mut ImportSpec),
) -> Result<String, Box<dyn std::error::Error>> {
    let (dir, result) = run(rec, db3, edit)?;
    let msg = match result {
        Ok(s) => format!("accepted: {}", s.report()),
        Err(e) => e.to_string(),
    };
    assert!(!msg.contains('\n'), "not one line: {msg}");
    // Nothing is left behind: neither the dataset nor the temporary folder.
    let left: Vec<String> = std::fs::read_dir(dir.path())?
        .filter_map(Result::ok)
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n != "rec.mcap" && n != "rec.db3" && n != "parts.json")
        .collect();
    assert!(
        msg.starts_with("accepted") || left.is_empty(),
        "left behind: {left:?}"
    );
    Ok(msg)
}

/// Check the written dataset against the source frames; returns it.
fn check_dataset(out: &Path, exact: bool) -> Result<Dataset, Box<dyn std::error::Error>> {
    let dataset = Dataset::load(out)?;
    assert_eq!(dataset.rig, test_rig());
    let loaded = dataset.load_all_frames(out, &NoProgress)?;
    for lf in &loaded {
        let stamp = lf.frame.stamp_ns.ok_or("no stamp")?;
        let i = ((stamp - T0_NS) / FRAME_NS) as usize;
        let (l, r) = &frames()[i];
        let right = lf.right.as_ref().ok_or("no right image")?;
        if exact {
            assert!(lf.left == *l && *right == *r, "frame {i} differs");
        } else {
            let diff = |a: &RgbImage, b: &RgbImage| {
                a.as_raw()
                    .iter()
                    .zip(b.as_raw())
                    .map(|(x, y)| f64::from(x.abs_diff(*y)))
                    .sum::<f64>()
                    / a.as_raw().len() as f64
            };
            let (dl, dr) = (diff(&lf.left, l), diff(right, r));
            assert!(
                dl < 6.0 && dr < 6.0,
                "frame {i}: JPEG too far ({dl}, {dr} grey levels)"
            );
        }
        assert!(lf.frame.keypoints.is_none() && lf.frame.pose.is_none());
    }
    Ok(dataset)
}

fn check_roll(dataset: &Dataset) {
    for f in &dataset.frames {
        let t = f.stamp_ns.unwrap_or(0) - T0_NS;
        let roll = f.imu_roll_deg.unwrap_or(f64::NAN);
        assert_relative_eq!(roll, roll_deg_at(t), epsilon = 1e-6);
    }
}

#[test]
fn mcap_rgb8_round_trips_pixel_exact_with_rig_roll_and_stamps() -> TestResult {
    let (dir, result) = run(&Recording::default(), false, |s| {
        s.splits = SplitPlan::parse("adapt=0.5,val=0.5").unwrap_or_default();
    })?;
    let summary = result?;
    assert_eq!(summary.written, 6);
    assert_eq!((summary.roll_known, summary.roll_missing), (4 + 2, 0));
    let dataset = check_dataset(&dir.path().join("out"), true)?;
    check_roll(&dataset);
    let splits: Vec<Split> = dataset.frames.iter().map(|f| f.split).collect();
    assert_eq!(
        splits,
        [
            Split::Adapt,
            Split::Adapt,
            Split::Adapt,
            Split::Val,
            Split::Val,
            Split::Val
        ]
    );
    assert_eq!(dataset.frames[2].stamp_ns, Some(T0_NS + 2 * FRAME_NS));
    let report = summary.report();
    for line in [
        "pairs: 6 written of 6 paired",
        "roll: 6 of 6 frames",
        "splits: adapt 3, val 3",
        "from camera_info /stereo/left/camera_info",
    ] {
        assert!(report.contains(line), "{line}: {report}");
    }
    // No temporary folder is left beside the output.
    let names: Vec<_> = std::fs::read_dir(dir.path())?
        .filter_map(Result::ok)
        .map(|e| e.file_name())
        .collect();
    assert_eq!(names.len(), 3, "{names:?}");
    Ok(())
}

#[test]
fn db3_bgr8_padded_big_endian_gravity_imu_on_a_rotated_mount() -> TestResult {
    let rec = Recording {
        encoding: Encoding::Raw("bgr8", 5),
        little_endian: false,
        imu: Some(ImuMode::Gravity),
        imu_mount_rpy: [180.0, 0.0, 90.0],
        ..Recording::default()
    };
    let (dir, result) = run(&rec, true, |s| {
        s.imu_mount = ImuMount::from_rpy_deg(180.0, 0.0, 90.0)
    })?;
    let summary = result?;
    assert_eq!(summary.written, 6);
    check_roll(&check_dataset(&dir.path().join("out"), true)?);
    Ok(())
}

#[test]
fn orientation_imu_on_a_rotated_mount_and_without_the_mount_option() -> TestResult {
    let rec = Recording {
        imu_mount_rpy: [10.0, -30.0, 45.0],
        ..Recording::default()
    };
    let (dir, result) = run(&rec, false, |s| {
        s.imu_mount = ImuMount::from_rpy_deg(10.0, -30.0, 45.0)
    })?;
    result?;
    check_roll(&Dataset::load(&dir.path().join("out"))?);
    // Without --imu-to-robot the roll is the IMU frame's, not the robot's.
    let (dir, result) = run(&rec, false, |_| {})?;
    result?;
    let dataset = Dataset::load(&dir.path().join("out"))?;
    let off = (dataset.frames[0].imu_roll_deg.unwrap_or(0.0) - roll_deg_at(0)).abs();
    assert!(off > 1.0, "{off}");
    Ok(())
}

#[test]
fn other_raw_encodings_and_png_are_exact_jpeg_within_tolerance() -> TestResult {
    for encoding in [
        Encoding::Raw("rgba8", 0),
        Encoding::Raw("bgra8", 3),
        Encoding::Png,
    ] {
        let rec = Recording {
            encoding,
            ..Recording::default()
        };
        let (dir, result) = run(&rec, false, |_| {})?;
        result?;
        check_dataset(&dir.path().join("out"), true)?;
    }
    let rec = Recording {
        encoding: Encoding::Jpeg,
        ..Recording::default()
    };
    let (dir, result) = run(&rec, true, |_| {})?;
    result?;
    check_dataset(&dir.path().join("out"), false)?;
    // mono8: each pixel's gray value is the red channel written.
    let rec = Recording {
        encoding: Encoding::Raw("mono8", 1),
        ..Recording::default()
    };
    let (dir, result) = run(&rec, false, |_| {})?;
    result?;
    let out = dir.path().join("out");
    let ds = Dataset::load(&out)?;
    let first = ds.load_frames(&out, &[0], &NoProgress)?;
    let gray = &first[0].left;
    let src = &frames()[0].0;
    assert!(
        gray.enumerate_pixels()
            .all(|(x, y, p)| p.0 == [src.get_pixel(x, y).0[0]; 3])
    );
    Ok(())
}

#[test]
fn skewed_stamps_and_dropped_messages_are_paired_or_counted() -> TestResult {
    let rec = Recording {
        // Frame 1: 3 ms late (paired); frame 3: 8 ms late (both dropped); frame 4: no right.
        right_offset_ns: vec![0, 3_000_000, 0, 8_000_000, 0, 0],
        drop_right: vec![4],
        ..Recording::default()
    };
    let (dir, result) = run(&rec, false, |_| {})?;
    let s = result?;
    assert_eq!((s.written, s.paired), (4, 4));
    assert_eq!(s.unpaired, (2, 1));
    assert_eq!(s.images, (6, 5));
    let ds = check_dataset(&dir.path().join("out"), true)?;
    let stamps: Vec<i64> = ds
        .frames
        .iter()
        .filter_map(|f| f.stamp_ns)
        .map(|t| (t - T0_NS) / FRAME_NS)
        .collect();
    assert_eq!(stamps, [0, 1, 2, 5]);
    assert!(
        s.report()
            .contains("dropped: 2 left and 1 right images without a partner")
    );
    // A wider skew pairs frame 3 too.
    let (_dir, result) = run(&rec, false, |s| s.max_skew_ms = 10.0)?;
    assert_eq!(result?.written, 5);
    Ok(())
}

#[test]
fn every_start_and_end_select_pairs_by_time() -> TestResult {
    // Bag start = the first IMU sample's receive time, 19 ms before T0: pair i is at
    // 0.1 i + 0.02 s.
    let (dir, result) = run(&Recording::default(), true, |s| {
        s.start_s = Some(0.15);
        s.end_s = Some(0.45);
    })?;
    let s = result?;
    assert_eq!((s.written, s.outside_range), (3, 3));
    let ds = Dataset::load(&dir.path().join("out"))?;
    let idx: Vec<i64> = ds
        .frames
        .iter()
        .filter_map(|f| f.stamp_ns)
        .map(|t| (t - T0_NS) / FRAME_NS)
        .collect();
    assert_eq!(idx, [2, 3, 4]);
    let (dir, result) = run(&Recording::default(), false, |s| s.every = 2)?;
    let s = result?;
    assert_eq!((s.written, s.skipped_every), (3, 3));
    let ds = Dataset::load(&dir.path().join("out"))?;
    let idx: Vec<i64> = ds
        .frames
        .iter()
        .filter_map(|f| f.stamp_ns)
        .map(|t| (t - T0_NS) / FRAME_NS)
        .collect();
    assert_eq!(idx, [0, 2, 4]);
    Ok(())
}

#[test]
fn imu_gaps_give_null_roll_and_no_imu_gives_all_null() -> TestResult {
    // No IMU sample between 110 and 390 ms: frames 2 and 3 (200, 300 ms) are > 50 ms away.
    let rec = Recording {
        imu_gap: Some((110_000_000, 390_000_000)),
        ..Recording::default()
    };
    let (dir, result) = run(&rec, false, |_| {})?;
    let s = result?;
    assert_eq!((s.roll_known, s.roll_missing), (4, 2));
    let ds = Dataset::load(&dir.path().join("out"))?;
    let nulls: Vec<bool> = ds.frames.iter().map(|f| f.imu_roll_deg.is_none()).collect();
    assert_eq!(nulls, [false, false, true, true, false, false]);
    let (_dir, result) = run(&Recording::default(), false, |s| s.imu = None)?;
    let s = result?;
    assert_eq!(s.roll_missing, 6);
    assert!(s.report().contains("roll: no --imu"));
    Ok(())
}

#[test]
fn camera_from_rig_parts_when_the_bag_has_no_camera_info() -> TestResult {
    let rec = Recording {
        camera_info: false,
        ..Recording::default()
    };
    let msg = error_of(&rec, false, |_| {})?;
    assert!(msg.contains("no camera: topics /stereo/left/camera_info, /stereo/right/camera_info are not in the bag"), "{msg}");
    assert!(
        msg.contains("/stereo/left/image_rect (sensor_msgs/msg/Image, 6 messages)"),
        "{msg}"
    );
    let dir = tempfile::tempdir()?;
    let bag = write_bag(dir.path(), &rec, false)?;
    let mut spec = spec(dir.path(), bag)?;
    let parts = dir.path().join("full.json");
    std::fs::write(&parts, rig_parts_json(true))?;
    spec.rig_parts = RigParts::from_file(&parts)?;
    let s = import(&spec, &NoProgress)?;
    assert!(s.report().contains("(from --rig-parts)"));
    check_dataset(&spec.out, true)?;
    Ok(())
}

#[test]
fn folder_bags_read_their_files_in_order() -> TestResult {
    let dir = tempfile::tempdir()?;
    let bag = dir.path().join("run");
    std::fs::create_dir(&bag)?;
    let msgs = Recording::default().messages(frames());
    let half = msgs.len() / 2;
    write_mcap(&bag.join("run_0.mcap"), &msgs[..half])?;
    write_mcap(&bag.join("run_1.mcap"), &msgs[half..])?;
    std::fs::write(
        bag.join("metadata.yaml"),
        "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n  relative_file_paths:\n    - run_0.mcap\n    - run_1.mcap\n",
    )?;
    let spec = spec(dir.path(), bag)?;
    let s = import(&spec, &NoProgress)?;
    assert_eq!((s.files, s.written), (2, 6));
    check_roll(&check_dataset(&spec.out, true)?);
    Ok(())
}

#[test]
fn missing_and_mistyped_topics_list_the_bag() -> TestResult {
    let msg = error_of(&Recording::default(), false, |s| s.left = "/nope".into())?;
    assert!(
        msg.starts_with(
            "topic /nope is not in the bag; it has: /imu/data (sensor_msgs/msg/Imu, 63 messages), "
        ),
        "{msg}"
    );
    let msg = error_of(&Recording::default(), true, |s| s.imu = Some(LEFT.into()))?;
    assert_eq!(
        msg,
        "topic /stereo/left/image_rect is sensor_msgs/msg/Image, expected sensor_msgs/msg/Imu"
    );
    let msg = error_of(&Recording::default(), false, |s| {
        s.left_info = Some(IMU_TOPIC.into())
    })?;
    assert!(
        msg.contains("is sensor_msgs/msg/Imu, expected sensor_msgs/msg/CameraInfo"),
        "{msg}"
    );
    Ok(())
}

#[test]
fn image_sizes_must_match_camera_info_and_each_other() -> TestResult {
    let rec = Recording {
        info_size: Some((80, 48)),
        ..Recording::default()
    };
    // camera_info says 80x48 while P's cx fits it: the images are 64x48.
    let msg = error_of(&rec, false, |_| {})?;
    assert!(
        msg.contains("is 64x48, but camera_info /stereo/left/camera_info says 80x48"),
        "{msg}"
    );
    // Right images of another size.
    let dir = tempfile::tempdir()?;
    let mut msgs = Recording::default().messages(frames());
    let small = image::imageops::crop_imm(&frames()[0].1, 0, 0, 32, 24).to_image();
    for m in msgs.iter_mut().filter(|m| m.topic == RIGHT) {
        let stamp = adacrop_bag::messages::Header::peek(&m.data)?.stamp_ns;
        m.data = image_message(&small, stamp, Encoding::Raw("rgb8", 0), true).0;
    }
    let bag = dir.path().join("rec.mcap");
    write_mcap(&bag, &msgs)?;
    let e = import(&spec(dir.path(), bag)?, &NoProgress)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        e.contains("left and right images differ in size")
            && e.contains("64x48")
            && e.contains("32x24"),
        "{e}"
    );
    Ok(())
}

#[test]
fn bad_distortion_coefficients_and_unknown_encodings_are_refused() -> TestResult {
    // Raw streams are rectified on import (tests/rectify.rs); D beyond the model's is refused.
    let rec = Recording {
        distortion: vec![-0.2, 0.05, 0.0, 0.0, 0.0, 0.1],
        ..Recording::default()
    };
    let msg = error_of(&rec, false, |_| {})?;
    assert!(msg.starts_with("/stereo/left/camera_info: cannot rectify the raw stream (plumb_bob D=[-0.2, 0.05, 0.0, 0.0, 0.0, 0.1]): plumb_bob takes 5 coefficients"), "{msg}");
    let rec = Recording {
        encoding: Encoding::Raw("bayer_rggb8", 0),
        ..Recording::default()
    };
    let msg = error_of(&rec, true, |_| {})?;
    assert!(
        msg.contains("/stereo/left/image_rect: image at stamp")
            && msg.contains("unknown image encoding `bayer_rggb8`"),
        "{msg}"
    );
    Ok(())
}

#[test]
fn a_truncated_mcap_imports_what_is_readable() -> TestResult {
    let dir = tempfile::tempdir()?;
    let bag = write_bag(dir.path(), &Recording::default(), false)?;
    let bytes = std::fs::read(&bag)?;
    std::fs::write(&bag, &bytes[..bytes.len() * 3 / 4])?;
    let spec = spec(dir.path(), bag)?;
    let s = import(&spec, &NoProgress)?;
    assert!(s.written >= 1 && s.written < 6, "{}", s.written);
    assert_eq!(s.truncated.len(), 1);
    let report = s.report();
    assert!(
        report.contains("truncated: rec.mcap: unreadable from here on") && report.contains("bytes"),
        "{report}"
    );
    assert!(
        report.contains("note: rec.mcap has no summary section"),
        "{report}"
    );
    check_dataset(&spec.out, true)?;
    Ok(())
}

#[test]
fn a_damaged_db3_imports_what_is_readable_or_says_why_not() -> TestResult {
    let dir = tempfile::tempdir()?;
    let bag = write_bag(dir.path(), &Recording::default(), true)?;
    let bytes = std::fs::read(&bag)?;
    std::fs::write(&bag, &bytes[..bytes.len() / 2])?;
    let spec = spec(dir.path(), bag)?;
    match import(&spec, &NoProgress) {
        Ok(s) => assert!(!s.truncated.is_empty(), "{}", s.report()),
        Err(e) => {
            let msg = e.to_string();
            assert!(
                msg.contains("rec.db3") || msg.contains("no stereo pair"),
                "{msg}"
            );
        }
    }
    Ok(())
}

#[test]
fn not_a_bag_ros1_and_an_existing_output_are_errors() -> TestResult {
    let dir = tempfile::tempdir()?;
    let text = dir.path().join("notes.txt");
    std::fs::write(&text, "hello")?;
    let e = |spec: &ImportSpec| {
        import(spec, &NoProgress)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default()
    };
    let msg = e(&spec(dir.path(), text)?);
    assert!(
        msg.starts_with("not a rosbag2 bag: notes.txt is neither MCAP, sqlite3 nor a ROS 1 bag"),
        "{msg}"
    );
    let ros1 = dir.path().join("old.bag");
    std::fs::write(&ros1, "#ROSBAG V2.0\n")?;
    let msg = e(&spec(dir.path(), ros1)?);
    assert!(
        msg.starts_with("old.bag: ROS 1 bag: no bag header record"),
        "{msg}"
    );
    let bag = write_bag(dir.path(), &Recording::default(), false)?;
    let s = spec(dir.path(), bag)?;
    std::fs::create_dir_all(&s.out)?;
    std::fs::write(s.out.join("keep.txt"), "mine")?;
    let msg = e(&s);
    assert!(msg.contains("already exists and is not empty"), "{msg}");
    assert_eq!(std::fs::read_to_string(s.out.join("keep.txt"))?, "mine");
    Ok(())
}
