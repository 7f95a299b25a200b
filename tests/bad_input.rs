//! Bad input through the real `adacrop` binary: a corrupt PNG, a missing right image,
//! malformed JSON, a NaN in the rig, a checkpoint from another encoder, an unwritable output
//! folder. Each must exit with status 1 and one `error:` line naming the problem (no panic, no
//! backtrace), and leave earlier outputs (the trained run, earlier overlays) byte-identical.

mod common;

use std::path::{Path, PathBuf};

use common::*;

struct Fixture {
    _tmp: tempfile::TempDir,
    root: PathBuf,
    data: PathBuf,
    run: PathBuf,
    config: PathBuf,
}

/// A tiny labelled dataset and a one-epoch run trained on it.
fn fixture() -> Res<Fixture> {
    let tmp = tempfile::tempdir()?;
    let root = tmp.path().to_path_buf();
    let data = root.join("data");
    synth("early-corn", 4, "val=2", 21, &data)?;
    let config = root.join("train.json");
    tiny_train_config(&config, 1)?;
    let run = root.join("run");
    ok(&[
        "train-source",
        "--data",
        s(&data),
        "--config",
        s(&config),
        "--out",
        s(&run),
    ])?;
    Ok(Fixture {
        _tmp: tmp,
        root,
        data,
        run,
        config,
    })
}

/// A copy of the fixture's dataset at `root/name`.
fn copy_data(f: &Fixture, name: &str) -> Res<PathBuf> {
    let dst = f.root.join(name);
    for (rel, bytes) in snapshot(&f.data)? {
        let p = dst.join(rel);
        if let Some(parent) = p.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(p, bytes)?;
    }
    Ok(dst)
}

fn edit_json(path: &Path, edit: impl FnOnce(&str) -> String) -> R {
    let text = std::fs::read_to_string(path)?;
    let edited = edit(&text);
    assert_ne!(
        edited,
        text,
        "the edit changed nothing in {}",
        path.display()
    );
    std::fs::write(path, edited)?;
    Ok(())
}

#[test]
fn every_bad_input_is_one_clear_line_and_keeps_earlier_outputs() -> R {
    let f = fixture()?;
    let run_before = snapshot(&f.run)?;
    // An earlier overlay in the overlay folder that failing commands must not touch.
    let overlays = f.root.join("overlays");
    std::fs::create_dir_all(&overlays)?;
    std::fs::write(overlays.join("earlier.png"), b"earlier output")?;

    // 1. A corrupt PNG.
    let corrupt = copy_data(&f, "corrupt")?;
    std::fs::write(
        corrupt.join("left").join("000001.png"),
        b"\x89PNG\r\n\x1a\nnot really",
    )?;
    let err = fails_cleanly(&[
        "eval",
        "--checkpoint",
        s(&f.run),
        "--data",
        s(&corrupt),
        "--split",
        "val",
        "--overlays",
        s(&overlays),
    ])?;
    assert!(err.contains("000001"), "names the image: {err}");
    let err = fails_cleanly(&[
        "train-source",
        "--data",
        s(&corrupt),
        "--config",
        s(&f.config),
        "--out",
        s(&f.root.join("run-corrupt")),
    ])?;
    assert!(err.contains("000001"), "names the image: {err}");
    assert!(
        !f.root.join("run-corrupt").join("checkpoint").exists(),
        "no checkpoint from a failed run"
    );

    // 2. A missing right image.
    let missing = copy_data(&f, "missing")?;
    std::fs::remove_file(missing.join("right").join("000002.png"))?;
    let err = fails_cleanly(&[
        "train-source",
        "--data",
        s(&missing),
        "--config",
        s(&f.config),
        "--out",
        s(&f.root.join("run-missing")),
    ])?;
    assert!(
        err.contains("000002") && err.contains("right"),
        "names the frame and side: {err}"
    );
    let err = fails_cleanly(&[
        "show",
        "--data",
        s(&missing),
        "--out",
        s(&f.root.join("show")),
    ])?;
    assert!(err.contains("000002"), "{err}");

    // 3. Malformed JSON: the dataset, a training config, an adaptation config.
    let malformed = copy_data(&f, "malformed")?;
    edit_json(&malformed.join("dataset.json"), |t| {
        t[..t.len() / 2].to_string()
    })?;
    let err = fails_cleanly(&["eval", "--checkpoint", s(&f.run), "--data", s(&malformed)])?;
    assert!(err.contains("dataset.json"), "names the file: {err}");
    let bad_config = f.root.join("bad-config.json");
    std::fs::write(&bad_config, r#"{"epochs": 2, "batch_size": }"#)?;
    let err = fails_cleanly(&[
        "train-source",
        "--data",
        s(&f.data),
        "--config",
        s(&bad_config),
        "--out",
        s(&f.root.join("run-bad-config")),
    ])?;
    assert!(err.contains("bad-config.json"), "names the file: {err}");
    let typo = f.root.join("typo.json");
    std::fs::write(&typo, r#"{"epochs": 2, "bach_size": 4}"#)?;
    let err = fails_cleanly(&[
        "train-source",
        "--data",
        s(&f.data),
        "--config",
        s(&typo),
        "--out",
        s(&f.root.join("run-typo")),
    ])?;
    assert!(
        err.contains("bach_size"),
        "an unknown field is named: {err}"
    );

    // 4. A NaN in the rig: in a rig file and in a dataset's rig.
    let rig = f.root.join("nan-rig.json");
    let default_rig = r#"{"camera": {"width": 320, "height": 224, "fx": 177.0, "fy": 177.0, "cx": 160.0, "cy": 112.0, "baseline_m": 0.12},
 "mount": {"height_m": 0.35, "tilt_down_deg": 5.0}, "field": {"row_spacing_m": 0.76, "robot_width_m": 0.32}}"#;
    std::fs::write(&rig, default_rig.replace("\"fy\": 177.0", "\"fy\": NaN"))?;
    let err = fails_cleanly(&["prior", "--rig", s(&rig)])?;
    assert!(err.contains("nan-rig.json"), "names the rig file: {err}");
    let err = fails_cleanly(&[
        "synth",
        "--domain",
        "early-corn",
        "--frames",
        "2",
        "--rig",
        s(&rig),
        "--out",
        s(&f.root.join("nan-synth")),
    ])?;
    assert!(err.contains("nan-rig.json"), "names the rig file: {err}");
    let nan_data = copy_data(&f, "nan-data")?;
    edit_json(&nan_data.join("dataset.json"), |t| {
        t.replacen("\"fy\": 177.0", "\"fy\": NaN", 1)
    })?;
    let err = fails_cleanly(&["eval", "--checkpoint", s(&f.run), "--data", s(&nan_data)])?;
    assert!(
        err.contains("dataset.json"),
        "names the dataset file: {err}"
    );

    // 5. A checkpoint from another encoder (input size), and a run folder without a checkpoint.
    let err = fails_cleanly(&[
        "eval",
        "--checkpoint",
        s(&f.run),
        "--data",
        s(&f.data),
        "--encoder",
        "builtin",
        "--input-size",
        "70x98",
    ])?;
    assert!(err.contains("encoder"), "{err}");
    let other = f.root.join("other-run");
    std::fs::create_dir_all(other.join("checkpoint"))?;
    std::fs::write(other.join("checkpoint").join("checkpoint.json"), "{}")?;
    let err = fails_cleanly(&["eval", "--checkpoint", s(&other), "--data", s(&f.data)])?;
    assert!(err.contains("checkpoint"), "{err}");

    // 6. An unwritable output folder (a path below a regular file; root ignores permissions).
    let file = f.root.join("a-file");
    std::fs::write(&file, "x")?;
    let below = file.join("out");
    let err = fails_cleanly(&[
        "synth",
        "--domain",
        "early-corn",
        "--frames",
        "2",
        "--out",
        s(&below),
    ])?;
    assert!(err.contains("a-file"), "names the folder: {err}");
    let err = fails_cleanly(&[
        "train-source",
        "--data",
        s(&f.data),
        "--config",
        s(&f.config),
        "--out",
        s(&below),
    ])?;
    assert!(err.contains("a-file"), "names the folder: {err}");
    let err = fails_cleanly(&[
        "eval",
        "--checkpoint",
        s(&f.run),
        "--data",
        s(&f.data),
        "--overlays",
        s(&below),
    ])?;
    assert!(err.contains("a-file"), "names the folder: {err}");
    // A run folder that already holds a run is refused rather than overwritten.
    let err = fails_cleanly(&[
        "train-source",
        "--data",
        s(&f.data),
        "--config",
        s(&f.config),
        "--out",
        s(&f.run),
    ])?;
    assert!(err.contains("already holds a run"), "{err}");

    // Earlier outputs are intact.
    assert_eq!(snapshot(&f.run)?, run_before, "the trained run changed");
    assert_eq!(
        std::fs::read(overlays.join("earlier.png"))?,
        b"earlier output"
    );
    assert_eq!(
        std::fs::read_dir(&overlays)?.count(),
        1,
        "no partial overlays"
    );
    Ok(())
}

#[test]
fn adapt_rejects_bad_input_cleanly() -> R {
    let f = fixture()?;
    let run_before = snapshot(&f.run)?;
    let target = f.root.join("target");
    synth("late-brown-corn", 4, "adapt=2,val=2", 22, &target)?;
    let out = f.root.join("adapted");
    // Malformed adaptation config.
    let bad = f.root.join("bad-adapt.json");
    std::fs::write(
        &bad,
        r#"{"stage2": {"iterations": 2, "epochs_per_iteraton": 1}}"#,
    )?;
    let err = fails_cleanly(&[
        "adapt",
        "--checkpoint",
        s(&f.run),
        "--target",
        s(&target),
        "--config",
        s(&bad),
        "--out",
        s(&out),
    ])?;
    assert!(
        err.contains("epochs_per_iteraton"),
        "the unknown field is named: {err}"
    );
    // A missing right image in the target.
    std::fs::remove_file(target.join("right").join("000001.png"))?;
    let good = f.root.join("adapt.json");
    tiny_adapt_config(&good)?;
    let err = fails_cleanly(&[
        "adapt",
        "--checkpoint",
        s(&f.run),
        "--target",
        s(&target),
        "--config",
        s(&good),
        "--out",
        s(&out),
    ])?;
    assert!(err.contains("000001"), "names the frame: {err}");
    assert!(
        !out.join("checkpoint").exists(),
        "no adapted checkpoint from a failed run"
    );
    assert_eq!(snapshot(&f.run)?, run_before, "the source run changed");
    Ok(())
}
