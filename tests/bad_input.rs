//! Bad input through the real `adacrop` binary: a corrupt PNG, a missing right image,
//! malformed JSON, a NaN in the rig, a checkpoint from another encoder, an unwritable output
//! folder. Each must exit with status 1 and one `error:` line naming the problem (no panic, no
//! backtrace), and leave earlier outputs (the trained run, earlier overlays) byte-identical.
//!
//! One test per behaviour, each in a folder of its own holding a copy of the shared fixture (a
//! tiny dataset and a run trained on it, built once while tests run): the commands write the
//! feature cache into the dataset folder, so tests running in parallel must not share one.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError, Weak};

use common::*;

/// A tiny labelled dataset and a one-epoch run trained on it, which tests copy and never change.
struct Shared {
    _tmp: tempfile::TempDir,
    data: PathBuf,
    run: PathBuf,
}

/// The shared fixture, built by the first test that asks and kept while any test holds it.
fn shared() -> Res<Arc<Shared>> {
    static SHARED: Mutex<Weak<Shared>> = Mutex::new(Weak::new());
    let mut slot = SHARED.lock().unwrap_or_else(PoisonError::into_inner);
    if let Some(shared) = slot.upgrade() {
        return Ok(shared);
    }
    let tmp = tempfile::tempdir()?;
    let data = tmp.path().join("data");
    synth("early-corn", 4, "val=2", 21, &data)?;
    let config = tmp.path().join("train.json");
    tiny_train_config(&config, 1)?;
    let run = tmp.path().join("run");
    ok(&[
        "train-source",
        "--data",
        s(&data),
        "--config",
        s(&config),
        "--out",
        s(&run),
    ])?;
    let shared = Arc::new(Shared {
        _tmp: tmp,
        data,
        run,
    });
    *slot = Arc::downgrade(&shared);
    Ok(shared)
}

/// One test's folder: copies of the shared dataset and run, and the training config.
struct Fixture {
    _shared: Arc<Shared>,
    _tmp: tempfile::TempDir,
    root: PathBuf,
    data: PathBuf,
    run: PathBuf,
    config: PathBuf,
    /// The run's files as copied.
    run_before: BTreeMap<PathBuf, Vec<u8>>,
}

impl Fixture {
    /// The trained run is byte-identical to the copy the test started with.
    fn run_is_intact(&self) -> R {
        assert!(
            snapshot(&self.run)? == self.run_before,
            "the trained run changed"
        );
        Ok(())
    }
}

/// A fresh folder holding copies of the shared dataset (`data/`) and run (`run/`), and the
/// training config the run was trained with (`train.json`).
fn fixture() -> Res<Fixture> {
    let shared = shared()?;
    let tmp = tempfile::tempdir()?;
    let root = tmp.path().to_path_buf();
    let data = copy_tree(&shared.data, &root.join("data"))?;
    let run = copy_tree(&shared.run, &root.join("run"))?;
    let config = root.join("train.json");
    tiny_train_config(&config, 1)?;
    let run_before = snapshot(&run)?;
    Ok(Fixture {
        _shared: shared,
        _tmp: tmp,
        root,
        data,
        run,
        config,
        run_before,
    })
}

/// Copy every file under `src` to `dst` (created); returns `dst`.
fn copy_tree(src: &Path, dst: &Path) -> Res<PathBuf> {
    for (rel, bytes) in snapshot(src)? {
        let p = dst.join(rel);
        if let Some(parent) = p.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(p, bytes)?;
    }
    Ok(dst.to_path_buf())
}

/// A copy of the fixture's dataset at `root/name`.
fn copy_data(f: &Fixture, name: &str) -> Res<PathBuf> {
    copy_tree(&f.data, &f.root.join(name))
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

/// A corrupt PNG in the dataset.
fn corrupt_data(f: &Fixture) -> Res<PathBuf> {
    let corrupt = copy_data(f, "corrupt")?;
    std::fs::write(
        corrupt.join("left").join("000001.png"),
        b"\x89PNG\r\n\x1a\nnot really",
    )?;
    Ok(corrupt)
}

/// The dataset without the right image of frame 000002.
fn missing_right_data(f: &Fixture) -> Res<PathBuf> {
    let missing = copy_data(f, "missing")?;
    std::fs::remove_file(missing.join("right").join("000002.png"))?;
    Ok(missing)
}

/// A rig file with `"fy": NaN`.
fn nan_rig(f: &Fixture) -> Res<PathBuf> {
    let rig = f.root.join("nan-rig.json");
    let default_rig = r#"{"camera": {"width": 320, "height": 224, "fx": 177.0, "fy": 177.0, "cx": 160.0, "cy": 112.0, "baseline_m": 0.12},
 "mount": {"height_m": 0.35, "tilt_down_deg": 5.0}, "field": {"row_spacing_m": 0.76, "robot_width_m": 0.32}}"#;
    std::fs::write(&rig, default_rig.replace("\"fy\": 177.0", "\"fy\": NaN"))?;
    Ok(rig)
}

/// A path below a regular file `a-file`: no folder can be created there (root ignores
/// permissions, so an unwritable folder is made this way).
fn below_a_file(f: &Fixture) -> Res<PathBuf> {
    let file = f.root.join("a-file");
    std::fs::write(&file, "x")?;
    Ok(file.join("out"))
}

/// A target dataset for `adapt`.
fn adapt_target(f: &Fixture) -> Res<PathBuf> {
    let target = f.root.join("target");
    synth("late-brown-corn", 4, "adapt=2,val=2", 22, &target)?;
    Ok(target)
}

#[test]
fn eval_names_a_corrupt_png_and_leaves_earlier_overlays() -> R {
    let f = fixture()?;
    // An earlier overlay in the overlay folder that the failing command must not touch.
    let overlays = f.root.join("overlays");
    std::fs::create_dir_all(&overlays)?;
    std::fs::write(overlays.join("earlier.png"), b"earlier output")?;
    let corrupt = corrupt_data(&f)?;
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
    assert_eq!(
        std::fs::read(overlays.join("earlier.png"))?,
        b"earlier output"
    );
    assert_eq!(
        std::fs::read_dir(&overlays)?.count(),
        1,
        "no partial overlays"
    );
    f.run_is_intact()
}

#[test]
fn train_source_names_a_corrupt_png_and_writes_no_checkpoint() -> R {
    let f = fixture()?;
    let corrupt = corrupt_data(&f)?;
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
    f.run_is_intact()
}

#[test]
fn train_source_names_the_frame_and_side_of_a_missing_right_image() -> R {
    let f = fixture()?;
    let missing = missing_right_data(&f)?;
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
    f.run_is_intact()
}

#[test]
fn show_names_the_frame_of_a_missing_right_image() -> R {
    let f = fixture()?;
    let missing = missing_right_data(&f)?;
    let err = fails_cleanly(&[
        "show",
        "--data",
        s(&missing),
        "--out",
        s(&f.root.join("show")),
    ])?;
    assert!(err.contains("000002"), "{err}");
    Ok(())
}

#[test]
fn eval_names_a_malformed_dataset_json() -> R {
    let f = fixture()?;
    let malformed = copy_data(&f, "malformed")?;
    edit_json(&malformed.join("dataset.json"), |t| {
        t[..t.len() / 2].to_string()
    })?;
    let err = fails_cleanly(&["eval", "--checkpoint", s(&f.run), "--data", s(&malformed)])?;
    assert!(err.contains("dataset.json"), "names the file: {err}");
    f.run_is_intact()
}

#[test]
fn train_source_names_a_malformed_config() -> R {
    let f = fixture()?;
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
    Ok(())
}

#[test]
fn train_source_names_an_unknown_config_field() -> R {
    let f = fixture()?;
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
    Ok(())
}

#[test]
fn prior_names_a_rig_file_with_a_nan() -> R {
    let f = fixture()?;
    let rig = nan_rig(&f)?;
    let err = fails_cleanly(&["prior", "--rig", s(&rig)])?;
    assert!(err.contains("nan-rig.json"), "names the rig file: {err}");
    Ok(())
}

#[test]
fn synth_names_a_rig_file_with_a_nan() -> R {
    let f = fixture()?;
    let rig = nan_rig(&f)?;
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
    Ok(())
}

#[test]
fn eval_names_a_dataset_whose_rig_holds_a_nan() -> R {
    let f = fixture()?;
    let nan_data = copy_data(&f, "nan-data")?;
    edit_json(&nan_data.join("dataset.json"), |t| {
        t.replacen("\"fy\": 177.0", "\"fy\": NaN", 1)
    })?;
    let err = fails_cleanly(&["eval", "--checkpoint", s(&f.run), "--data", s(&nan_data)])?;
    assert!(
        err.contains("dataset.json"),
        "names the dataset file: {err}"
    );
    f.run_is_intact()
}

#[test]
fn eval_refuses_an_encoder_other_than_the_checkpoints() -> R {
    let f = fixture()?;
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
    f.run_is_intact()
}

#[test]
fn eval_refuses_a_run_folder_without_a_checkpoint() -> R {
    let f = fixture()?;
    let other = f.root.join("other-run");
    std::fs::create_dir_all(other.join("checkpoint"))?;
    std::fs::write(other.join("checkpoint").join("checkpoint.json"), "{}")?;
    let err = fails_cleanly(&["eval", "--checkpoint", s(&other), "--data", s(&f.data)])?;
    assert!(err.contains("checkpoint"), "{err}");
    Ok(())
}

#[test]
fn synth_names_an_unwritable_output_folder() -> R {
    let f = fixture()?;
    let below = below_a_file(&f)?;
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
    Ok(())
}

#[test]
fn train_source_names_an_unwritable_output_folder() -> R {
    let f = fixture()?;
    let below = below_a_file(&f)?;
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
    Ok(())
}

#[test]
fn eval_names_an_unwritable_overlay_folder() -> R {
    let f = fixture()?;
    let below = below_a_file(&f)?;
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
    f.run_is_intact()
}

#[test]
fn train_source_refuses_a_folder_that_already_holds_a_run() -> R {
    let f = fixture()?;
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
    f.run_is_intact()
}

#[test]
fn adapt_names_an_unknown_config_field() -> R {
    let f = fixture()?;
    let target = adapt_target(&f)?;
    let out = f.root.join("adapted");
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
    f.run_is_intact()
}

#[test]
fn adapt_names_a_missing_right_image_and_writes_no_checkpoint() -> R {
    let f = fixture()?;
    let target = adapt_target(&f)?;
    let out = f.root.join("adapted");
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
    f.run_is_intact()
}
