//! The hand-worked numbers of docs/geometry.md, asserted (rounded as printed there, to 0.005).

use adacrop_geometry::canonical::{bottom_row_depth_m, canonical_triangle};
use adacrop_geometry::homography::{
    BaselineCorrection, canonical_from_image, canonical_from_image_triple, map_triple,
    recover_pitch_heading,
};
use adacrop_geometry::projection::stereo_keypoints;
use adacrop_geometry::pseudo_label::{LabelSource, SelectionRule, Violation};
use adacrop_geometry::{
    Camera, CameraView, GeometricPrior, GeometryError, KeypointTriple, Pose, PseudoLabelTolerances,
    PseudoLabeler, Rig, StereoKeypoints, navigation_from_keypoints,
};

type TestResult = Result<(), Box<dyn std::error::Error>>;

fn near(a: f64, b: f64) -> bool {
    (a - b).abs() < 0.005
}

fn assert_near(what: &str, got: f64, want: f64) {
    assert!(near(got, want), "{what}: got {got}, docs say {want}");
}

fn assert_intercepts(what: &str, t: &KeypointTriple, left: f64, right: f64) {
    assert_near(&format!("{what} left intercept"), t.left_intercept[0], left);
    assert_near(
        &format!("{what} right intercept"),
        t.right_intercept[0],
        right,
    );
    assert_eq!((t.left_intercept[1], t.right_intercept[1]), (223.0, 223.0));
}

/// Example 1: the canonical triangle of the default rig, and its prior.
#[test]
fn example_1_canonical_default_rig() -> TestResult {
    let rig = Rig::default_rig();
    let z0 = bottom_row_depth_m(&rig.camera.intrinsics(), 5.0, 0.35)?;
    assert!((z0 - 0.49165).abs() < 5e-6, "{z0}");
    assert_near("fx / z0", 177.0 / z0, 360.01);
    let c0 = canonical_triangle(&rig, 0.0, Camera::Left)?;
    assert_near("VP v", c0.vanishing_point[1], 96.51);
    assert_intercepts("o = 0 left image", &c0, 23.20, 296.80);
    let l = canonical_triangle(&rig, 0.2, Camera::Left)?;
    assert_intercepts("o = 0.2 left image", &l, -48.81, 224.80);
    let r = canonical_triangle(&rig, 0.2, Camera::Right)?;
    assert_intercepts("o = 0.2 right image", &r, -92.01, 181.60);
    let p = GeometricPrior::from_rig(&rig)?;
    assert_near("base width", p.base_width_px, 273.61);
    assert_near("disparity", p.intercept_disparity_px.ok_or("d")?, 43.20);
    let pr = p.right.ok_or("right")?;
    for (what, got, want) in [
        ("left cam left min", p.left.left_intercept_u[0], -56.01),
        ("left cam left max", p.left.left_intercept_u[1], 102.40),
        ("left cam right min", p.left.right_intercept_u[0], 217.60),
        ("left cam right max", p.left.right_intercept_u[1], 376.01),
        ("right cam left min", pr.left_intercept_u[0], -99.21),
        ("right cam left max", pr.left_intercept_u[1], 59.20),
        ("right cam right min", pr.right_intercept_u[0], 174.40),
        ("right cam right max", pr.right_intercept_u[1], 332.81),
    ] {
        assert_near(what, got, want);
    }
    // Heading 10 deg alone moves the VP left to u = cx - fx tan(10 deg) / cos(5 deg).
    let k = stereo_keypoints(&rig, &Pose::from_degrees(0.0, 10.0, 0.0, 0.0))?;
    assert_near("VP u at heading 10", k.left.vanishing_point[0], 128.67);
    assert_near("VP v at heading 10", k.left.vanishing_point[1], 96.51);
    Ok(())
}

/// Example 2: a posed frame, recovered and canonicalised.
#[test]
fn example_2_posed_frame() -> TestResult {
    let rig = Rig::default_rig();
    let pose = Pose::from_degrees(0.1, 10.0, 2.0, 5.0);
    let k = stereo_keypoints(&rig, &pose)?;
    let right = k.right.ok_or(GeometryError::NoRightCamera)?;
    assert_near("VP u", k.left.vanishing_point[0], 129.45);
    assert_near("VP v", k.left.vanishing_point[1], 105.42);
    assert_intercepts("left image", &k.left, -6.15, 244.26);
    assert_intercepts("right image", &right, -42.20, 200.73);
    let att = recover_pitch_heading(k.left.vanishing_point, pose.roll, &rig)?;
    assert!(
        (att.heading.to_degrees() - 10.0).abs() < 1e-9
            && (att.pitch.to_degrees() - 2.0).abs() < 1e-9
    );
    let h = canonical_from_image(&att, &rig);
    assert_near("H[0,0]", h[(0, 0)] / h[(2, 2)], 0.7594);
    let cl = canonical_from_image_triple(&k.left, &att, &rig, Camera::Left)?;
    assert_near("canonical VP u", cl.vanishing_point[0], 160.0);
    assert_near("canonical VP v", cl.vanishing_point[1], 96.51);
    assert_intercepts("canonical left", &cl, -12.81, 260.80);
    let rot = map_triple(&h, &right, 223.0)?;
    assert_intercepts("rotated right (no correction)", &rot, -61.84, 220.19);
    let centre = CameraView::new(&rig, &pose, Camera::Right).centre_world;
    assert!(
        (centre.x - 0.2178).abs() < 5e-5 && (centre.z - 0.3395).abs() < 5e-5,
        "{centre}"
    );
    let c = BaselineCorrection::for_camera(&att, &rig, Camera::Right)?;
    assert!((c.scale - 0.9701).abs() < 5e-5, "{c:?}");
    assert_near("correction shift", c.shift_px, -0.80);
    let cr = canonical_from_image_triple(&right, &att, &rig, Camera::Right)?;
    assert_intercepts("canonical right", &cr, -56.01, 217.60);
    let nav = navigation_from_keypoints(&k.left, pose.roll, &rig, Camera::Left)?;
    assert!((nav.lateral_offset_m - 0.1).abs() < 1e-9, "{nav:?}");
    Ok(())
}

/// Example 3: pseudo-label selection when the left prediction is 60 px off.
#[test]
fn example_3_pseudo_label() -> TestResult {
    let rig = Rig::default_rig();
    let pose = Pose::from_degrees(0.1, 10.0, 2.0, 5.0);
    let k = stereo_keypoints(&rig, &pose)?;
    let mut bad = k.left;
    bad.left_intercept[0] += 60.0;
    let sel =
        PseudoLabeler::new(&rig, PseudoLabelTolerances::default())?.with_rule(SelectionRule::Image);
    let s = sel.select(
        &StereoKeypoints {
            left: bad,
            right: k.right,
        },
        pose.roll,
    );
    let cl = s.left.canonical.ok_or("canonical")?;
    assert_near("canonical bad left intercept", cl.left_intercept[0], 62.60);
    match s.left.violations.as_slice() {
        [
            Violation::BaseWidth {
                width_px, error_px, ..
            },
        ] => {
            assert_near("width", *width_px, 198.20);
            assert_near("width error", *error_px, -75.41);
        }
        other => panic!("{other:?}"),
    }
    assert!(s.right.as_ref().is_some_and(|r| r.passed()));
    let label = s.left_label.ok_or("left label")?;
    assert_eq!(label.source, LabelSource::Transferred);
    assert_intercepts("transferred left", &label.keypoints, -6.15, 244.26);
    assert!(s.pair_violations.iter().any(|v| matches!(v,
        Violation::Disparity { disparity_px, .. } if near(*disparity_px, 118.61))));
    // The per-intercept rule (the default): the left intercept is labelled in neither image,
    // the right one in both, at its exact position.
    let s = sel.with_rule(SelectionRule::Intercept).select(
        &StereoKeypoints {
            left: bad,
            right: k.right,
        },
        pose.roll,
    );
    let (ll, rl) = (
        s.left_label.ok_or("left label")?,
        s.right_label.ok_or("right label")?,
    );
    assert_eq!(
        (ll.intercepts, rl.intercepts),
        ([false, true], [false, true])
    );
    assert_near(
        "left label right u",
        ll.keypoints.right_intercept[0],
        k.left.right_intercept[0],
    );
    Ok(())
}
