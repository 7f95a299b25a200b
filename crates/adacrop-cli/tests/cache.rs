//! Integration tests of `adacrop cache`, driving the real binary on a tiny dataset in a tempdir.

use std::path::Path;
use std::process::{Command, Output};

use adacrop_data::{Dataset, Frame, Split};
use adacrop_geometry::Rig;
use image::{Rgb, RgbImage};

type TestResult = Result<(), Box<dyn std::error::Error>>;

fn adacrop(args: &[&str]) -> Result<Output, std::io::Error> {
    Command::new(env!("CARGO_BIN_EXE_adacrop"))
        .args(args)
        .output()
}

/// Three stereo frames of the default rig's size (320x224), unlabelled (`adapt` split).
fn write_dataset(dir: &Path) -> TestResult {
    let rig = Rig::default_rig();
    let (w, h) = (rig.camera.width, rig.camera.height);
    let mut dataset = Dataset::new("tiny", rig);
    std::fs::create_dir_all(dir.join("images"))?;
    for i in 0..3u32 {
        let mut names = Vec::new();
        for side in ["l", "r"] {
            let shift = if side == "l" { 0 } else { 9 };
            let img = RgbImage::from_fn(w, h, |x, y| {
                Rgb([
                    ((x + shift + i * 30) % 256) as u8,
                    ((y * 3) % 256) as u8,
                    ((x ^ y) % 256) as u8,
                ])
            });
            let name = format!("images/{i:03}-{side}.png");
            img.save(dir.join(&name))?;
            names.push(name);
        }
        dataset.frames.push(Frame {
            id: format!("{i:03}"),
            left: names[0].clone(),
            right: Some(names[1].clone()),
            imu_roll_deg: Some(0.0),
            split: Split::Adapt,
            keypoints: None,
            pose: None,
            stamp_ns: None,
        });
    }
    dataset.write(dir)?;
    Ok(())
}

/// `(computed, present)` from the summary line.
fn counts(out: &Output) -> Result<(usize, usize), Box<dyn std::error::Error>> {
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "adacrop cache failed: {stderr}");
    let words: Vec<&str> = stdout.split_whitespace().collect();
    let after = |w: &str| -> Option<usize> {
        let i = words.iter().position(|x| *x == w)?;
        words.get(i + 1)?.trim_end_matches(',').parse().ok()
    };
    let computed = after("computed").ok_or(format!("no count in {stdout:?}"))?;
    let present = words
        .iter()
        .position(|x| *x == "already")
        .and_then(|i| words.get(i - 1)?.parse().ok())
        .ok_or(format!("no present count in {stdout:?}"))?;
    Ok((computed, present))
}

#[test]
fn cache_fills_once_then_finds_everything_present() -> TestResult {
    let tmp = tempfile::tempdir()?;
    let data = tmp.path().join("data");
    write_dataset(&data)?;
    let d = data.to_string_lossy().into_owned();
    // 3 frames x 2 images x (original + flipped).
    assert_eq!(
        counts(&adacrop(&["cache", "--data", &d, "--input-size", "56x84"])?)?,
        (12, 0)
    );
    assert_eq!(
        counts(&adacrop(&["cache", "--data", &d, "--input-size", "56x84"])?)?,
        (0, 12)
    );
    // The index lists every entry with its shape.
    let slug_dir = std::fs::read_dir(data.join(".adacrop-cache"))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .find(|p| p.to_string_lossy().ends_with("56x84"))
        .ok_or("no cache folder for 56x84")?;
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(slug_dir.join("f16/index.json"))?)?;
    let entries = index["entries"].as_object().ok_or("no entries")?;
    assert_eq!(entries.len(), 12);
    for e in entries.values() {
        assert_eq!(e["shape"], serde_json::json!([384, 4, 6]));
    }
    assert_eq!(index["frames"].as_object().map(|f| f.len()), Some(3));
    // f32 storage and no flips is a separate set of entries; another input size too.
    assert_eq!(
        counts(&adacrop(&[
            "cache",
            "--data",
            &d,
            "--input-size",
            "56x84",
            "--no-flip",
            "--f32"
        ])?)?,
        (6, 0)
    );
    let other = tmp.path().join("elsewhere");
    let o = other.to_string_lossy().into_owned();
    assert_eq!(
        counts(&adacrop(&[
            "cache",
            "--data",
            &d,
            "--input-size",
            "42x42",
            "--no-flip",
            "--cache-dir",
            &o
        ])?)?,
        (6, 0)
    );
    assert!(other.exists());
    Ok(())
}

#[test]
fn bad_arguments_are_clear_errors() -> TestResult {
    let tmp = tempfile::tempdir()?;
    let data = tmp.path().join("data");
    write_dataset(&data)?;
    let d = data.to_string_lossy().into_owned();
    for (args, needle) in [
        (vec!["--input-size", "100x100"], "multiples of 14"),
        (vec!["--input-size", "224"], "expected HxW"),
        (vec!["--weights", "w.safetensors"], "weight-free"),
        (vec!["--encoder", "resnet"], "unknown encoder"),
    ] {
        let mut all = vec!["cache", "--data", d.as_str()];
        all.extend(args.iter().copied());
        let out = adacrop(&all)?;
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(
            stderr.contains(needle),
            "{args:?}: stderr {stderr:?} lacks {needle:?}"
        );
    }
    assert!(
        !data.join(".adacrop-cache").exists(),
        "a failed run must not create a cache"
    );
    Ok(())
}

/// `(tensor name, f32 values)` pairs.
type Tensors = Vec<(String, Vec<f32>)>;

/// Every `(tensor name, f32 values)` of a cache folder, sorted by name.
fn cache_contents(root: &Path) -> Result<Tensors, Box<dyn std::error::Error>> {
    use adacrop_model::cache::{CacheDtype, FeatureCache, FeatureKey};
    use adacrop_model::encoder::{EncoderSpec, build_encoder};
    let encoder = build_encoder(
        &EncoderSpec::default(),
        &adacrop_model::backend::default_device(),
    )?;
    let cache = FeatureCache::open(root, &encoder.id(), CacheDtype::F16)?;
    let mut out = Vec::new();
    for name in cache.index().entries.keys() {
        let key = FeatureKey::from_tensor_name(name).ok_or("bad tensor name")?;
        out.push((name.clone(), cache.read_values(&key)?.0));
    }
    Ok(out)
}

#[test]
fn a_killed_run_resumes_and_ends_equal_to_a_clean_run() -> TestResult {
    let tmp = tempfile::tempdir()?;
    let data = tmp.path().join("data");
    write_dataset(&data)?;
    let d = data.to_string_lossy().into_owned();
    let killed_root = tmp.path().join("killed");
    let clean_root = tmp.path().join("clean");
    let (k, c) = (
        killed_root.to_string_lossy().into_owned(),
        clean_root.to_string_lossy().into_owned(),
    );

    // Default input size (224x308), one image per shard: kill as soon as the first shard lands.
    let mut child = Command::new(env!("CARGO_BIN_EXE_adacrop"))
        .args(["cache", "--data", &d, "--batch", "1", "--cache-dir", &k])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()?;
    let start = std::time::Instant::now();
    let mut killed = false;
    while start.elapsed() < std::time::Duration::from_secs(60) {
        if child.try_wait()?.is_some() {
            break;
        }
        let shards = walk_shards(&killed_root);
        if shards >= 1 {
            child.kill()?;
            killed = true;
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let _ = child.wait()?;
    let (computed, present) = counts(&adacrop(&[
        "cache",
        "--data",
        &d,
        "--batch",
        "1",
        "--cache-dir",
        &k,
    ])?)?;
    eprintln!("killed mid-run: {killed}; resumed run computed {computed}, reused {present}");
    assert_eq!(computed + present, 12);
    if killed {
        assert!(
            present >= 1,
            "the shard written before the kill was not reused"
        );
    }
    assert_eq!(
        counts(&adacrop(&["cache", "--data", &d, "--cache-dir", &c])?)?,
        (12, 0)
    );
    let (resumed, clean) = (cache_contents(&killed_root)?, cache_contents(&clean_root)?);
    assert_eq!(resumed.len(), 12);
    assert_eq!(resumed, clean);
    Ok(())
}

/// Number of completed shard files anywhere under `root`.
fn walk_shards(root: &Path) -> usize {
    let mut n = 0;
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in rd.filter_map(|e| e.ok()) {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if e.file_name().to_string_lossy().starts_with("shard-")
                && e.metadata().is_ok_and(|m| m.len() > 0)
            {
                // Written shards only (an empty one is a name reserved for a shard in progress).
                n += 1;
            }
        }
    }
    n
}

/// `ADACROP_CACHE_DIR` moves the default cache out of the dataset folder (the library's
/// default root, which train-source, adapt, eval and predict use too).
#[test]
fn the_cache_dir_variable_moves_the_default_cache() -> TestResult {
    let dir = tempfile::tempdir()?;
    let data = dir.path().join("data");
    write_dataset(&data)?;
    let shared = dir.path().join("shared-cache");
    let d = data.to_string_lossy().into_owned();
    let run = || {
        Command::new(env!("CARGO_BIN_EXE_adacrop"))
            .args(["cache", "--data", &d, "--input-size", "56x84"])
            .env("ADACROP_CACHE_DIR", &shared)
            .output()
    };
    assert_eq!(counts(&run()?)?, (12, 0));
    assert!(
        !data.join(".adacrop-cache").exists(),
        "cache written into the dataset"
    );
    assert!(walk_shards(&shared) >= 1, "no shard in $ADACROP_CACHE_DIR");
    assert_eq!(counts(&run()?)?, (0, 12));
    Ok(())
}
