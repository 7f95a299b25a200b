//! Loader tests on tiny datasets in temporary folders: a good dataset round-trips, and each kind
//! of bad dataset is rejected with a message naming the frame and the problem.

use std::path::Path;

use adacrop_data::{DataError, Dataset, FrameProblem, NoProgress, Split};
use image::{Rgb, RgbImage};
use serde_json::{Value, json};

type TestResult = Result<(), Box<dyn std::error::Error>>;

const W: u32 = 16;
const H: u32 = 12;

fn rig_json(baseline: Value) -> Value {
    json!({
        "camera": {"width": W, "height": H, "fx": 10.0, "fy": 10.0, "cx": 8.0, "cy": 6.0, "baseline_m": baseline},
        "mount": {"height_m": 0.35, "tilt_down_deg": 5.0},
        "field": {"row_spacing_m": 0.76, "robot_width_m": 0.32}
    })
}

fn labels() -> Value {
    json!({
        "left": {"vanishing_point": [8.0, 3.0], "left_intercept": [-4.0, 11.0], "right_intercept": [20.0, 11.0]},
        "right": {"vanishing_point": [8.0, 3.0], "left_intercept": [-6.0, 11.0], "right_intercept": [18.0, 11.0]}
    })
}

/// The colour of frame `i`'s left (`side = 0`) or right (`side = 1`) image.
fn colour(i: usize, side: u8) -> Rgb<u8> {
    Rgb([10 + 40 * i as u8, 100 + side * 50, 200])
}

/// Three stereo frames (train, adapt unlabelled, val), each image a distinct solid colour.
fn good_json() -> Value {
    json!({
        "format": "adacrop-dataset/1",
        "name": "tiny",
        "rig": rig_json(json!(0.12)),
        "frames": [
            {"id": "f0", "left": "left/f0.png", "right": "right/f0.png", "imu_roll_deg": 1.5,
             "split": "train", "keypoints": labels()},
            {"id": "f1", "left": "left/f1.png", "right": "right/f1.png", "imu_roll_deg": null,
             "split": "adapt", "keypoints": null},
            {"id": "f2", "left": "left/f2.png", "right": "right/f2.png", "imu_roll_deg": -0.5,
             "split": "val", "keypoints": labels(),
             "pose": {"lateral_offset_m": 0.1, "heading_deg": 2.0, "pitch_deg": 0.0, "roll_deg": -0.4}}
        ]
    })
}

fn write_images(dir: &Path, frames: usize) -> TestResult {
    for side in ["left", "right"] {
        std::fs::create_dir_all(dir.join(side))?;
    }
    for i in 0..frames {
        RgbImage::from_pixel(W, H, colour(i, 0)).save(dir.join(format!("left/f{i}.png")))?;
        RgbImage::from_pixel(W, H, colour(i, 1)).save(dir.join(format!("right/f{i}.png")))?;
    }
    Ok(())
}

fn write_json(dir: &Path, value: &Value) -> TestResult {
    std::fs::write(
        dir.join("dataset.json"),
        serde_json::to_string_pretty(value)?,
    )?;
    Ok(())
}

/// A good dataset folder, its JSON changed by `edit`, then the folder changed by `files`.
fn make(
    edit: impl FnOnce(&mut Value),
    files: impl FnOnce(&Path) -> TestResult,
) -> Result<tempfile::TempDir, Box<dyn std::error::Error>> {
    let dir = tempfile::tempdir()?;
    write_images(dir.path(), 3)?;
    let mut value = good_json();
    edit(&mut value);
    write_json(dir.path(), &value)?;
    files(dir.path())?;
    Ok(dir)
}

fn no_files(_: &Path) -> TestResult {
    Ok(())
}

/// Load a dataset that must fail; return the error and its message.
fn load_err(
    edit: impl FnOnce(&mut Value),
    files: impl FnOnce(&Path) -> TestResult,
) -> Result<(DataError, String), Box<dyn std::error::Error>> {
    let dir = make(edit, files)?;
    match Dataset::load(dir.path()) {
        Ok(_) => Err("the bad dataset was accepted".into()),
        Err(e) => {
            let msg = e.to_string();
            Ok((e, msg))
        }
    }
}

fn frame(value: &mut Value, i: usize) -> &mut Value {
    &mut value["frames"][i]
}

fn assert_names(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "message {msg:?} does not mention {p:?}");
    }
}

#[test]
fn good_dataset_loads_in_order_and_round_trips_through_write() -> TestResult {
    let dir = make(|_| {}, no_files)?;
    let dataset = Dataset::load(dir.path())?;
    assert_eq!(dataset.frames.len(), 3);
    assert_eq!(dataset.frames[1].split, Split::Adapt);
    assert!(dataset.frames[1].keypoints.is_none());
    assert_eq!(
        dataset
            .split_frames(Split::Val)
            .map(|(i, _)| i)
            .collect::<Vec<_>>(),
        vec![2]
    );
    // Decoded in parallel, returned in the order asked for, with the right pixels.
    let loaded = dataset.load_frames(dir.path(), &[2, 0, 1], &NoProgress)?;
    assert_eq!(
        loaded.iter().map(|f| f.index).collect::<Vec<_>>(),
        vec![2, 0, 1]
    );
    for f in &loaded {
        assert_eq!(*f.left.get_pixel(3, 4), colour(f.index, 0));
        assert_eq!(
            f.right.as_ref().map(|r| *r.get_pixel(0, 0)),
            Some(colour(f.index, 1))
        );
    }
    // Writing and re-reading gives the same dataset.
    let out = tempfile::tempdir()?;
    dataset.write(out.path())?;
    assert_eq!(Dataset::read(out.path())?, dataset);
    let err = dataset.load_frames(dir.path(), &[3], &NoProgress);
    assert!(matches!(
        err,
        Err(DataError::FrameIndexOutOfRange {
            index: 3,
            len: 3,
            ..
        })
    ));
    Ok(())
}

/// `stamp_ns` is optional: datasets without it load as before (and write without it); one
/// with it keeps it through load and write, and a non-integer is an error naming the frame.
#[test]
fn frame_stamps_are_optional_and_kept() -> TestResult {
    let dir = make(|_| {}, no_files)?;
    let old = Dataset::load(dir.path())?;
    assert!(old.frames.iter().all(|f| f.stamp_ns.is_none()));
    assert!(!serde_json::to_string(&old)?.contains("stamp_ns"));
    let stamp = 1_700_000_000_123_456_789_i64;
    let dir = make(|v| frame(v, 1)["stamp_ns"] = json!(stamp), no_files)?;
    let dataset = Dataset::load(dir.path())?;
    assert_eq!(dataset.frames[1].stamp_ns, Some(stamp));
    assert_eq!(dataset.frames[0].stamp_ns, None);
    let out = tempfile::tempdir()?;
    dataset.write(out.path())?;
    assert_eq!(Dataset::read(out.path())?, dataset);
    let (_, msg) = load_err(|v| frame(v, 2)["stamp_ns"] = json!(1.5), no_files)?;
    assert_names(&msg, &["f2", "expected i64"]);
    Ok(())
}

#[test]
fn wrong_format_tag() -> TestResult {
    let (e, msg) = load_err(|v| v["format"] = json!("adacrop-dataset/2"), no_files)?;
    assert!(matches!(e, DataError::FormatTag { .. }));
    assert_names(&msg, &["adacrop-dataset/2", "adacrop-dataset/1"]);
    let (_, msg) = load_err(|v| v["format"] = json!(null), no_files)?;
    assert_names(&msg, &["format tag is null"]);
    Ok(())
}

#[test]
fn invalid_rig_names_the_field() -> TestResult {
    let (e, msg) = load_err(|v| v["rig"]["camera"]["fx"] = json!(-1.0), no_files)?;
    assert!(matches!(e, DataError::Rig(_)));
    assert_names(&msg, &["camera.fx", "rig"]);
    Ok(())
}

#[test]
fn missing_image() -> TestResult {
    let (e, msg) = load_err(
        |_| {},
        |d| Ok(std::fs::remove_file(d.join("right/f1.png"))?),
    )?;
    assert!(matches!(
        e,
        DataError::Frame {
            problem: FrameProblem::MissingImage { .. },
            ..
        }
    ));
    assert_names(
        &msg,
        &[
            "frame 1 (id \"f1\")",
            "right image",
            "f1.png",
            "cannot be opened",
        ],
    );
    Ok(())
}

#[test]
fn unreadable_image() -> TestResult {
    let (_, msg) = load_err(
        |_| {},
        |d| {
            Ok(std::fs::write(
                d.join("left/f2.png"),
                b"not an image at all",
            )?)
        },
    )?;
    assert_names(
        &msg,
        &["frame 2 (id \"f2\")", "left image", "not a readable image"],
    );
    Ok(())
}

#[test]
fn image_corrupt_past_its_header_fails_when_decoded() -> TestResult {
    let dir = make(
        |_| {},
        |d| {
            let path = d.join("left/f1.png");
            let noisy =
                RgbImage::from_fn(W, H, |x, y| Rgb([(x * 13 + y * 7) as u8, (x * y) as u8, 3]));
            noisy.save(&path)?;
            let bytes = std::fs::read(&path)?;
            std::fs::write(&path, &bytes[..bytes.len() - 30])?;
            Ok(())
        },
    )?;
    let dataset = Dataset::load(dir.path())?; // the header is intact
    let err = dataset
        .load_all_frames(dir.path(), &NoProgress)
        .err()
        .ok_or("truncated image decoded")?;
    assert_names(
        &err.to_string(),
        &["frame 1 (id \"f1\")", "left image", "not a readable image"],
    );
    Ok(())
}

#[test]
fn image_size_not_the_rigs() -> TestResult {
    let (e, msg) = load_err(
        |_| {},
        |d| Ok(RgbImage::new(20, 12).save(d.join("left/f0.png"))?),
    )?;
    assert!(matches!(
        e,
        DataError::Frame {
            problem: FrameProblem::WrongImageSize { found_w: 20, .. },
            ..
        }
    ));
    assert_names(&msg, &["frame 0 (id \"f0\")", "20x12", "16x12"]);
    Ok(())
}

#[test]
fn nan_in_labels() -> TestResult {
    // JSON has no NaN: a file with one is a schema error naming the frame.
    let dir = make(|_| {}, no_files)?;
    let text = std::fs::read_to_string(dir.path().join("dataset.json"))?;
    let text = text.replacen("-4.0", "NaN", 1);
    let err = Dataset::from_json_str(&text, "t.json")
        .err()
        .ok_or("NaN accepted")?;
    assert_names(&err.to_string(), &["t.json", "frame with id \"f0\"", "NaN"]);
    // In memory, NaN is caught by validation (and `write` validates first).
    let mut dataset = Dataset::load(dir.path())?;
    if let Some(k) = dataset.frames[2].keypoints.as_mut() {
        k.left.vanishing_point[1] = f64::NAN;
    }
    let err = dataset.write(dir.path()).err().ok_or("NaN written")?;
    assert_names(
        &err.to_string(),
        &[
            "frame 2 (id \"f2\")",
            "keypoints.left.vanishing_point[1]",
            "not finite",
        ],
    );
    let mut dataset = Dataset::load(dir.path())?;
    dataset.frames[1].imu_roll_deg = Some(f64::INFINITY);
    assert_names(
        &dataset
            .validate("x")
            .err()
            .ok_or("inf accepted")?
            .to_string(),
        &["frame 1", "imu_roll_deg"],
    );
    Ok(())
}

#[test]
fn missing_label_field() -> TestResult {
    let (e, msg) = load_err(
        |v| {
            if let Some(o) = frame(v, 2)["keypoints"]["right"].as_object_mut() {
                o.remove("right_intercept");
            }
        },
        no_files,
    )?;
    assert!(matches!(
        e,
        DataError::Frame {
            problem: FrameProblem::Schema(_),
            ..
        }
    ));
    assert_names(&msg, &["frame 2 (id \"f2\")", "right_intercept"]);
    let (_, msg) = load_err(
        |v| frame(v, 0)["keypoints"]["left"]["vanishing_point"] = json!([8.0]),
        no_files,
    )?;
    assert_names(&msg, &["frame 0 (id \"f0\")", "schema"]);
    Ok(())
}

#[test]
fn duplicate_ids() -> TestResult {
    let (e, msg) = load_err(|v| frame(v, 2)["id"] = json!("f0"), no_files)?;
    assert!(matches!(
        e,
        DataError::Frame {
            problem: FrameProblem::DuplicateId { first_index: 0, .. },
            ..
        }
    ));
    assert_names(&msg, &["frame 2 (id \"f0\")", "duplicate id", "frame 0"]);
    Ok(())
}

#[test]
fn bad_id() -> TestResult {
    let (_, msg) = load_err(|v| frame(v, 1)["id"] = json!("a/b"), no_files)?;
    assert_names(&msg, &["frame 1", "\"a/b\"", "not a valid id"]);
    Ok(())
}

#[test]
fn unknown_split() -> TestResult {
    let (_, msg) = load_err(|v| frame(v, 1)["split"] = json!("test"), no_files)?;
    assert_names(&msg, &["frame 1 (id \"f1\")", "test", "train"]);
    Ok(())
}

#[test]
fn unknown_field_in_a_frame_and_at_top_level() -> TestResult {
    let (_, msg) = load_err(|v| frame(v, 0)["depth"] = json!("d.png"), no_files)?;
    assert_names(&msg, &["frame 0 (id \"f0\")", "depth"]);
    let (_, msg) = load_err(|v| v["extra"] = json!(1), no_files)?;
    assert_names(&msg, &["unknown top-level field `extra`"]);
    Ok(())
}

#[test]
fn right_image_on_monocular_rig() -> TestResult {
    let (e, msg) = load_err(|v| v["rig"] = rig_json(json!(null)), no_files)?;
    assert!(matches!(
        e,
        DataError::Frame {
            problem: FrameProblem::RightImageOnMonocularRig { .. },
            ..
        }
    ));
    assert_names(&msg, &["frame 0 (id \"f0\")", "monocular", "right/f0.png"]);
    Ok(())
}

#[test]
fn monocular_dataset_is_accepted() -> TestResult {
    let dir = make(
        |v| {
            v["rig"] = rig_json(json!(null));
            for i in 0..3 {
                frame(v, i)["right"] = json!(null);
                if frame(v, i)["keypoints"].is_object() {
                    frame(v, i)["keypoints"]["right"] = json!(null);
                }
            }
        },
        no_files,
    )?;
    let dataset = Dataset::load(dir.path())?;
    assert!(!dataset.is_stereo());
    let loaded = dataset.load_frames(dir.path(), &[0], &NoProgress)?;
    assert!(loaded[0].right.is_none());
    Ok(())
}

#[test]
fn stereo_labels_without_right_image() -> TestResult {
    let (e, msg) = load_err(|v| frame(v, 2)["right"] = json!(null), no_files)?;
    assert!(matches!(
        e,
        DataError::Frame {
            problem: FrameProblem::RightKeypointsWithoutImage,
            ..
        }
    ));
    assert_names(
        &msg,
        &[
            "frame 2 (id \"f2\")",
            "right-camera keypoints but no right image",
        ],
    );
    Ok(())
}

#[test]
fn paths_escaping_the_folder() -> TestResult {
    for bad in ["../f0.png", "/tmp/f0.png", "left/../../f0.png"] {
        let (e, msg) = load_err(|v| frame(v, 1)["left"] = json!(bad), no_files)?;
        assert!(
            matches!(
                e,
                DataError::Frame {
                    problem: FrameProblem::PathEscapes { .. },
                    ..
                }
            ),
            "{bad}"
        );
        assert_names(&msg, &["frame 1 (id \"f1\")", bad, "stay inside"]);
    }
    Ok(())
}

#[test]
fn intercept_off_the_bottom_row() -> TestResult {
    let (_, msg) = load_err(
        |v| frame(v, 0)["keypoints"]["left"]["right_intercept"] = json!([20.0, 10.0]),
        no_files,
    )?;
    assert_names(
        &msg,
        &[
            "frame 0 (id \"f0\")",
            "keypoints.left.right_intercept",
            "v = 11",
        ],
    );
    Ok(())
}

#[test]
fn vanishing_point_below_the_bottom_row() -> TestResult {
    let (e, msg) = load_err(
        |v| frame(v, 0)["keypoints"]["left"]["vanishing_point"] = json!([8.0, 11.0]),
        no_files,
    )?;
    assert!(matches!(e, DataError::Frame { .. }), "{e:?}");
    assert_names(
        &msg,
        &[
            "frame 0 (id \"f0\")",
            "keypoints.left.vanishing_point",
            "v = 11",
        ],
    );
    Ok(())
}

#[test]
fn empty_and_malformed_files() -> TestResult {
    let (_, msg) = load_err(|v| v["frames"] = json!([]), no_files)?;
    assert_names(&msg, &["no frames"]);
    let dir = make(
        |_| {},
        |d| Ok(std::fs::write(d.join("dataset.json"), "{\"format\": ")?),
    )?;
    assert_names(
        &Dataset::load(dir.path())
            .err()
            .ok_or("accepted")?
            .to_string(),
        &["dataset.json", "invalid JSON"],
    );
    let empty = tempfile::tempdir()?;
    let err = Dataset::load(empty.path()).err().ok_or("accepted")?;
    assert!(matches!(err, DataError::Io { .. }));
    assert_names(&err.to_string(), &["dataset.json"]);
    Ok(())
}
