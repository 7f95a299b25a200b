//! Import speed: stereo pairs per second of `adacrop_bag::import` on a rosbag2 MCAP bag of
//! 640x360 stereo pairs (raw rgb8 `Image` and JPEG `CompressedImage`), against a Python script
//! doing the same conversion with `rosbags` and Pillow (`import_rosbags.py`), on the same bag
//! files, alternating in rounds.
//!
//! `cargo bench -p adacrop-bag --bench import`; `ADACROP_BENCH_PAIRS` (default 100),
//! `ADACROP_BENCH_ROUNDS` (default 2), `ADACROP_BENCH_PYTHON` (default `python3`),
//! `ADACROP_BENCH_PNG_LEVEL` (Pillow's zlib level of the PNGs; its default, 6, when unset).
//! `RAYON_NUM_THREADS=1` runs our side on one thread, as the Python script runs.

#[path = "../tests/common/mod.rs"]
mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use adacrop_bag::import;
use adacrop_bag::messages;
use adacrop_data::NoProgress;
use common::*;
use image::RgbImage;

const WIDTH: u32 = 640;
const HEIGHT: u32 = 360;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// A textured 640x360 frame: smooth gradients, stripes that move with `i`, and noise (so that
/// neither PNG nor JPEG gets an unrealistically easy image).
fn frame(i: usize, shift: u32) -> RgbImage {
    let mut state = 0x9E37_79B9_7F4A_7C15u64 ^ (i as u64).wrapping_mul(0x2545_F491_4F6C_DD1D);
    RgbImage::from_fn(WIDTH, HEIGHT, |x, y| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let noise = (state & 0x1F) as u32;
        let xs = x + shift + 3 * i as u32;
        let stripe = if (xs / 24).is_multiple_of(3) { 60 } else { 0 };
        let r = (x * 160 / WIDTH + noise + stripe / 2).min(255) as u8;
        let g = (90 + y * 120 / HEIGHT + stripe + noise / 2).min(255) as u8;
        let b = (40 + (xs ^ y) % 64 + noise).min(255) as u8;
        image::Rgb([r, g, b])
    })
}

fn rig() -> adacrop_geometry::Rig {
    let mut rig = test_rig();
    rig.camera.width = WIDTH;
    rig.camera.height = HEIGHT;
    rig.camera.fx = 512.0;
    rig.camera.fy = 512.0;
    rig.camera.cx = 319.5;
    rig.camera.cy = 179.5;
    rig
}

/// The messages of `pairs` stereo pairs at 10 Hz, camera_info once, IMU at 100 Hz.
fn messages_of(pairs: usize, encoding: Encoding) -> Vec<Msg> {
    let rig = rig();
    let log = |stamp: i64| (stamp + 1_000_000) as u64;
    let mut out = Vec::new();
    for (topic, right) in [(LEFT_INFO, false), (RIGHT_INFO, true)] {
        let info = camera_info(&rig, right, &[0.0; 5], None, T0_NS);
        out.push(Msg {
            topic: topic.into(),
            type_name: messages::CAMERA_INFO,
            log_ns: log(T0_NS) - 500_000,
            data: info.encode(true),
        });
    }
    for i in 0..pairs {
        let t = T0_NS + i as i64 * FRAME_NS;
        for (topic, shift, extra) in [(LEFT, 0, 0), (RIGHT, 16, 1)] {
            let (data, type_name) = image_message(&frame(i, shift), t, encoding, true);
            out.push(Msg {
                topic: topic.into(),
                type_name,
                log_ns: log(t) + extra,
                data,
            });
        }
    }
    let end = pairs as i64 * FRAME_NS;
    let mut t = -2 * IMU_NS;
    while t <= end {
        out.push(Msg {
            topic: IMU_TOPIC.into(),
            type_name: messages::IMU,
            log_ns: log(T0_NS + t) + 2,
            data: imu_message(t, ImuMode::Orientation, [0.0; 3], true),
        });
        t += IMU_NS;
    }
    out.sort_by_key(|m| m.log_ns);
    out
}

/// One timed `import` of `bag` into a fresh folder under `dir`: pairs per second.
fn time_ours(dir: &Path, bag: &Path, pairs: usize) -> Res<f64> {
    let work = tempfile::tempdir_in(dir)?;
    let spec = spec(work.path(), bag.to_path_buf())?;
    let start = Instant::now();
    let summary = import(&spec, &NoProgress)?;
    let secs = start.elapsed().as_secs_f64();
    if summary.written != pairs {
        return Err(format!("ours wrote {} pairs, expected {pairs}", summary.written).into());
    }
    Ok(pairs as f64 / secs)
}

/// One run of the Python script on `bag`: its pairs per second (it times itself, without the
/// interpreter's start, the imports and building the typestore).
fn time_python(python: &str, script: &Path, dir: &Path, bag: &Path, pairs: usize) -> Res<f64> {
    let work = tempfile::tempdir_in(dir)?;
    let out = Command::new(python)
        .arg(script)
        .arg("--bag")
        .arg(bag)
        .arg("--out")
        .arg(work.path().join("out"))
        .args(["--left", LEFT, "--right", RIGHT, "--max-skew-ms", "5"])
        .args(["--expect", &pairs.to_string()])
        .args(
            std::env::var("ADACROP_BENCH_PNG_LEVEL")
                .ok()
                .map(|level| ["--compress-level".to_string(), level])
                .into_iter()
                .flatten(),
        )
        .output()?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        return Err(format!(
            "python failed: {}{}",
            stdout,
            String::from_utf8_lossy(&out.stderr)
        )
        .into());
    }
    stdout
        .lines()
        .find_map(|l| l.strip_prefix("python_pairs_per_s "))
        .and_then(|v| v.trim().parse().ok())
        .ok_or_else(|| format!("no python_pairs_per_s in: {stdout}").into())
}

/// Whether `python` imports rosbags and PIL; the reason when not.
fn python_ready(python: &str) -> Result<(), String> {
    match Command::new(python)
        .args(["-c", "import rosbags, PIL"])
        .output()
    {
        Ok(o) if o.status.success() => Ok(()),
        Ok(o) => Err(String::from_utf8_lossy(&o.stderr)
            .lines()
            .last()
            .unwrap_or("import failed")
            .to_string()),
        Err(e) => Err(format!("{python}: {e}")),
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if !n.is_multiple_of(2) {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn main() -> Res<()> {
    let pairs = env_usize("ADACROP_BENCH_PAIRS", 100).max(1);
    let rounds = env_usize("ADACROP_BENCH_ROUNDS", 2).max(1);
    let python = std::env::var("ADACROP_BENCH_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/import_rosbags.py");
    let python_ok = python_ready(&python);
    let dir = tempfile::tempdir()?;
    let formats: [(&str, Encoding, &str); 2] = [
        ("rgb8 raw", Encoding::Raw("rgb8", 0), "raw.mcap"),
        ("jpeg", Encoding::Jpeg, "jpeg.mcap"),
    ];
    let mut bags: Vec<PathBuf> = Vec::new();
    for (_, encoding, file) in &formats {
        let path = dir.path().join(file);
        write_mcap(&path, &messages_of(pairs, *encoding))?;
        bags.push(path);
    }
    println!(
        "import benchmark: {pairs} stereo pairs {WIDTH}x{HEIGHT} per bag (rosbag2 MCAP, \
         camera_info, IMU 100 Hz), {rounds} rounds alternating ours / Python; ours on {} rayon \
         threads, Python single-threaded (not controllable)",
        rayon::current_num_threads()
    );
    if let Err(why) = &python_ok {
        println!("Python comparison skipped ({python} lacks rosbags or Pillow: {why})");
    }
    let mut rows = Vec::new();
    for ((name, _, _), bag) in formats.iter().zip(&bags) {
        let mut ours = Vec::new();
        let mut theirs = Vec::new();
        for round in 0..rounds {
            let o = time_ours(dir.path(), bag, pairs)?;
            println!("  {name} round {}: ours {o:.1} pairs/s", round + 1);
            ours.push(o);
            if python_ok.is_ok() {
                let p = time_python(&python, &script, dir.path(), bag, pairs)?;
                println!("  {name} round {}: Python {p:.1} pairs/s", round + 1);
                theirs.push(p);
            }
        }
        rows.push((*name, median(&mut ours), median(&mut theirs)));
    }
    println!();
    println!("| format   | ours pairs/s | Python pairs/s | ratio |");
    println!("|----------|-------------:|---------------:|------:|");
    for (name, o, p) in rows {
        if p.is_nan() {
            println!("| {name:<8} | {o:>12.1} | {:>14} | {:>5} |", "skipped", "-");
        } else {
            println!("| {name:<8} | {o:>12.1} | {p:>14.1} | {:>4.2}x |", o / p);
        }
    }
    println!("(medians over {rounds} rounds)");
    Ok(())
}
