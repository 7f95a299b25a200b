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
    // --rate 4 Hz on 10 Hz pairs: a pair at least 250 ms after the last kept one.
    let (dir, result) = run(&Recording::default(), false, |s| s.rate_hz = Some(4.0))?;
    let s = result?;
    assert_eq!((s.written, s.skipped_rate), (2, 4));
    assert!(s.report().contains("4 by --rate"), "{}", s.report());
    let ds = Dataset::load(&dir.path().join("out"))?;
    let idx: Vec<i64> = ds
        .frames
        .iter()
        .filter_map(|f| f.stamp_ns)
        .map(|t| (t - T0_NS) / FRAME_NS)
        .collect();
    assert_eq!(idx, [0, 3]);
    for bad in [0.0, -1.0, f64::NAN] {
        let msg = error_of(&Recording::default(), false, |s| s.rate_hz = Some(bad))?;
        assert!(msg.contains("--rate"), "{msg}");
    }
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

/// The import of `frames` (recorded as rgb8 with camera_info) resized to `size`.
fn import_resized(
    frames: &[(RgbImage, RgbImage)],
    size: (u32, u32),
) -> Result<(tempfile::TempDir, ImportSummary), Box<dyn std::error::Error>> {
    let dir = tempfile::tempdir()?;
    let bag = dir.path().join("rec.mcap");
    write_mcap(&bag, &Recording::default().messages(frames))?;
    let mut spec = spec(dir.path(), bag)?;
    spec.resize = Some(size);
    let summary = import(&spec, &NoProgress)?;
    Ok((dir, summary))
}

/// A ground point that every test pose shows well inside the test camera's image.
fn ground_point() -> nalgebra::Vector3<f64> {
    nalgebra::Vector3::new(0.05, 1.5, 0.0)
}

/// Frames of a dark field with a Gaussian spot (sigma 1.5 px) where each camera of the test
/// rig sees [`ground_point`] at the poses of [`pose_at`].
fn spot_frames(n: usize) -> Result<Vec<(RgbImage, RgbImage)>, Box<dyn std::error::Error>> {
    use adacrop_geometry::{Camera, CameraView};
    let rig = test_rig();
    let (w, h) = (rig.camera.width, rig.camera.height);
    let spot = |camera: Camera, i: usize| -> Result<RgbImage, Box<dyn std::error::Error>> {
        let pose = pose_at(i as i64 * FRAME_NS);
        let [u, v] = CameraView::new(&rig, &pose, camera)
            .project_world(&ground_point())
            .ok_or("ground point behind the camera")?;
        let margin = 8.0;
        assert!(
            u > margin && u < f64::from(w) - margin && v > margin && v < f64::from(h) - margin,
            "spot at ({u}, {v}) is near the edge"
        );
        Ok(RgbImage::from_fn(w, h, |x, y| {
            let d2 = (f64::from(x) - u).powi(2) + (f64::from(y) - v).powi(2);
            let g = (SPOT_BACKGROUND + 240.0 * (-d2 / (2.0 * 1.5 * 1.5)).exp()).round() as u8;
            image::Rgb([g, g, g])
        }))
    };
    (0..n)
        .map(|i| Ok((spot(Camera::Left, i)?, spot(Camera::Right, i)?)))
        .collect()
}

/// Grey level of the field around the spot of [`spot_frames`].
const SPOT_BACKGROUND: f64 = 10.0;

/// Where an image of [`spot_frames`] shows its spot: the centroid of the levels above the field.
fn spot_centroid(image: &RgbImage) -> [f64; 2] {
    let (mut sum, mut su, mut sv) = (0.0, 0.0, 0.0);
    for (x, y, p) in image.enumerate_pixels() {
        let m = (f64::from(p.0[0]) - SPOT_BACKGROUND).max(0.0);
        sum += m;
        su += m * f64::from(x);
        sv += m * f64::from(y);
    }
    [su / sum, sv / sum]
}

#[test]
fn resize_to_half_scales_images_and_intrinsics_together() -> TestResult {
    // The rendered field: every image is the triangle-filter resize of the recorded one.
    let (dir, summary) = import_resized(frames(), (32, 24))?;
    let out = dir.path().join("out");
    let dataset = Dataset::load(&out)?;
    let c = &dataset.rig.camera;
    // 64x48, fx fy 64, cx 31.5, cy 23.5 -> fx' = 64 * 32/64, cx' = (31.5 + 0.5) * 32/64 - 0.5.
    assert_eq!((c.width, c.height), (32, 24));
    assert_relative_eq!(c.fx, 32.0, epsilon = 1e-12);
    assert_relative_eq!(c.fy, 32.0, epsilon = 1e-12);
    assert_relative_eq!(c.cx, 15.5, epsilon = 1e-12);
    assert_relative_eq!(c.cy, 11.5, epsilon = 1e-12);
    assert_eq!(c.baseline_m, test_rig().camera.baseline_m);
    assert_eq!(
        (dataset.rig.mount, dataset.rig.field),
        (test_rig().mount, test_rig().field)
    );
    assert_eq!(summary.rig, dataset.rig);
    assert_eq!(summary.resized, Some(((64, 48), (32, 24))));
    let report = summary.report();
    for line in [
        "rig: camera 32x24, fx 32 fy 32, cx 15.5 cy 11.5, baseline 0.1200 m",
        "resized: images 64x48 -> 32x24 after rectification (bilinear, antialiased); camera scaled with them (fx x0.5, fy x0.5,",
    ] {
        assert!(report.contains(line), "{line}: {report}");
    }
    let loaded = dataset.load_all_frames(&out, &NoProgress)?;
    assert_eq!(loaded.len(), frames().len());
    for lf in &loaded {
        let i = ((lf.frame.stamp_ns.ok_or("no stamp")? - T0_NS) / FRAME_NS) as usize;
        let (l, r) = &frames()[i];
        let resized = |img: &RgbImage| {
            image::imageops::resize(img, 32, 24, adacrop_bag::import::RESIZE_FILTER)
        };
        let right = lf.right.as_ref().ok_or("no right image")?;
        assert_eq!(lf.left.dimensions(), (32, 24));
        assert!(
            lf.left == resized(l) && *right == resized(r),
            "frame {i} is not the resized recording"
        );
    }

    // A spot on the ground: where the written rig projects it is where the resized image shows
    // it, to 0.1 px (a principal point scaled as cx * W'/W would miss by 0.25 px).
    let spots = spot_frames(3)?;
    let (dir, _) = import_resized(&spots, (32, 24))?;
    let out = dir.path().join("out");
    let dataset = Dataset::load(&out)?;
    for lf in dataset.load_all_frames(&out, &NoProgress)? {
        let t = lf.frame.stamp_ns.ok_or("no stamp")? - T0_NS;
        let pose = pose_at(t);
        let right = lf.right.as_ref().ok_or("no right image")?;
        for (camera, image) in [
            (adacrop_geometry::Camera::Left, &lf.left),
            (adacrop_geometry::Camera::Right, right),
        ] {
            let want = adacrop_geometry::CameraView::new(&dataset.rig, &pose, camera)
                .project_world(&ground_point())
                .ok_or("behind the camera")?;
            let seen = spot_centroid(image);
            let err = ((seen[0] - want[0]).powi(2) + (seen[1] - want[1]).powi(2)).sqrt();
            assert!(
                err < 0.1,
                "{camera:?} at t {t}: spot seen at {seen:?}, projected at {want:?} ({err} px)"
            );
        }
    }
    Ok(())
}

#[test]
fn resize_scales_the_rig_parts_camera_each_axis_by_its_own_ratio() -> TestResult {
    let rec = Recording {
        camera_info: false,
        ..Recording::default()
    };
    let dir = tempfile::tempdir()?;
    let bag = write_bag(dir.path(), &rec, false)?;
    let mut spec = spec(dir.path(), bag)?;
    let parts = dir.path().join("full.json");
    std::fs::write(&parts, rig_parts_json(true))?;
    spec.rig_parts = RigParts::from_file(&parts)?;
    spec.resize = Some((48, 24));
    let summary = import(&spec, &NoProgress)?;
    assert!(summary.report().contains("(from --rig-parts)"));
    let dataset = Dataset::load(&spec.out)?;
    let c = &dataset.rig.camera;
    assert_eq!((c.width, c.height), (48, 24));
    assert_relative_eq!(c.fx, 64.0 * 0.75, epsilon = 1e-12);
    assert_relative_eq!(c.fy, 64.0 * 0.5, epsilon = 1e-12);
    assert_relative_eq!(c.cx, (31.5 + 0.5) * 0.75 - 0.5, epsilon = 1e-12);
    assert_relative_eq!(c.cy, (23.5 + 0.5) * 0.5 - 0.5, epsilon = 1e-12);
    assert_eq!(c.baseline_m, Some(0.12));
    let first = adacrop_data::read_rgb(&spec.out.join(&dataset.frames[0].left))?;
    assert_eq!(first.dimensions(), (48, 24));
    Ok(())
}

#[test]
fn bad_resize_sizes_are_one_line_errors() -> TestResult {
    for (size, want) in [
        ((0, 10), "--resize: 0x10: width and height must be > 0"),
        ((5, 0), "--resize: 5x0"),
    ] {
        let msg = error_of(&Recording::default(), false, |s| s.resize = Some(size))?;
        assert!(msg.starts_with(want), "{msg}");
    }
    for text in ["0x10", "abc", "32x", "32*24"] {
        let msg = adacrop_bag::parse_resize(text)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            msg.starts_with("--resize: ") && !msg.contains('\n'),
            "{text}: {msg}"
        );
    }
    Ok(())
}

#[test]
fn raw_streams_are_resized_after_rectification() -> TestResult {
    let rec = Recording {
        distortion: vec![-0.1, 0.02, 0.0, 0.0, 0.0],
        ..Recording::default()
    };
    let (full_dir, full) = run(&rec, false, |_| {})?;
    let (half_dir, half) = run(&rec, false, |s| s.resize = Some((32, 24)))?;
    let (full, half) = (full?, half?);
    assert!(full.rectified.is_some() && half.rectified.is_some());
    assert!(half.report().contains("resized: images 64x48 -> 32x24"));
    let (a, b) = (full_dir.path().join("out"), half_dir.path().join("out"));
    let (da, db) = (Dataset::load(&a)?, Dataset::load(&b)?);
    for (fa, fb) in da.frames.iter().zip(&db.frames) {
        for (pa, pb) in [
            (&fa.left, &fb.left),
            (
                fa.right.as_ref().ok_or("right")?,
                fb.right.as_ref().ok_or("right")?,
            ),
        ] {
            let rectified = adacrop_data::read_rgb(&a.join(pa))?;
            let want =
                image::imageops::resize(&rectified, 32, 24, adacrop_bag::import::RESIZE_FILTER);
            assert!(adacrop_data::read_rgb(&b.join(pb))? == want, "{pb}");
        }
    }
    Ok(())
}
