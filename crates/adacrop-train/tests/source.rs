//! End-to-end tests of source training on a tiny synthetic early-corn set: determinism,
//! resume, the run folder, checkpoint checks, and evaluation.

use std::path::{Path, PathBuf};

use adacrop_data::{NoProgress, Split};
use adacrop_geometry::Rig;
use adacrop_model::backend::default_device;
use adacrop_synth::{
    Domain, GenerateSpec, PoseRanges, RenderOptions, SplitPlan, Synthesizer, generate,
};
use adacrop_train::TrainError;
use adacrop_train::config::{EncoderSection, ImageSelection, SourceTrainConfig};
use adacrop_train::evaluate::evaluate_split;
use adacrop_train::model::TrainedModel;
use adacrop_train::runlog::{RunFolder, TrainLog, read_json};
use adacrop_train::source::{SourceOptions, train_source};

type R = Result<(), Box<dyn std::error::Error>>;

fn tiny_dataset(dir: &Path, frames: usize, seed: u64) -> Result<(), Box<dyn std::error::Error>> {
    let synth = Synthesizer::new(
        Domain::resolve("early-corn")?,
        &Rig::default_rig(),
        RenderOptions { supersample: 1 },
    )?;
    let spec = GenerateSpec {
        frames,
        seed,
        splits: SplitPlan::parse("val=2")?,
        poses: PoseRanges::default(),
    };
    generate(&synth, &spec, dir, &NoProgress)?;
    Ok(())
}

fn tiny_config(epochs: usize) -> SourceTrainConfig {
    SourceTrainConfig {
        encoder: EncoderSection {
            name: "builtin".into(),
            weights: None,
            input_size: Some([56, 84]),
        },
        epochs,
        batch_size: 4,
        images: ImageSelection::LeftAndRight,
        ..SourceTrainConfig::default()
    }
}

fn train(
    config: &SourceTrainConfig,
    data: &Path,
    out: &Path,
    resume: bool,
    stop: Option<usize>,
) -> Result<TrainLog, TrainError> {
    let options = SourceOptions {
        data_dir: data,
        out,
        resume,
        progress: &NoProgress,
        stop_after_epochs: stop,
    };
    train_source(config, &options, &mut |_, _| {})
}

fn weights(run: &Path) -> Result<Vec<u8>, std::io::Error> {
    std::fs::read(run.join("checkpoint").join("decoder.safetensors"))
}

struct Fixture {
    _tmp: tempfile::TempDir,
    data: PathBuf,
    root: PathBuf,
}

fn fixture() -> Result<Fixture, Box<dyn std::error::Error>> {
    let tmp = tempfile::tempdir()?;
    let data = tmp.path().join("data");
    tiny_dataset(&data, 6, 11)?;
    let root = tmp.path().to_path_buf();
    Ok(Fixture {
        _tmp: tmp,
        data,
        root,
    })
}

#[test]
fn same_seed_gives_bit_identical_checkpoints_and_resume_matches() -> R {
    let f = fixture()?;
    let config = tiny_config(2);
    let a = f.root.join("a");
    let log = train(&config, &f.data, &a, false, None)?;
    // Run folder contents and sane log values.
    let run = RunFolder::new(&a);
    for p in [
        run.config(),
        run.encoder(),
        run.log(),
        run.state_json(),
        run.checkpoint().join("checkpoint.json"),
    ] {
        assert!(p.is_file(), "{} missing", p.display());
    }
    assert_eq!(log.epochs.len(), 2);
    assert_eq!(log.train_samples, 8, "4 train frames x (left + right)");
    assert_eq!(log.val_images, 2);
    for e in &log.epochs {
        assert!(e.train_loss.is_finite() && e.train_loss > 0.0);
        let l1 = e.val_l1_px.ok_or("validated every epoch")?;
        assert!(l1.iter().all(|v| v.is_finite() && *v >= 0.0));
    }
    let best = log.best_epoch.ok_or("a best epoch")?;
    let best_val = log.epochs[best - 1].val_mean_l1_px.ok_or("val")?;
    assert!(
        log.epochs
            .iter()
            .all(|e| e.val_mean_l1_px.unwrap_or(f64::INFINITY) >= best_val)
    );
    let disk: TrainLog = read_json(&run.log())?;
    assert_eq!(disk.epochs.len(), log.epochs.len());
    assert_eq!(disk.best_epoch, log.best_epoch);
    for (a, b) in disk.epochs.iter().zip(&log.epochs) {
        assert!((a.train_loss - b.train_loss).abs() <= 1e-12 * b.train_loss.abs());
    }

    // Same seed: bit-identical checkpoint weights.
    let b = f.root.join("b");
    train(&config, &f.data, &b, false, None)?;
    assert_eq!(weights(&a)?, weights(&b)?);

    // Another seed: different weights.
    let c = f.root.join("c");
    let mut other = config.clone();
    other.seed = 2;
    train(&other, &f.data, &c, false, None)?;
    assert_ne!(weights(&a)?, weights(&c)?);

    // Interrupted after epoch 1, then resumed: the same epochs, the same final state.
    let d = f.root.join("d");
    let first = train(&config, &f.data, &d, false, Some(1))?;
    assert_eq!(first.epochs.len(), 1);
    let resumed = train(&config, &f.data, &d, true, None)?;
    assert_eq!(resumed.epochs.len(), 2);
    assert_eq!(resumed.epochs[1].train_loss, log.epochs[1].train_loss);
    let state: adacrop_train::runlog::ResumeState = read_json(&RunFolder::new(&d).state_json())?;
    assert_eq!(state.epochs_done, 2);
    assert_eq!(weights(&a)?, weights(&d)?);
    Ok(())
}

#[test]
fn run_folder_misuse_is_refused() -> R {
    let f = fixture()?;
    let config = tiny_config(1);
    let out = f.root.join("r");
    // Resume of nothing.
    let err = train(&config, &f.data, &out, true, None)
        .err()
        .ok_or("expected an error")?;
    assert!(err.to_string().contains("nothing to resume"), "{err}");
    train(&config, &f.data, &out, false, None)?;
    // A second fresh run into the same folder.
    let err = train(&config, &f.data, &out, false, None)
        .err()
        .ok_or("expected an error")?;
    assert!(err.to_string().contains("already holds a run"), "{err}");
    // Resume with another config.
    let mut other = config.clone();
    other.epochs = 3;
    let err = train(&other, &f.data, &out, true, None)
        .err()
        .ok_or("expected an error")?;
    assert!(err.to_string().contains("differs"), "{err}");
    // Resume on another dataset.
    let other_data = f.root.join("other-data");
    tiny_dataset(&other_data, 6, 99)?;
    let err = train(&config, &other_data, &out, true, None)
        .err()
        .ok_or("expected an error")?;
    assert!(err.to_string().contains("another dataset"), "{err}");
    Ok(())
}

/// A label the validator accepts but the codec cannot encode (a row line that never crosses
/// the image above the bottom row) is reported with its frame before training starts.
#[test]
fn an_unencodable_label_names_its_frame() -> R {
    let f = fixture()?;
    let data = f.root.join("bad-label");
    copy_dir(&f.data, &data)?;
    let manifest = data.join("dataset.json");
    let mut dataset: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&manifest)?)?;
    let frame = dataset["frames"]
        .as_array_mut()
        .and_then(|frames| frames.iter_mut().find(|fr| fr["split"] == "train"))
        .ok_or("no train frame")?;
    let id = frame["id"].as_str().ok_or("frame id")?.to_string();
    frame["keypoints"]["left"]["vanishing_point"] = serde_json::json!([160.0, -50.0]);
    frame["keypoints"]["left"]["left_intercept"] = serde_json::json!([-1.0e6, 223.0]);
    std::fs::write(&manifest, serde_json::to_string(&dataset)?)?;
    let err = train(&tiny_config(1), &data, &f.root.join("r-bad"), false, None)
        .err()
        .ok_or("expected an error")?;
    let text = err.to_string();
    assert!(
        text.contains(&format!("frame `{id}`")) && text.contains("left image"),
        "{text}"
    );
    Ok(())
}

#[test]
fn evaluation_matches_training_validation_and_checks_camera_and_encoder() -> R {
    let f = fixture()?;
    let config = tiny_config(1);
    let out = f.root.join("e");
    let log = train(&config, &f.data, &out, false, None)?;
    let model = TrainedModel::load(&out, &default_device())?;
    let eval = evaluate_split(&model, &f.data, Split::Val, None, &NoProgress)?;
    assert_eq!(eval.metrics.images, 2);
    let logged = log.epochs[0].val_l1_px.ok_or("val")?;
    for (k, m) in eval.metrics.keypoints.iter().enumerate() {
        assert!(
            (m.mean_l1_px - logged[k]).abs() < 1e-3,
            "{} vs {}",
            m.mean_l1_px,
            logged[k]
        );
    }

    // Another encoder input size: refused.
    let spec = adacrop_model::encoder::EncoderSpec {
        name: "builtin".into(),
        weights: None,
        input_size: Some((70, 98)),
    };
    let err = evaluate_split(&model, &f.data, Split::Val, Some(&spec), &NoProgress)
        .err()
        .ok_or("expected an encoder mismatch")?;
    assert!(matches!(err, TrainError::EncoderMismatch(_)), "{err}");

    // A dataset with other intrinsics: refused.
    let moved = f.root.join("other-camera");
    copy_dir(&f.data, &moved)?;
    let path = moved.join("dataset.json");
    let mut json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path)?)?;
    json["rig"]["camera"]["fx"] = serde_json::json!(150.0);
    std::fs::write(&path, serde_json::to_string(&json)?)?;
    let err = evaluate_split(&model, &moved, Split::Val, None, &NoProgress)
        .err()
        .ok_or("expected a camera mismatch")?;
    assert!(err.to_string().contains("fx"), "{err}");
    Ok(())
}

fn copy_dir(from: &Path, to: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let entry = entry?;
        let target = to.join(entry.file_name());
        if entry.file_type()?.is_dir() {
            copy_dir(&entry.path(), &target)?;
        } else {
            std::fs::copy(entry.path(), target)?;
        }
    }
    Ok(())
}
