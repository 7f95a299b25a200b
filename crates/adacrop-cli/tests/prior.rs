//! Integration tests of `adacrop prior`, driving the real binary.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

type TestResult = Result<(), Box<dyn std::error::Error>>;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn adacrop(args: &[&str]) -> Result<Output, std::io::Error> {
    Command::new(env!("CARGO_BIN_EXE_adacrop"))
        .args(args)
        .output()
}

/// Run `adacrop prior ... --json`, require success and parse stdout.
fn prior_json(extra: &[&str]) -> Result<serde_json::Value, Box<dyn std::error::Error>> {
    let mut args = vec!["prior", "--json"];
    args.extend_from_slice(extra);
    let out = adacrop(&args)?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "adacrop {args:?} failed: {stderr}");
    Ok(serde_json::from_slice(&out.stdout)?)
}

/// Run `adacrop prior` expecting failure; return stderr, checked to be one clear line.
fn prior_error(extra: &[&str]) -> Result<String, Box<dyn std::error::Error>> {
    let mut args = vec!["prior"];
    args.extend_from_slice(extra);
    let out = adacrop(&args)?;
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        !out.status.success(),
        "adacrop {args:?} succeeded: {stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(
        stderr.trim_end().lines().count(),
        1,
        "not one line: {stderr}"
    );
    assert!(stderr.starts_with("error: "), "{stderr}");
    assert!(out.stdout.is_empty(), "stdout on error: {:?}", out.stdout);
    Ok(stderr)
}

fn num(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

fn pair(v: &serde_json::Value) -> [f64; 2] {
    [num(&v[0]), num(&v[1])]
}

fn keys(v: &serde_json::Value) -> BTreeSet<&str> {
    v.as_object()
        .map(|m| m.keys().map(String::as_str).collect())
        .unwrap_or_default()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9 * b.abs().max(1.0)
}

/// The prior written out from the closed forms of docs/geometry.md, independently of the library.
struct Expected {
    o_max: f64,
    v_b: f64,
    width: f64,
    disparity: f64,
    vp: [f64; 2],
    left_cam_left: [f64; 2],
    left_cam_right: [f64; 2],
}

fn expected(h: f64, tilt_deg: f64, s: f64, robot: f64, b: f64) -> Expected {
    let (fx, fy, cx, cy, v_b) = (177.0, 177.0, 160.0, 112.0, 223.0);
    let a = f64::to_radians(tilt_deg);
    let t = (v_b - cy) / fy;
    let z0 = h / (a.sin() + t * a.cos());
    let o_max = 0.5 * (s - robot);
    let u = |x_row: f64, x_cam: f64| cx + fx * (x_row - x_cam) / z0;
    Expected {
        o_max,
        v_b,
        width: fx * s / z0,
        disparity: fx * b / z0,
        vp: [cx, cy - fy * a.tan()],
        left_cam_left: [u(-s / 2.0, o_max), u(-s / 2.0, -o_max)],
        left_cam_right: [u(s / 2.0, o_max), u(s / 2.0, -o_max)],
    }
}

fn assert_prior(v: &serde_json::Value, e: &Expected) {
    let top = BTreeSet::from([
        "lateral_offset_range_m",
        "intercept_row_v",
        "base_width_px",
        "intercept_disparity_px",
        "left",
        "right",
    ]);
    assert_eq!(keys(v), top, "{v}");
    let cam = BTreeSet::from(["vanishing_point", "left_intercept_u", "right_intercept_u"]);
    assert_eq!(keys(&v["left"]), cam);
    assert_eq!(keys(&v["right"]), cam);
    let range = pair(&v["lateral_offset_range_m"]);
    assert!(
        close(range[0], -e.o_max) && close(range[1], e.o_max),
        "{range:?}"
    );
    assert!(close(num(&v["intercept_row_v"]), e.v_b));
    assert!(close(num(&v["base_width_px"]), e.width), "{v}");
    assert!(close(num(&v["intercept_disparity_px"]), e.disparity), "{v}");
    for cam in ["left", "right"] {
        let vp = pair(&v[cam]["vanishing_point"]);
        assert!(
            close(vp[0], e.vp[0]) && close(vp[1], e.vp[1]),
            "{cam} VP {vp:?}"
        );
    }
    let ll = pair(&v["left"]["left_intercept_u"]);
    let lr = pair(&v["left"]["right_intercept_u"]);
    let rl = pair(&v["right"]["left_intercept_u"]);
    let rr = pair(&v["right"]["right_intercept_u"]);
    for i in 0..2 {
        assert!(close(ll[i], e.left_cam_left[i]), "{ll:?}");
        assert!(close(lr[i], e.left_cam_right[i]), "{lr:?}");
        assert!(close(rl[i], e.left_cam_left[i] - e.disparity), "{rl:?}");
        assert!(close(rr[i], e.left_cam_right[i] - e.disparity), "{rr:?}");
    }
}

#[test]
fn default_rig_json_matches_the_closed_forms() -> TestResult {
    let rig = repo_root().join("configs/rigs/default.json");
    let v = prior_json(&["--rig", &rig.display().to_string()])?;
    assert_prior(&v, &expected(0.35, 5.0, 0.76, 0.32, 0.12));
    // The rounded numbers of docs/geometry.md.
    assert!((num(&v["base_width_px"]) - 273.61).abs() < 0.005);
    assert!((num(&v["intercept_disparity_px"]) - 43.20).abs() < 0.005);
    let ll = pair(&v["left"]["left_intercept_u"]);
    assert!(
        (ll[0] + 56.01).abs() < 0.005 && (ll[1] - 102.40).abs() < 0.005,
        "{ll:?}"
    );
    Ok(())
}

#[test]
fn omitted_rig_is_the_default_rig() -> TestResult {
    let file = prior_json(&[
        "--rig",
        &repo_root()
            .join("configs/rigs/default.json")
            .display()
            .to_string(),
    ])?;
    let builtin = prior_json(&[])?;
    assert_eq!(file, builtin);
    Ok(())
}

#[test]
fn orchard_rig_json_matches_the_closed_forms() -> TestResult {
    let rig = repo_root().join("configs/rigs/orchard.json");
    let v = prior_json(&["--rig", &rig.display().to_string()])?;
    assert_prior(&v, &expected(1.0, 15.0, 5.0, 1.2, 0.12));
    // Intercepts far outside the 320 px image are reported, not clamped.
    assert!(pair(&v["left"]["left_intercept_u"])[0] < -500.0, "{v}");
    Ok(())
}

#[test]
fn table_shows_the_prior() -> TestResult {
    let out = adacrop(&["prior"])?;
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout)?;
    for needle in [
        "built-in default rig",
        "273.61",
        "43.20",
        "(160.00, 96.51)",
        "[-56.01, 102.40]",
        "[217.60, 376.01]",
        "[-99.21, 59.20]",
        "[-0.220, +0.220]",
    ] {
        assert!(text.contains(needle), "missing {needle:?} in\n{text}");
    }
    assert_eq!(
        text.lines()
            .filter(|l| l.trim_start().starts_with("left ") || l.trim_start().starts_with("right "))
            .count(),
        2,
        "{text}"
    );
    Ok(())
}

#[test]
fn monocular_rig_has_null_disparity_and_right() -> TestResult {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("mono.json");
    std::fs::write(
        &path,
        r#"{"camera": {"width": 320, "height": 224, "fx": 177.0, "fy": 177.0, "cx": 160.0, "cy": 112.0, "baseline_m": null},
            "mount": {"height_m": 0.35, "tilt_down_deg": 5.0},
            "field": {"row_spacing_m": 0.76, "robot_width_m": 0.32}}"#,
    )?;
    let v = prior_json(&["--rig", &path.display().to_string()])?;
    assert!(
        v["intercept_disparity_px"].is_null() && v["right"].is_null(),
        "{v}"
    );
    assert_eq!(keys(&v).len(), 6);
    let e = expected(0.35, 5.0, 0.76, 0.32, 0.12);
    assert!(close(num(&v["base_width_px"]), e.width));
    let out = adacrop(&["prior", "--rig", &path.display().to_string()])?;
    assert!(String::from_utf8(out.stdout)?.contains("monocular"));
    Ok(())
}

/// Write `text` as a rig file in a fresh temp dir and return (dir, path string).
fn rig_file(text: &str) -> Result<(tempfile::TempDir, String), std::io::Error> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("rig.json");
    std::fs::write(&path, text)?;
    let s = path.display().to_string();
    Ok((dir, s))
}

fn default_with(
    section: &str,
    key: &str,
    value: serde_json::Value,
) -> Result<String, Box<dyn std::error::Error>> {
    let text = std::fs::read_to_string(repo_root().join("configs/rigs/default.json"))?;
    let mut v: serde_json::Value = serde_json::from_str(&text)?;
    v[section][key] = value;
    Ok(v.to_string())
}

#[test]
fn missing_file_is_one_line_naming_it() -> TestResult {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("nope.json").display().to_string();
    let err = prior_error(&["--rig", &path])?;
    assert!(
        err.contains(&path) && err.contains("cannot read rig file"),
        "{err}"
    );
    // The OS cause is printed once.
    assert_eq!(err.matches("(os error 2)").count(), 1, "{err}");
    Ok(())
}

#[test]
fn malformed_json_is_one_line_naming_the_file() -> TestResult {
    let (_dir, path) = rig_file("{\"camera\": {\"width\": 320,")?;
    let err = prior_error(&["--rig", &path])?;
    assert!(
        err.contains(&path) && err.contains("invalid rig JSON") && err.contains("line 1"),
        "{err}"
    );
    Ok(())
}

#[test]
fn invalid_values_name_the_file_and_field() -> TestResult {
    use serde_json::json;
    let cases = [
        ("camera", "fx", json!(-177.0), "camera.fx", "positive"),
        (
            "camera",
            "cx",
            json!(400.0),
            "camera.cx",
            "inside the image",
        ),
        (
            "camera",
            "fy",
            json!("177"),
            "camera.fy",
            "must be a number",
        ),
        (
            "camera",
            "baseline_m",
            json!(-0.12),
            "camera.baseline_m",
            "positive",
        ),
        (
            "mount",
            "tilt_down_deg",
            json!(95.0),
            "mount.tilt_down_deg",
            "(-90, 90)",
        ),
        (
            "mount",
            "height_m",
            json!(0.0),
            "mount.height_m",
            "positive",
        ),
        (
            "field",
            "robot_width_m",
            json!(0.9),
            "field.robot_width_m",
            "narrower",
        ),
        (
            "field",
            "row_spacing_m",
            json!(null),
            "field.row_spacing_m",
            "must be a number",
        ),
    ];
    for (section, key, value, field, reason) in cases {
        let (_dir, path) = rig_file(&default_with(section, key, value)?)?;
        let err = prior_error(&["--rig", &path])?;
        assert!(
            err.contains(&path) && err.contains(&format!("`{field}`")) && err.contains(reason),
            "{field}: {err}"
        );
    }
    // Unknown and missing fields are named too.
    let (_dir, path) = rig_file(&default_with("mount", "roll_deg", json!(1.0))?)?;
    let err = prior_error(&["--rig", &path])?;
    assert!(
        err.contains(&path) && err.contains("`mount.roll_deg`"),
        "{err}"
    );
    let text = std::fs::read_to_string(repo_root().join("configs/rigs/default.json"))?;
    let mut v: serde_json::Value = serde_json::from_str(&text)?;
    if let Some(m) = v["mount"].as_object_mut() {
        m.remove("height_m");
    }
    let (_dir, path) = rig_file(&v.to_string())?;
    let err = prior_error(&["--rig", &path])?;
    assert!(
        err.contains(&path) && err.contains("`mount.height_m` is missing"),
        "{err}"
    );
    Ok(())
}
