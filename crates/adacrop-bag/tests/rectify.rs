//! Raw (distorted) streams rectified on import: synthetic pinhole frames warped with a known
//! distortion, written with that distortion in camera_info, imported, and compared with the
//! pinhole frames; unknown models refused in one line.

mod common;

use std::path::Path;

use adacrop_bag::messages::{self, CameraInfo};
use adacrop_bag::rectify::RectifyMap;
use adacrop_bag::{BagError, ImportSummary, import};
use adacrop_data::{Dataset, NoProgress};
use adacrop_geometry::{Distortion, DistortionModel};
use common::*;
use image::RgbImage;

/// Pinhole frames rendered once for all tests.
fn frames() -> &'static [(RgbImage, RgbImage)] {
    static FRAMES: std::sync::OnceLock<Vec<(RgbImage, RgbImage)>> = std::sync::OnceLock::new();
    FRAMES.get_or_init(|| render_frames(3).unwrap_or_default())
}

const PLUMB_BOB: [f64; 5] = [-0.3, 0.09, 0.003, -0.002, 0.0];
const RATIONAL: [f64; 8] = [0.4, -0.05, 0.002, 0.001, 0.0, 0.7, 0.0, 0.0];
const EQUIDISTANT: [f64; 4] = [-0.02, 0.005, 0.0, 0.0];

/// Where raw pixel `(x, y)` of the test camera looks in the pinhole image: `K = P` is the test
/// rig's pinhole, so it is the pinhole projection of the undistorted point of `K^-1 (x, y, 1)`.
fn pinhole_of_raw(d: &Distortion, x: f64, y: f64) -> Option<[f64; 2]> {
    let c = test_rig().camera;
    let [xu, yu] = d.undistort([(x - c.cx) / c.fx, (y - c.cy) / c.fy]).ok()?;
    Some([c.fx * xu + c.cx, c.fy * yu + c.cy])
}

/// Bilinear sample of `img` at `(x, y)` (pixel centres at integers), `None` outside it.
fn bilinear(img: &RgbImage, x: f64, y: f64) -> Option<[f64; 3]> {
    let (w, h) = (f64::from(img.width()), f64::from(img.height()));
    if !(x >= 0.0 && y >= 0.0 && x <= w - 1.0 && y <= h - 1.0) {
        return None;
    }
    let (x0, y0) = (x.floor() as u32, y.floor() as u32);
    let (x1, y1) = (
        (x0 + 1).min(img.width() - 1),
        (y0 + 1).min(img.height() - 1),
    );
    let (ax, ay) = (x - f64::from(x0), y - f64::from(y0));
    let p = |xx, yy, c: usize| f64::from(img.get_pixel(xx, yy).0[c]);
    Some([0, 1, 2].map(|c| {
        (p(x0, y0, c) * (1.0 - ax) + p(x1, y0, c) * ax) * (1.0 - ay)
            + (p(x0, y1, c) * (1.0 - ax) + p(x1, y1, c) * ax) * ay
    }))
}

/// The raw image the distorted camera sees: each raw pixel samples the pinhole image at its
/// undistorted position (black outside it).
fn distort_image(pinhole: &RgbImage, d: &Distortion) -> RgbImage {
    RgbImage::from_fn(pinhole.width(), pinhole.height(), |x, y| {
        let value = pinhole_of_raw(d, f64::from(x), f64::from(y))
            .and_then(|[u, v]| bilinear(pinhole, u, v))
            .unwrap_or([0.0; 3]);
        image::Rgb(value.map(|c| c.round().clamp(0.0, 255.0) as u8))
    })
}

/// Set the distortion model of the recording's camera_info messages.
fn set_model(msgs: &mut [Msg], model: &str) -> TestResult {
    for m in msgs
        .iter_mut()
        .filter(|m| m.type_name == messages::CAMERA_INFO)
    {
        let mut info = CameraInfo::decode(&m.data)?;
        info.distortion_model = model.into();
        m.data = info.encode(true);
    }
    Ok(())
}

/// Import the frames warped with `model`/`d`, written with that camera_info.
fn import_raw(
    model: &str,
    d: &[f64],
) -> Result<(tempfile::TempDir, Result<ImportSummary, BagError>), Box<dyn std::error::Error>> {
    let raw: Vec<(RgbImage, RgbImage)> = match Distortion::from_ros(model, d) {
        Ok(dist) => frames()
            .iter()
            .map(|(l, r)| (distort_image(l, &dist), distort_image(r, &dist)))
            .collect(),
        // A model this crate does not know: the pixels do not matter.
        Err(_) => frames().to_vec(),
    };
    let rec = Recording {
        distortion: d.to_vec(),
        ..Recording::default()
    };
    let mut msgs = rec.messages(&raw);
    set_model(&mut msgs, model)?;
    let dir = tempfile::tempdir()?;
    let bag = dir.path().join("raw.mcap");
    write_mcap(&bag, &msgs)?;
    let spec = spec(dir.path(), bag)?;
    let result = import(&spec, &NoProgress);
    Ok((dir, result))
}

/// The 3x3 box mean of channel `c` at `(x, y)` (an interior pixel).
fn box_mean(img: &RgbImage, x: u32, y: u32, c: usize) -> f64 {
    let mut sum = 0.0;
    for yy in y - 1..=y + 1 {
        for xx in x - 1..=x + 1 {
            sum += f64::from(img.get_pixel(xx, yy).0[c]);
        }
    }
    sum / 9.0
}

/// Mean absolute difference (grey levels) of the 3x3 box means over the interior (`margin` px
/// from each border, at least 1): the resampling blur of a warp and its inverse on these
/// sharp 64x48 renders cancels out, a shift of a pixel does not.
fn interior_difference(a: &RgbImage, b: &RgbImage, margin: u32) -> f64 {
    let margin = margin.max(1);
    let mut sum = 0.0;
    let mut n = 0usize;
    for y in margin..a.height() - margin {
        for x in margin..a.width() - margin {
            for c in 0..3 {
                sum += (box_mean(a, x, y, c) - box_mean(b, x, y, c)).abs();
                n += 1;
            }
        }
    }
    sum / n as f64
}

/// Import a raw recording and check the rectified images and the map against the pinhole
/// truth.
fn check_model(model: &str, d: &[f64]) -> TestResult {
    let (dir, result) = import_raw(model, d)?;
    let summary = result?;
    let want = DistortionModel::from_ros_name(model)?;
    let [(lm, lc), (rm, rc)] = summary.rectified.ok_or("not rectified")?;
    assert_eq!((lm, rm), (want, want));
    assert!(lc > 0.99 && rc > 0.99, "{model}: coverage {lc} {rc}");
    let report = summary.report();
    assert!(
        report.contains(&format!(
            "rectified: raw streams undistorted to P's pinhole (left {model}"
        )) && report.contains("is named as a rectified topic"),
        "{report}"
    );

    // The map against the exact inverse: the raw pixel each rectified pixel samples looks at
    // that same pixel of the pinhole image.
    let dist = Distortion::from_ros(model, d)?;
    let info = camera_info(&test_rig(), false, d, None, T0_NS);
    let info = CameraInfo {
        distortion_model: model.into(),
        ..info
    };
    let map = RectifyMap::from_camera_info(&info)?;
    let mut worst: f64 = 0.0;
    for v in (0..48).step_by(3) {
        for u in (0..64).step_by(3) {
            let [x, y] = map.source(u, v).ok_or("no source")?;
            let [pu, pv] = pinhole_of_raw(&dist, x, y).ok_or("no inverse")?;
            worst = worst.max((pu - f64::from(u)).hypot(pv - f64::from(v)));
        }
    }
    assert!(worst < 1e-2, "{model}: map off by {worst} px");

    // The rectified images against the pinhole renders (and the raw ones, much farther off).
    let out = dir.path().join("out");
    let dataset = Dataset::load(&out)?;
    assert_eq!(dataset.rig, test_rig());
    let loaded = dataset.load_all_frames(&out, &NoProgress)?;
    assert_eq!(loaded.len(), frames().len());
    for (i, lf) in loaded.iter().enumerate() {
        let (l, r) = &frames()[i];
        let right = lf.right.as_ref().ok_or("no right image")?;
        let (dl, dr) = (
            interior_difference(&lf.left, l, 4),
            interior_difference(right, r, 4),
        );
        // What the measure gives for the raw images, and for the pinhole image one pixel off.
        let raw = (
            interior_difference(&distort_image(l, &dist), l, 4),
            interior_difference(&distort_image(r, &dist), r, 4),
        );
        let shifted = RgbImage::from_fn(64, 48, |x, y| *l.get_pixel(x.saturating_sub(1), y));
        let one_pixel = interior_difference(&shifted, l, 4);
        assert!(
            dl < 2.5 && dr < 2.5 && dl < 0.6 * raw.0 && dr < 0.6 * raw.1 && dl < 0.5 * one_pixel,
            "{model} frame {i}: rectified differs by {dl:.2} / {dr:.2} grey levels, raw by \
             {:.2} / {:.2}, a one-pixel shift by {one_pixel:.2}",
            raw.0,
            raw.1
        );
    }
    Ok(())
}

#[test]
fn plumb_bob_streams_are_rectified_to_the_pinhole_frames() -> TestResult {
    check_model("plumb_bob", &PLUMB_BOB)
}

#[test]
fn rational_polynomial_streams_are_rectified_to_the_pinhole_frames() -> TestResult {
    check_model("rational_polynomial", &RATIONAL)
}

#[test]
fn equidistant_streams_are_rectified_to_the_pinhole_frames() -> TestResult {
    check_model("equidistant", &EQUIDISTANT)
}

#[test]
fn an_unknown_model_is_a_one_line_error_naming_it() -> TestResult {
    let (dir, result) = import_raw("fov", &[0.9])?;
    let msg = result.err().map(|e| e.to_string()).unwrap_or_default();
    assert_eq!(
        msg,
        "/stereo/left/camera_info: cannot rectify the raw stream (fov D=[0.9]): unknown \
         distortion model `fov` (supported: plumb_bob, rational_polynomial, equidistant)"
    );
    assert!(!dir.path().join("out").exists());
    // Coefficients beyond the model's are refused too.
    let (_dir, result) = import_raw("plumb_bob", &[0.1, 0.0, 0.0, 0.0, 0.0, 0.2])?;
    let msg = result.err().map(|e| e.to_string()).unwrap_or_default();
    assert!(
        msg.contains("plumb_bob takes 5 coefficients") && !msg.contains('\n'),
        "{msg}"
    );
    Ok(())
}

#[test]
fn a_camera_in_the_rig_parts_leaves_raw_images_untouched() -> TestResult {
    // With the camera in --rig-parts, camera_info is not read: images are written as recorded.
    let dist = Distortion::from_ros("plumb_bob", &PLUMB_BOB)?;
    let raw: Vec<(RgbImage, RgbImage)> = frames()
        .iter()
        .map(|(l, r)| (distort_image(l, &dist), distort_image(r, &dist)))
        .collect();
    let rec = Recording {
        distortion: PLUMB_BOB.to_vec(),
        ..Recording::default()
    };
    let dir = tempfile::tempdir()?;
    let bag = dir.path().join("raw.mcap");
    write_mcap(&bag, &rec.messages(&raw))?;
    let mut spec = spec(dir.path(), bag)?;
    let parts = dir.path().join("parts-camera.json");
    std::fs::write(&parts, rig_parts_json(true))?;
    spec.rig_parts = adacrop_bag::RigParts::from_file(&parts)?;
    let summary = import(&spec, &NoProgress)?;
    assert!(summary.rectified.is_none());
    let out: &Path = &dir.path().join("out");
    let loaded = Dataset::load(out)?.load_all_frames(out, &NoProgress)?;
    assert!(loaded[0].left == raw[0].0);
    Ok(())
}
