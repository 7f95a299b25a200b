//! `adacrop follow` through the binary on a tiny drive: `--jsonl -` streams the same lines it
//! writes, a kill mid-drive leaves a loadable checkpoint and parseable predictions, bad input
//! fails in one line.

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{R, Res, adacrop, fails, fails_cleanly, ok, read_json, s, tiny_source};

/// A 1-epoch source checkpoint and a 2-s late-brown-corn drive at 10 frames/s, in `root`.
fn fixture(root: &Path) -> Res<(PathBuf, PathBuf, PathBuf)> {
    let (data, run) = tiny_source(root, 3)?;
    let drive = root.join("drive");
    ok(&[
        "synth",
        "--sequence",
        "--domain",
        "late-brown-corn",
        "--seconds",
        "2",
        "--fps",
        "10",
        "--seed",
        "4",
        "--out",
        s(&drive),
    ])?;
    Ok((data, run, drive))
}

/// Start `adacrop follow` on `drive` with `config` into `out`, 150 ms added to every frame.
fn spawn_slow_follow(run: &Path, drive: &Path, config: &Path, out: &Path) -> Res<Child> {
    Ok(Command::new(env!("CARGO_BIN_EXE_adacrop"))
        .args([
            "follow",
            "--checkpoint",
            s(run),
            "--source",
            s(drive),
            "--config",
            s(config),
            "--slow-predictor-ms",
            "150",
            "--out",
            s(out),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()?)
}

/// Wait (at most 60 s) until `path` holds `n` lines.
fn wait_for_lines(path: &Path, n: usize) -> R {
    let t0 = Instant::now();
    while std::fs::read_to_string(path)
        .map(|t| t.lines().count())
        .unwrap_or(0)
        < n
    {
        if t0.elapsed() > Duration::from_secs(60) {
            return Err(format!("{} has not {n} lines after 60 s", path.display()).into());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

/// A follow config for 20 frames: stage 1 after 4 pairs, one stage-2 job 4 pairs later.
fn tiny_follow_config(path: &Path) -> R {
    std::fs::write(
        path,
        r#"{"buffer": {"pairs": 6, "every_frames": 1},
  "schedule": {"stage1_at_pairs": 4, "stage2_every_pairs": 4, "stage2_jobs": 1},
  "adapt": {"stage1": {"steps": 2, "batch_pairs": 4}, "stage2": {"batch_size": 4}}}"#,
    )?;
    Ok(())
}

#[test]
fn follow_streams_its_predictions_and_survives_a_kill() -> R {
    let tmp = tempfile::tempdir()?;
    let root = tmp.path();
    let (data, run, drive) = fixture(root)?;
    let config = root.join("follow.json");
    tiny_follow_config(&config)?;

    // --jsonl - : stdout carries exactly the lines of predictions.jsonl; the summary goes to
    // stderr.
    let out = root.join("f");
    let o = adacrop(&[
        "follow",
        "--checkpoint",
        s(&run),
        "--source",
        s(&drive),
        "--config",
        s(&config),
        "--deterministic",
        "--jsonl",
        "-",
        "--out",
        s(&out),
    ])?;
    assert!(o.status.success(), "{o:?}");
    let written = std::fs::read_to_string(out.join("predictions.jsonl"))?;
    assert_eq!(String::from_utf8_lossy(&o.stdout), written);
    assert_eq!(written.lines().count(), 20);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("followed 20 of 20 frames"), "{stderr}");
    let report = read_json(&out.join("report.json"))?;
    assert_eq!(report["jobs"].as_array().map(Vec::len), Some(2));
    assert!(out.join("follow.png").is_file());
    ok(&["eval", "--checkpoint", s(&out), "--data", s(&data)])?;

    // Ctrl-C (SIGINT) mid-drive: the run stops after the frame in progress, exits 0 and
    // writes its report, marked interrupted.
    let interrupted = root.join("interrupted");
    let child = spawn_slow_follow(&run, &drive, &config, &interrupted)?;
    wait_for_lines(&interrupted.join("predictions.jsonl"), 3)?;
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()?;
    assert!(status.success());
    let o = child.wait_with_output()?;
    assert!(o.status.success(), "{o:?}");
    let report = read_json(&interrupted.join("report.json"))?;
    assert_eq!(report["interrupted"], true);
    let predicted = report["predicted"].as_u64().ok_or("predicted")?;
    assert!((3..20).contains(&predicted), "{predicted}");
    assert_eq!(
        std::fs::read_to_string(interrupted.join("predictions.jsonl"))?
            .lines()
            .count() as u64,
        predicted
    );

    // A kill (SIGKILL) mid-drive: every complete line parses, the checkpoint loads.
    let killed = root.join("killed");
    let mut child = spawn_slow_follow(&run, &drive, &config, &killed)?;
    let predictions = killed.join("predictions.jsonl");
    if let Err(e) = wait_for_lines(&predictions, 3) {
        let _ = child.kill();
        return Err(e);
    }
    child.kill()?;
    child.wait()?;
    let text = std::fs::read_to_string(&predictions)?;
    let complete: Vec<&str> = text.lines().filter(|l| l.ends_with('}')).collect();
    assert!(
        complete.len() >= 3 && complete.len() < 20,
        "{}",
        complete.len()
    );
    for line in complete {
        serde_json::from_str::<serde_json::Value>(line)?;
    }
    ok(&[
        "eval",
        "--checkpoint",
        s(&killed.join("checkpoint")),
        "--data",
        s(&data),
    ])?;
    Ok(())
}

#[test]
fn follow_imports_a_bag_then_follows_it() -> R {
    let tmp = tempfile::tempdir()?;
    let root = tmp.path();
    let (_, run, _) = fixture(root)?;
    let bag = root.join("drive.mcap");
    ok(&[
        "synth",
        "--sequence",
        "--domain",
        "late-brown-corn",
        "--seconds",
        "1",
        "--fps",
        "8",
        "--seed",
        "6",
        "--bag",
        s(&bag),
        "--out",
        s(&root.join("bagdrive")),
    ])?;
    let rig = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/rigs/default.json");
    let out = root.join("f");
    // A bag without its topics is refused in one line.
    let line = fails_cleanly(&[
        "follow",
        "--checkpoint",
        s(&run),
        "--source",
        s(&bag),
        "--out",
        s(&out),
    ])?;
    assert!(line.contains("--left, --right and --rig-parts"), "{line}");
    ok(&[
        "follow",
        "--checkpoint",
        s(&run),
        "--source",
        s(&bag),
        "--left",
        "/stereo/left/image_raw",
        "--right",
        "/stereo/right/image_raw",
        "--imu",
        "/imu/data",
        "--rig-parts",
        s(&rig),
        "--no-adapt",
        "--out",
        s(&out),
    ])?;
    let report = read_json(&out.join("report.json"))?;
    assert_eq!(report["frames"], 8);
    assert_eq!(report["predicted"], 8);
    assert!(out.join("drive").join("dataset.json").is_file());
    Ok(())
}

#[test]
fn follow_refuses_bad_input_in_one_line() -> R {
    let tmp = tempfile::tempdir()?;
    let root = tmp.path();
    let missing = root.join("nope");
    let line = fails_cleanly(&[
        "follow",
        "--checkpoint",
        s(&missing),
        "--source",
        s(&missing),
        "--out",
        s(&root.join("o")),
    ])?;
    assert!(
        line.contains("--source") && line.contains("neither a dataset folder nor a bag"),
        "{line}"
    );
    let config = root.join("bad.json");
    std::fs::write(&config, r#"{"buffer": {"pairs": 1}}"#)?;
    std::fs::create_dir_all(&missing)?;
    let line = fails_cleanly(&[
        "follow",
        "--checkpoint",
        s(&missing),
        "--source",
        s(&missing),
        "--config",
        s(&config),
        "--out",
        s(&root.join("o")),
    ])?;
    assert!(line.contains("buffer.pairs"), "{line}");
    // --deterministic replays as fast as it predicts: with --realtime it is a usage error.
    let usage = fails(&[
        "follow",
        "--checkpoint",
        s(&missing),
        "--source",
        s(&missing),
        "--deterministic",
        "--realtime",
        "--out",
        s(&root.join("o")),
    ])?;
    assert!(usage.contains("cannot be used with"), "{usage}");
    Ok(())
}
