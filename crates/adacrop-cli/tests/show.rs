//! `adacrop show` end to end: tiny datasets in temporary folders, the real binary, and checks on
//! the PNGs it writes (sizes, marks where the keypoints are) and on its errors.

use std::path::Path;
use std::process::{Command, Output};

use image::{Rgb, RgbImage};
use serde_json::{Value, json};

type TestResult = Result<(), Box<dyn std::error::Error>>;

const W: u32 = 64;
const H: u32 = 48;
const PAD: u32 = 16;
const GAP: u32 = 4;
/// The documented label colour (docs/datasets.md, "Looking at a dataset").
const LABEL: Rgb<u8> = Rgb([255, 214, 0]);
const LEFT_BG: Rgb<u8> = Rgb([30, 90, 40]);
const RIGHT_BG: Rgb<u8> = Rgb([30, 40, 90]);

fn triple(vp: [f64; 2], left: f64, right: f64) -> Value {
    json!({"vanishing_point": vp, "left_intercept": [left, 47.0], "right_intercept": [right, 47.0]})
}

/// A stereo (or monocular) dataset of three frames; f1 is unlabelled.
fn write_dataset(dir: &Path, stereo: bool) -> TestResult {
    std::fs::create_dir_all(dir.join("img"))?;
    let mut frames = Vec::new();
    for i in 0..3 {
        let left = format!("img/l{i}.png");
        RgbImage::from_pixel(W, H, LEFT_BG).save(dir.join(&left))?;
        let right = if stereo {
            let right = format!("img/r{i}.png");
            RgbImage::from_pixel(W, H, RIGHT_BG).save(dir.join(&right))?;
            json!(right)
        } else {
            json!(null)
        };
        let keypoints = if i == 1 {
            json!(null)
        } else {
            json!({
                "left": triple([32.0, 10.0], -20.0, 56.0),
                "right": if stereo { triple([32.0, 10.0], -30.0, 46.0) } else { json!(null) },
            })
        };
        frames.push(
            json!({"id": format!("f{i}"), "left": left, "right": right, "imu_roll_deg": 0.0,
                           "split": "val", "keypoints": keypoints}),
        );
    }
    let dataset = json!({
        "format": "adacrop-dataset/1",
        "name": "tiny",
        "rig": {
            "camera": {"width": W, "height": H, "fx": 40.0, "fy": 40.0, "cx": 32.0, "cy": 24.0,
                       "baseline_m": if stereo { json!(0.12) } else { json!(null) }},
            "mount": {"height_m": 0.35, "tilt_down_deg": 5.0},
            "field": {"row_spacing_m": 0.76, "robot_width_m": 0.32}
        },
        "frames": frames
    });
    std::fs::write(
        dir.join("dataset.json"),
        serde_json::to_string_pretty(&dataset)?,
    )?;
    Ok(())
}

fn show(args: &[&str]) -> std::io::Result<Output> {
    Command::new(env!("CARGO_BIN_EXE_adacrop"))
        .arg("show")
        .args(args)
        .output()
}

fn read(path: &Path) -> Result<RgbImage, Box<dyn std::error::Error>> {
    Ok(image::open(path)
        .map_err(|e| format!("{}: {e}", path.display()))?
        .into_rgb8())
}

/// Whether a pixel within `r` of `(x, y)` has colour `c`.
fn near(image: &RgbImage, x: i64, y: i64, r: i64, c: Rgb<u8>) -> bool {
    (-r..=r).any(|dy| {
        (-r..=r).any(|dx| {
            let (px, py) = (x + dx, y + dy);
            px >= 0
                && py >= 0
                && (px as u32) < image.width()
                && (py as u32) < image.height()
                && *image.get_pixel(px as u32, py as u32) == c
        })
    })
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn draws_frames_and_contact_sheet() -> TestResult {
    let tmp = tempfile::tempdir()?;
    let (stereo_dir, mono_dir, out) = (
        tmp.path().join("field-a"),
        tmp.path().join("mono"),
        tmp.path().join("out"),
    );
    write_dataset(&stereo_dir, true)?;
    write_dataset(&mono_dir, false)?;
    let pad = PAD.to_string();
    let status = show(&[
        "--data",
        path(&stereo_dir)?,
        "--data",
        path(&mono_dir)?,
        "--out",
        path(&out)?,
        "--pad",
        &pad,
        "--tile-width",
        "32",
    ])?;
    assert!(status.status.success(), "show failed: {}", stderr(&status));

    // One picture per frame: padded left | padded right.
    let panel_w = W + 2 * PAD;
    let f0 = read(&out.join("field-a/f0.png"))?;
    assert_eq!(f0.dimensions(), (2 * panel_w + GAP, H + 2 * PAD));
    let o = i64::from(PAD);
    // Left panel: the vanishing point, the right intercept and a point halfway along the right
    // row line are marked; the left intercept is outside the canvas, but its row line leaves
    // through the left border.
    assert_eq!(*f0.get_pixel(PAD + 32, PAD + 10), LABEL);
    assert_eq!(*f0.get_pixel(PAD + 56, PAD + 47), LABEL);
    assert!(
        near(&f0, o + 44, o + 28, 1, LABEL),
        "right row line missing halfway"
    );
    assert!(
        (0..f0.height()).any(|y| *f0.get_pixel(0, y) == LABEL),
        "left row line should reach the border"
    );
    assert_eq!(
        *f0.get_pixel(PAD + 60, PAD + 2),
        LEFT_BG,
        "unmarked pixel changed"
    );
    // Right panel: the right camera's labels.
    let rx = panel_w + GAP + PAD;
    assert_eq!(*f0.get_pixel(rx + 32, PAD + 10), LABEL);
    assert_eq!(*f0.get_pixel(rx + 46, PAD + 47), LABEL);
    assert_eq!(
        *f0.get_pixel(rx + 56, PAD + 47),
        RIGHT_BG,
        "left camera's label drawn on the right image"
    );
    assert_eq!(*f0.get_pixel(rx + 2, PAD + 2), RIGHT_BG);
    // The unlabelled frame has no marks at all.
    let f1 = read(&out.join("field-a/f1.png"))?;
    assert!(
        f1.pixels().all(|p| *p != LABEL),
        "unlabelled frame has marks"
    );
    // Monocular frames are one panel wide.
    assert_eq!(
        read(&out.join("mono/f2.png"))?.dimensions(),
        (panel_w, H + 2 * PAD)
    );

    // Contact sheet: one row per --data, three tiles of the left image resized to 32 px wide.
    let (tw, th, tp) = (32, H * 32 / W, PAD * 32 / W);
    let sheet = read(&out.join("contact_sheet.png"))?;
    let (tile_w, tile_h) = (tw + 2 * tp, th + 2 * tp);
    assert_eq!(
        sheet.dimensions(),
        (3 * tile_w + 2 * GAP + 2 * GAP, 2 * tile_h + 3 * GAP)
    );
    // The first tile's vanishing point, at (32, 10) * 0.5 in the tile: ((u + 0.5) * s - 0.5).
    let vx = i64::from(GAP + tp) + 16;
    let vy = i64::from(GAP + tp) + 5;
    assert!(
        near(&sheet, vx, vy, 1, LABEL),
        "vanishing point not marked on the contact sheet"
    );
    Ok(())
}

fn path(p: &Path) -> Result<&str, Box<dyn std::error::Error>> {
    p.to_str().ok_or_else(|| "non-UTF-8 temp path".into())
}

#[test]
fn bad_input_fails_with_a_clear_line() -> TestResult {
    let tmp = tempfile::tempdir()?;
    let out = tmp.path().join("out");
    // No dataset there.
    let missing = tmp.path().join("nothing");
    let r = show(&["--data", path(&missing)?, "--out", path(&out)?])?;
    assert!(!r.status.success());
    let err = stderr(&r);
    assert!(
        err.contains("error:") && err.contains("dataset.json"),
        "unclear error: {err}"
    );

    // A missing image: the error names the frame.
    let dir = tmp.path().join("broken");
    write_dataset(&dir, true)?;
    std::fs::remove_file(dir.join("img/r1.png"))?;
    let r = show(&["--data", path(&dir)?, "--out", path(&out)?])?;
    assert!(!r.status.success());
    let err = stderr(&r);
    assert!(
        err.contains("frame 1 (id \"f1\")") && err.contains("right image"),
        "unclear error: {err}"
    );
    assert!(
        !out.join("contact_sheet.png").exists(),
        "wrote output for a bad dataset"
    );

    // A range past the end of the dataset.
    let good = tmp.path().join("good");
    write_dataset(&good, true)?;
    let r = show(&[
        "--data",
        path(&good)?,
        "--frames",
        "10..20",
        "--out",
        path(&out)?,
    ])?;
    assert!(!r.status.success());
    assert!(
        stderr(&r).contains("selects no frame"),
        "unclear error: {}",
        stderr(&r)
    );
    Ok(())
}
