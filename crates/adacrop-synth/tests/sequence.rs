//! `generate_sequence`: a continuous drive renders deterministically, with stamps at 1e9/fps,
//! labels equal to the geometry of each frame's pose, IMU roll near the true roll, and a
//! dataset the loader accepts.

use adacrop_data::{Dataset, NoProgress};
use adacrop_geometry::projection::stereo_keypoints;
use adacrop_geometry::{Pose, Rig};
use adacrop_synth::{
    Domain, ImuSample, PoseRanges, RenderOptions, SequenceSpec, SequenceTiming, SplitPlan,
    Synthesizer, Trajectory, generate_sequence,
};

type TestResult = Result<(), Box<dyn std::error::Error>>;

fn tiny_rig() -> Rig {
    let mut rig = Rig::default_rig();
    rig.camera.width = 96;
    rig.camera.height = 64;
    rig.camera.fx = 53.0;
    rig.camera.fy = 53.0;
    rig.camera.cx = 47.5;
    rig.camera.cy = 31.5;
    rig
}

fn spec(seed: u64) -> Result<SequenceSpec, Box<dyn std::error::Error>> {
    Ok(SequenceSpec {
        seed,
        timing: SequenceTiming {
            seconds: 0.4,
            fps: 15.0,
            imu_hz: 200.0,
        },
        splits: SplitPlan::parse("val=2")?,
        poses: PoseRanges::default(),
    })
}

/// `(name, bytes)` of every file of a sequence folder.
type Files = Vec<(String, Vec<u8>)>;

fn files(dir: &std::path::Path) -> Result<Files, Box<dyn std::error::Error>> {
    let mut out = Vec::new();
    for sub in ["left", "right"] {
        let mut names: Vec<_> = std::fs::read_dir(dir.join(sub))?
            .map(|e| e.map(|e| e.path()))
            .collect::<Result<_, _>>()?;
        names.sort();
        for p in names {
            out.push((p.display().to_string(), std::fs::read(&p)?));
        }
    }
    for name in ["dataset.json", "imu.jsonl"] {
        out.push((name.to_string(), std::fs::read(dir.join(name))?));
    }
    Ok(out)
}

#[test]
fn sequence_is_deterministic_stamped_and_labelled_from_its_poses() -> TestResult {
    let synth = Synthesizer::new(
        Domain::resolve("early-corn")?,
        &tiny_rig(),
        RenderOptions { supersample: 1 },
    )?;
    let (a, b) = (tempfile::tempdir()?, tempfile::tempdir()?);
    let (ds, imu) = generate_sequence(&synth, &spec(4)?, a.path(), &NoProgress)?;
    generate_sequence(&synth, &spec(4)?, b.path(), &NoProgress)?;
    let (fa, fb) = (files(a.path())?, files(b.path())?);
    assert_eq!(fa.len(), 6 * 2 + 2);
    for (x, y) in fa.iter().zip(&fb) {
        assert!(x.1 == y.1, "{} differs between two runs", x.0);
    }

    // The loader accepts it (imu.jsonl is extra to the format).
    let loaded = Dataset::load(a.path())?;
    assert_eq!(loaded.frames.len(), 6);
    assert_eq!(ds.frames.len(), 6);

    let trajectory = Trajectory::new(
        4,
        &PoseRanges::default(),
        synth.rig().field.max_lateral_offset_m(),
    )?;
    let step = 1e9 / 15.0;
    let mut prev: Option<(i64, Pose)> = None;
    for (i, f) in ds.frames.iter().enumerate() {
        let stamp = f.stamp_ns.ok_or("stamp")?;
        assert!(
            (stamp as f64 - i as f64 * step).abs() <= 0.5,
            "stamp {stamp}"
        );
        let rec = f.pose.ok_or("pose")?;
        let pose = Pose::from_degrees(
            rec.lateral_offset_m,
            rec.heading_deg,
            rec.pitch_deg,
            rec.roll_deg,
        );
        let truth = trajectory.pose_at(stamp as f64 * 1e-9);
        assert!((pose.lateral_offset_m - truth.lateral_offset_m).abs() < 1e-12);
        assert!((pose.heading - truth.heading).abs() < 1e-12);
        // Labels are the geometry of the recorded pose.
        let want = stereo_keypoints(synth.rig(), &truth)?;
        let got = f.keypoints.as_ref().ok_or("keypoints")?;
        assert_eq!(got.left, want.left, "frame {i}");
        assert_eq!(got.right, want.right, "frame {i}");
        // IMU roll within noise and bias of the true roll.
        let roll = f.imu_roll_deg.ok_or("imu roll")?;
        assert!(
            (roll - rec.roll_deg).abs() < 0.5 + 4.0 * 0.5,
            "imu roll {roll} vs {}",
            rec.roll_deg
        );
        assert_eq!(Some(roll), imu.roll_at(stamp));
        if let Some((s0, p0)) = prev {
            assert!(stamp > s0);
            let dy = 0.5 * (stamp - s0) as f64 * 1e-9;
            assert!(
                (pose.lateral_offset_m - p0.lateral_offset_m).abs()
                    <= dy * 15f64.to_radians().tan() + 1e-9
            );
        }
        prev = Some((stamp, pose));
    }
    assert_eq!(ds.frames[0].split, adacrop_data::Split::Val);
    assert_eq!(ds.frames[2].split, adacrop_data::Split::Train);

    // imu.jsonl: parseable, strictly increasing stamps at 200 Hz, covering every frame.
    let text = std::fs::read_to_string(a.path().join("imu.jsonl"))?;
    let samples: Vec<ImuSample> = text
        .lines()
        .map(serde_json::from_str)
        .collect::<Result<_, _>>()?;
    assert_eq!(samples.len(), imu.samples.len());
    for (x, y) in samples.iter().zip(&imu.samples) {
        assert_eq!(x.stamp_ns, y.stamp_ns);
        assert!((x.roll_deg - y.roll_deg).abs() < 1e-9 && (x.pitch_deg - y.pitch_deg).abs() < 1e-9);
    }
    assert!(
        samples
            .windows(2)
            .all(|w| w[1].stamp_ns - w[0].stamp_ns == 5_000_000)
    );
    let last = ds.frames.last().and_then(|f| f.stamp_ns).ok_or("stamp")?;
    assert!(samples.last().ok_or("imu")?.stamp_ns >= last);

    // Another seed drives elsewhere.
    let c = tempfile::tempdir()?;
    let (dc, _) = generate_sequence(&synth, &spec(5)?, c.path(), &NoProgress)?;
    assert_ne!(dc.frames[0].pose, ds.frames[0].pose);
    Ok(())
}

#[test]
fn bad_timing_is_refused_before_rendering() -> TestResult {
    let synth = Synthesizer::new(
        Domain::resolve("early-corn")?,
        &tiny_rig(),
        RenderOptions { supersample: 1 },
    )?;
    let dir = tempfile::tempdir()?;
    let mut s = spec(1)?;
    s.timing.imu_hz = 5.0;
    let e = generate_sequence(&synth, &s, dir.path(), &NoProgress)
        .err()
        .ok_or("accepted imu_hz < fps")?;
    assert!(e.to_string().contains("--imu-hz"), "{e}");
    assert!(!dir.path().join("left").exists());
    Ok(())
}
