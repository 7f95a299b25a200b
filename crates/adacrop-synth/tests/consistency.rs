//! Images and labels agree (issue 3 §3): debug markers on the labelled lines in both cameras,
//! physical disparity, distinct domains, no blank or saturated images, determinism across
//! thread counts, and domain validation errors that name the field.

use adacrop_data::{NoProgress, Split};
use adacrop_geometry::projection::stereo_keypoints;
use adacrop_geometry::{KeypointTriple, Pose, Rig};
use adacrop_synth::{
    Domain, GenerateSpec, PoseRanges, RenderOptions, SplitPlan, SynthError, Synthesizer,
};
use image::RgbImage;

type TestResult = Result<(), Box<dyn std::error::Error>>;

/// The default rig at half resolution (160 x 112), to keep tests fast.
fn tiny_rig() -> Rig {
    let mut rig = Rig::default_rig();
    rig.camera.width = 160;
    rig.camera.height = 112;
    rig.camera.fx = 88.5;
    rig.camera.fy = 88.5;
    rig.camera.cx = 79.5;
    rig.camera.cy = 55.5;
    rig
}

fn synth(name: &str) -> Result<Synthesizer, SynthError> {
    Synthesizer::new(
        Domain::resolve(name)?,
        &tiny_rig(),
        RenderOptions::default(),
    )
}

/// u of the labelled image line (vanishing point to intercept) at row v.
fn line_u(vp: [f64; 2], intercept: [f64; 2], v: f64) -> f64 {
    vp[0] + (v - vp[1]) * (intercept[0] - vp[0]) / (intercept[1] - vp[1])
}

/// Weighted centroid of marker (red) pixels of row `v` nearer to line `which` (0 = left, 1 =
/// right) than to the other; `None` when there is too little marker there or the run touches the
/// image border or the other line is close.
fn marker_centroid(img: &RgbImage, k: &KeypointTriple, v: u32, which: usize) -> Option<f64> {
    let vf = f64::from(v);
    let ul = line_u(k.vanishing_point, k.left_intercept, vf);
    let ur = line_u(k.vanishing_point, k.right_intercept, vf);
    if (ul - ur).abs() < 12.0 {
        return None;
    }
    let target = if which == 0 { ul } else { ur };
    let w = img.width();
    if target < 4.0 || target > f64::from(w) - 5.0 {
        return None;
    }
    let (mut sw, mut su) = (0.0, 0.0);
    for u in 0..w {
        let p = img.get_pixel(u, v).0;
        let weight = (f64::from(p[0]) - f64::from(p[1])).max(0.0) / 255.0;
        if weight < 0.08 {
            continue;
        }
        let uf = f64::from(u);
        if (uf - target).abs() < (uf - if which == 0 { ur } else { ul }).abs() {
            sw += weight;
            su += weight * uf;
        }
    }
    (sw > 0.6).then(|| su / sw)
}

#[test]
fn debug_markers_lie_on_the_labelled_lines_in_both_cameras() -> TestResult {
    let s = synth("debug-markers")?;
    let mut checked = 0;
    let mut worst: f64 = 0.0;
    for i in 0..4 {
        let f = s.render_frame(11, i, &PoseRanges::default())?;
        let right = f.keypoints.right.ok_or("stereo rig has right labels")?;
        let right_img = f
            .images
            .right
            .as_ref()
            .ok_or("stereo rig has a right image")?;
        for (img, k) in [(&f.images.left, &f.keypoints.left), (right_img, &right)] {
            let v0 = (k.vanishing_point[1] + 8.0).max(0.0) as u32;
            for v in v0..img.height() {
                for which in 0..2 {
                    let Some(c) = marker_centroid(img, k, v, which) else {
                        continue;
                    };
                    let inter = if which == 0 {
                        k.left_intercept
                    } else {
                        k.right_intercept
                    };
                    let err = (c - line_u(k.vanishing_point, inter, f64::from(v))).abs();
                    worst = worst.max(err);
                    checked += 1;
                }
            }
        }
    }
    eprintln!("marker rows checked: {checked}, worst distance to the labelled line {worst:.3} px");
    assert!(checked > 150, "too few marker rows measured ({checked})");
    assert!(
        worst < 1.0,
        "a marker row is {worst:.2} px from its labelled line"
    );
    Ok(())
}

/// Weighted centroid of the red pixels of row `v` within 2.5 px of `u0`.
fn window_centroid(img: &RgbImage, u0: f64, v: u32) -> Option<f64> {
    let (mut sw, mut su) = (0.0, 0.0);
    for u in 0..img.width() {
        let uf = f64::from(u);
        if (uf - u0).abs() > 2.5 {
            continue;
        }
        let p = img.get_pixel(u, v).0;
        let w = (f64::from(p[0]) - f64::from(p[1])).max(0.0);
        sw += w;
        su += w * uf;
    }
    (sw > 10.0).then(|| su / sw)
}

#[test]
fn disparity_is_physical_zero_near_the_vp_and_the_intercept_disparity_at_the_bottom() -> TestResult
{
    let s = synth("debug-markers")?;
    let rig = *s.rig();
    let pose = Pose::from_degrees(0.0, 0.0, 0.0, 0.0);
    let pair = s.render_pose(&pose, 5);
    let k = stereo_keypoints(&rig, &pose)?;
    let kr = k.right.ok_or("right labels")?;
    let right_img = pair.right.as_ref().ok_or("right image")?;
    // The right crop row is inside both images at the bottom for this pose.
    let expected_bottom = k.left.right_intercept[0] - kr.right_intercept[0];
    assert!(
        expected_bottom > 10.0,
        "test pose should have a large bottom disparity"
    );
    let h = pair.left.height();
    let mut bottom = None;
    for v in (h - 6..h).rev() {
        if let (Some(a), Some(b)) = (
            marker_centroid(&pair.left, &k.left, v, 1),
            marker_centroid(right_img, &kr, v, 1),
        ) {
            let label = line_u(k.left.vanishing_point, k.left.right_intercept, f64::from(v))
                - line_u(kr.vanishing_point, kr.right_intercept, f64::from(v));
            bottom = Some((a - b, label, v));
            break;
        }
    }
    let (measured, label, v) = bottom.ok_or("no marker at the bottom rows")?;
    assert!(
        (measured - label).abs() < 1.0,
        "row {v}: disparity {measured:.2} px vs label {label:.2} px"
    );
    // At the bottom row itself the label disparity is the intercept disparity.
    if v == h - 1 {
        assert!((measured - expected_bottom).abs() < 1.0);
    }
    // Far content near the vanishing point: disparity tends to zero.
    let vp_v = k.left.vanishing_point[1];
    let mut far = Vec::new();
    // Rows 0.5..2.5 px below the VP see the ground 12..60 m away (disparity (b/h) dv < 1 px).
    for v in ((vp_v + 0.5).ceil() as u32)..=((vp_v + 2.5).floor() as u32) {
        for (il, ir) in [
            (k.left.left_intercept, kr.left_intercept),
            (k.left.right_intercept, kr.right_intercept),
        ] {
            let a = window_centroid(
                &pair.left,
                line_u(k.left.vanishing_point, il, f64::from(v)),
                v,
            );
            let b = window_centroid(right_img, line_u(kr.vanishing_point, ir, f64::from(v)), v);
            if let (Some(a), Some(b)) = (a, b) {
                far.push(a - b);
            }
        }
    }
    assert!(
        !far.is_empty(),
        "no marker content near the vanishing point"
    );
    eprintln!("disparity at the bottom {measured:.2} px (label {label:.2}); near the VP {far:?}");
    for d in &far {
        assert!(
            d.abs() < 1.0,
            "disparity near the VP should vanish, got {d:.2} px"
        );
        assert!(d.abs() < 0.1 * expected_bottom);
    }
    Ok(())
}

/// Mean and standard deviation of each channel over some frames.
fn colour_stats(s: &Synthesizer) -> Result<[f64; 6], SynthError> {
    let mut sum = [0.0; 3];
    let mut sq = [0.0; 3];
    let mut n = 0.0;
    for i in 0..3 {
        let f = s.render_frame(3, i, &PoseRanges::default())?;
        for p in f.images.left.pixels() {
            for c in 0..3 {
                let x = f64::from(p.0[c]);
                sum[c] += x;
                sq[c] += x * x;
            }
            n += 1.0;
        }
    }
    let mut out = [0.0; 6];
    for c in 0..3 {
        out[c] = sum[c] / n;
        out[3 + c] = (sq[c] / n - out[c] * out[c]).max(0.0).sqrt();
    }
    Ok(out)
}

const SHIPPED: [&str; 4] = [
    "early-corn",
    "late-green-corn",
    "late-brown-corn",
    "orchard",
];

#[test]
fn shipped_domains_differ_and_no_image_is_blank_or_saturated() -> TestResult {
    let mut stats = Vec::new();
    for name in SHIPPED {
        let s = synth(name)?;
        for i in 0..3 {
            let f = s.render_frame(21, i, &PoseRanges::default())?;
            let right = f.images.right.as_ref().ok_or("right image")?;
            for img in [&f.images.left, right] {
                let n = f64::from(img.width() * img.height());
                let lum: Vec<f64> = img
                    .pixels()
                    .map(|p| {
                        0.299 * f64::from(p.0[0])
                            + 0.587 * f64::from(p.0[1])
                            + 0.114 * f64::from(p.0[2])
                    })
                    .collect();
                let mean = lum.iter().sum::<f64>() / n;
                let sd = (lum.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / n).sqrt();
                let clipped = img.pixels().filter(|p| p.0.contains(&255)).count() as f64 / n;
                let black = img.pixels().filter(|p| p.0.iter().all(|&c| c <= 2)).count() as f64 / n;
                assert!(
                    (20.0..=235.0).contains(&mean),
                    "{name} frame {i}: mean luminance {mean:.1}"
                );
                assert!(
                    sd > 8.0,
                    "{name} frame {i}: nearly blank (luminance sd {sd:.1})"
                );
                assert!(
                    clipped < 0.02,
                    "{name} frame {i}: {:.1} % saturated pixels",
                    100.0 * clipped
                );
                assert!(
                    black < 0.02,
                    "{name} frame {i}: {:.1} % black pixels",
                    100.0 * black
                );
            }
        }
        stats.push((name, colour_stats(&s)?));
    }
    for i in 0..stats.len() {
        for j in i + 1..stats.len() {
            let d: f64 = stats[i]
                .1
                .iter()
                .zip(&stats[j].1)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(
                d > 12.0,
                "{} and {} look alike (colour-statistics distance {d:.1})",
                stats[i].0,
                stats[j].0
            );
        }
    }
    Ok(())
}

#[test]
fn output_is_byte_identical_across_thread_counts() -> TestResult {
    let s = synth("late-brown-corn")?;
    let spec = GenerateSpec {
        frames: 3,
        seed: 42,
        splits: SplitPlan::parse("adapt=1,val=1")?,
        poses: PoseRanges::default(),
    };
    let mut dirs = Vec::new();
    for threads in [1, 2] {
        let dir = tempfile::tempdir()?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?;
        let dataset =
            pool.install(|| adacrop_synth::generate(&s, &spec, dir.path(), &NoProgress))?;
        assert_eq!(dataset.frames.len(), 3);
        let splits: Vec<Split> = dataset.frames.iter().map(|f| f.split).collect();
        assert_eq!(splits, vec![Split::Adapt, Split::Val, Split::Train]);
        dirs.push(dir);
    }
    let mut files = 0;
    for rel in ["dataset.json", "domain.json"]
        .iter()
        .map(|s| s.to_string())
        .chain((0..3).flat_map(|i| [format!("left/{i:06}.png"), format!("right/{i:06}.png")]))
    {
        let a = std::fs::read(dirs[0].path().join(&rel))?;
        let b = std::fs::read(dirs[1].path().join(&rel))?;
        assert!(a == b, "{rel} differs between 1 and 2 threads");
        files += 1;
    }
    assert_eq!(files, 8);
    // A different seed gives different images.
    let other = s.render_frame(43, 0, &PoseRanges::default())?;
    let same = s.render_frame(42, 0, &PoseRanges::default())?;
    assert_ne!(other.images.left.as_raw(), same.images.left.as_raw());
    Ok(())
}

#[test]
fn orchard_row_spacing_overrides_the_rig_and_labels_use_it() -> TestResult {
    let s = synth("orchard")?;
    assert_eq!(s.rig().field.row_spacing_m, 5.0);
    let f = s.render_frame(1, 0, &PoseRanges::default())?;
    assert_eq!(f.keypoints, stereo_keypoints(s.rig(), &f.pose)?);
    // The pose respects the physical offset bound of the wide rows.
    assert!(f.pose.lateral_offset_m.abs() <= s.rig().field.max_lateral_offset_m());
    // On this low default rig, 5 m rows and a turned or rolled robot can put a row's crossing
    // of the bottom image row beyond the horizon (seed 3, frame 0 did: a right intercept at
    // u = -30595 px with a negative stereo disparity); such poses are drawn again, so every
    // label is a ground point: both intercepts have a positive disparity.
    for (seed, frame) in [(3, 0), (3, 1), (3, 2), (1, 1), (2, 0), (7, 3)] {
        let f = s.render_frame(seed, frame, &PoseRanges::default())?;
        let right = f.keypoints.right.ok_or("stereo rig without right labels")?;
        for (l, r) in [
            (f.keypoints.left.left_intercept, right.left_intercept),
            (f.keypoints.left.right_intercept, right.right_intercept),
        ] {
            assert!(
                l[0] - r[0] > 0.0,
                "seed {seed} frame {frame}: disparity {}",
                l[0] - r[0]
            );
        }
    }
    Ok(())
}

#[test]
fn poses_stay_in_range_and_the_imu_is_noisy() -> TestResult {
    let s = synth("debug-markers")?;
    let ranges = PoseRanges::default();
    let mut diffs = Vec::new();
    for i in 0..40 {
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(i);
        let (p, imu) = s.sample_pose(&ranges, &mut rng);
        assert!(p.lateral_offset_m.abs() <= s.rig().field.max_lateral_offset_m() + 1e-12);
        assert!(p.heading.to_degrees().abs() <= 15.0 + 1e-9);
        assert!(p.pitch.to_degrees().abs() <= 3.0 + 1e-9);
        assert!(p.roll.to_degrees().abs() <= 6.0 + 1e-9);
        diffs.push(imu - p.roll.to_degrees());
    }
    let sd = (diffs.iter().map(|d| d * d).sum::<f64>() / diffs.len() as f64).sqrt();
    assert!(
        (0.25..1.0).contains(&sd),
        "IMU roll noise sd {sd:.2} deg, expected ~0.5"
    );
    Ok(())
}

fn shipped_json(name: &str) -> Result<String, Box<dyn std::error::Error>> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(format!("../../datasets/domains/{name}.json"));
    Ok(std::fs::read_to_string(path)?)
}

#[test]
fn domain_validation_errors_name_the_field() -> TestResult {
    let text = shipped_json("early-corn")?;
    // Every shipped domain parses.
    for name in SHIPPED.iter().chain(&["debug-markers"]) {
        Domain::from_json_str(&shipped_json(name)?, name)?;
    }
    let mut value: serde_json::Value = serde_json::from_str(&text)?;
    value["plant"]["height_m"] = serde_json::json!([0.5, 0.2]);
    let err = Domain::from_json_str(&value.to_string(), "x.json")
        .err()
        .ok_or("accepted min > max")?;
    assert!(err.to_string().contains("plant.height_m"), "{err}");

    let mut value: serde_json::Value = serde_json::from_str(&text)?;
    value["sensor"]["noise_sigma"] = serde_json::json!(-1.0);
    let err = Domain::from_json_str(&value.to_string(), "x.json")
        .err()
        .ok_or("accepted negative noise")?;
    assert!(err.to_string().contains("sensor.noise_sigma"), "{err}");

    let mut value: serde_json::Value = serde_json::from_str(&text)?;
    value["ground"]["soil_colour"] = serde_json::json!([1, 2, 3]);
    let err = Domain::from_json_str(&value.to_string(), "x.json")
        .err()
        .ok_or("accepted an unknown field")?;
    assert!(err.to_string().contains("soil_colour"), "{err}");

    let mut value: serde_json::Value = serde_json::from_str(&text)?;
    if let Some(layout) = value["layout"].as_object_mut() {
        layout.remove("plant_spacing_m");
    }
    let err = Domain::from_json_str(&value.to_string(), "x.json")
        .err()
        .ok_or("accepted a missing field")?;
    assert!(err.to_string().contains("plant_spacing_m"), "{err}");

    let err = Domain::resolve("no-such-domain")
        .err()
        .ok_or("resolved a missing domain")?;
    assert!(
        err.to_string().contains("early-corn"),
        "unknown-domain error should list the domains: {err}"
    );
    Ok(())
}

#[test]
fn split_plans_parse_and_reject_bad_input() -> TestResult {
    let plan = SplitPlan::parse("adapt=2,val=1")?;
    assert_eq!(
        plan.assign(4)?,
        vec![Split::Adapt, Split::Adapt, Split::Val, Split::Train]
    );
    for (bad, needle) in [
        ("adapt", "NAME=COUNT"),
        ("test=3", "unknown split"),
        ("val=x", "whole number"),
        ("val=1,val=2", "twice"),
    ] {
        let err = SplitPlan::parse(bad).err().ok_or(bad)?;
        assert!(err.to_string().contains(needle), "{bad}: {err}");
    }
    let err = SplitPlan::parse("adapt=3,val=2")?
        .assign(4)
        .err()
        .ok_or("oversubscribed")?;
    assert!(err.to_string().contains("5 frames"), "{err}");
    Ok(())
}
