//! DINOv2 parity with the reference implementation (HF transformers, fixtures made by
//! `tests/fixtures/dinov2/make_fixtures.py`) and strict-loading error cases; no Python needed.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use adacrop_model::backend::default_device;
use adacrop_model::encoder::dinov2::{
    Dinov2Encoder, Dinov2Engine, Dinov2Error, KeyFormat, MlpKind,
};
use adacrop_model::encoder::{Encoder, EncoderError, EncoderSpec, build_encoder};
use burn::tensor::{Tensor, TensorData};
use safetensors::SafeTensors;
use safetensors::tensor::TensorView;

type TestResult = Result<(), Box<dyn std::error::Error>>;

const TOLERANCE: f32 = 1e-4;

/// The plain HF-named fixture (width 32, 2 heads from its config).
const PLAIN: &str = "dinov2_tiny_d32_l2_h2.safetensors";

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/dinov2")
}

/// Shape and f32 data of each tensor, by name.
type Tensors = HashMap<String, (Vec<usize>, Vec<f32>)>;

/// `(name, shape, f32 data)` of a safetensors file's f32 tensors.
fn read_f32(path: &Path) -> Result<Tensors, Box<dyn std::error::Error>> {
    let bytes = std::fs::read(path)?;
    let st = SafeTensors::deserialize(&bytes)?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        let data = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        out.insert(name, (view.shape().to_vec(), data));
    }
    Ok(out)
}

/// Load a fixture checkpoint with the config found beside it.
fn load_fixture(weights: &str, size: Option<(usize, usize)>) -> Result<Dinov2Encoder, Dinov2Error> {
    let weights = fixtures().join(weights);
    let config = adacrop_model::encoder::dinov2::config_path_for(&weights);
    Dinov2Encoder::load_any(&weights, config.as_deref(), size, &default_device())
}

/// Run `weights` on the `io` fixture's input and return (max |diff|, our output shape).
fn max_diff(
    weights: &str,
    io: &str,
) -> Result<(f32, Vec<usize>, Dinov2Encoder), Box<dyn std::error::Error>> {
    let config = adacrop_model::encoder::dinov2::config_path_for(&fixtures().join(weights));
    max_diff_with_config(weights, io, config.as_deref())
}

/// [`max_diff`] with an explicit config file (or none).
fn max_diff_with_config(
    weights: &str,
    io: &str,
    config: Option<&Path>,
) -> Result<(f32, Vec<usize>, Dinov2Encoder), Box<dyn std::error::Error>> {
    let dir = fixtures();
    let tensors = read_f32(&dir.join(io))?;
    let (in_shape, pixels) = tensors
        .get("pixel_values")
        .ok_or("no pixel_values")?
        .clone();
    let (ref_shape, expected) = tensors
        .get("patch_tokens")
        .ok_or("no patch_tokens")?
        .clone();
    let device = default_device();
    let size = (in_shape[2], in_shape[3]);
    // Both engines against the reference; the default one (the CPU kernels on flex) is
    // returned.
    let mut worst = 0f32;
    let mut shape = Vec::new();
    for engine in [Dinov2Engine::Burn, Dinov2Engine::Cpu] {
        let encoder =
            Dinov2Encoder::load_any_with(&dir.join(weights), config, Some(size), &device, engine)?;
        assert_eq!(encoder.engine(), engine);
        let images =
            Tensor::<4>::from_data(TensorData::new(pixels.clone(), in_shape.clone()), &device);
        let out = encoder.try_encode(images)?;
        shape = out.dims().to_vec();
        assert_eq!(shape, ref_shape, "output shape");
        let ours = out.into_data().try_to_vec::<f32>()?;
        assert_eq!(ours.len(), expected.len());
        let diff = ours
            .iter()
            .zip(&expected)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(!diff.is_nan(), "{engine:?}: NaN in the output");
        eprintln!("{engine:?}: max |diff| = {diff:e}");
        worst = worst.max(diff);
    }
    let diff = worst;
    // The reference is not trivially small: a diff bound means something.
    let scale = expected.iter().map(|v| v.abs()).fold(0f32, f32::max);
    assert!(scale > 0.5, "reference output suspiciously small ({scale})");
    let encoder = Dinov2Encoder::load_any(&dir.join(weights), config, Some(size), &device)?;
    assert_eq!(
        encoder.engine(),
        Dinov2Engine::Cpu,
        "flex runs the CPU kernels"
    );
    Ok((diff, shape, encoder))
}

#[test]
fn plain_non_square_interpolated_matches_reference() -> TestResult {
    // Trained grid 4x4, input 42x70 -> 3x5 tokens (rows shrink, columns grow), batch 2.
    let (diff, shape, enc) = max_diff(
        "dinov2_tiny_d32_l2_h2.safetensors",
        "dinov2_tiny_d32_l2_h2_in42x70.io.safetensors",
    )?;
    assert_eq!(shape, vec![2, 32, 3, 5]);
    assert_eq!(enc.key_format(), KeyFormat::HuggingFace);
    assert!(!enc.arch().interpolation.antialias);
    eprintln!("max |diff| = {diff:e}");
    assert!(diff <= TOLERANCE, "max |diff| = {diff}");
    Ok(())
}

#[test]
fn plain_at_trained_size_matches_reference() -> TestResult {
    let (diff, shape, _) = max_diff(
        "dinov2_tiny_d32_l2_h2.safetensors",
        "dinov2_tiny_d32_l2_h2_in56x56.io.safetensors",
    )?;
    assert_eq!(shape, vec![1, 32, 4, 4]);
    eprintln!("max |diff| = {diff:e}");
    assert!(diff <= TOLERANCE, "max |diff| = {diff}");
    Ok(())
}

#[test]
fn registers_with_antialiased_interpolation_match_reference() -> TestResult {
    // 4 registers; input 84x42 -> 6x3 tokens (rows grow, columns shrink).
    let (diff, shape, enc) = max_diff(
        "dinov2_tiny_d32_l2_h2_reg4.safetensors",
        "dinov2_tiny_d32_l2_h2_reg4_in84x42.io.safetensors",
    )?;
    assert_eq!(shape, vec![2, 32, 6, 3]);
    assert_eq!(enc.arch().registers, 4);
    assert!(enc.arch().interpolation.antialias);
    eprintln!("max |diff| = {diff:e}");
    assert!(diff <= TOLERANCE, "max |diff| = {diff}");
    Ok(())
}

#[test]
fn swiglu_f16_weights_match_reference() -> TestResult {
    let (diff, shape, enc) = max_diff(
        "dinov2_tiny_d32_l2_h2_swiglu_f16_lowvar.safetensors",
        "dinov2_tiny_d32_l2_h2_swiglu_f16_lowvar_in98x56.io.safetensors",
    )?;
    assert_eq!(shape, vec![1, 32, 7, 4]);
    assert_eq!(enc.arch().mlp, MlpKind::SwiGlu);
    assert_eq!(enc.arch().mlp_hidden, 88);
    eprintln!("max |diff| = {diff:e}");
    assert!(diff <= TOLERANCE, "max |diff| = {diff}");
    Ok(())
}

#[test]
fn torch_hub_pth_without_config_matches_reference() -> TestResult {
    // Fused qkv, ls1/ls2 names, no config.json: heads, depth, MLP width and registers inferred.
    let (diff, shape, enc) = max_diff(
        "dinov2_tiny_d64_l2_h1_reg2_mlp2_hub.pth",
        "dinov2_tiny_d64_l2_h1_reg2_mlp2_hub_in70x56.io.safetensors",
    )?;
    assert_eq!(shape, vec![2, 64, 5, 4]);
    let arch = enc.arch();
    assert_eq!(enc.key_format(), KeyFormat::TorchHub);
    assert_eq!(
        (
            arch.dim,
            arch.depth,
            arch.heads,
            arch.mlp_hidden,
            arch.registers
        ),
        (64, 2, 1, 128, 2)
    );
    eprintln!("max |diff| = {diff:e}");
    assert!(diff <= TOLERANCE, "max |diff| = {diff}");
    Ok(())
}

#[test]
fn encoder_id_carries_sha256_of_the_weight_file_and_input_size() -> TestResult {
    let a = load_fixture(PLAIN, Some((42, 70)))?;
    let b = load_fixture(PLAIN, None)?;
    let c = load_fixture("dinov2_tiny_d32_l2_h2_reg4.safetensors", None)?;
    let (ia, ib, ic) = (a.id(), b.id(), c.id());
    assert_eq!(ia.weights_hash.len(), 64);
    assert!(ia.weights_hash.chars().all(|ch| ch.is_ascii_hexdigit()));
    assert_eq!(ia.weights_hash, ib.weights_hash);
    assert_ne!(ia.weights_hash, ic.weights_hash);
    assert_eq!((ia.input_height, ia.input_width), (42, 70));
    // Default input size = the config's / trained image size.
    assert_eq!(b.input_size(), (56, 56));
    assert_ne!(ia, ib);
    assert_eq!(c.id().name, "dinov2-d32-reg");
    Ok(())
}

/// The id changes with the architecture read from config.json, not only with the weight file:
/// the head count is invisible in the weights' shapes.
#[test]
fn encoder_id_changes_with_the_config_s_architecture() -> TestResult {
    let dir = tempfile::tempdir()?;
    let weights = dir.path().join("model.safetensors");
    std::fs::copy(fixtures().join(PLAIN), &weights)?;
    let config = std::fs::read_to_string(fixtures().join("dinov2_tiny_d32_l2_h2.config.json"))?;
    let config_path = dir.path().join("config.json");
    let load = |text: &str| -> Result<Dinov2Encoder, Box<dyn std::error::Error>> {
        std::fs::write(&config_path, text)?;
        Ok(Dinov2Encoder::load_any(
            &weights,
            Some(&config_path),
            None,
            &default_device(),
        )?)
    };
    let two_heads = load(&config)?;
    let four = config.replace("\"num_attention_heads\": 2", "\"num_attention_heads\": 4");
    assert_ne!(four, config);
    let four_heads = load(&four)?;
    assert_eq!(four_heads.arch().heads, 4);
    assert_ne!(two_heads.id().weights_hash, four_heads.id().weights_hash);
    // The same file and config again: the same id.
    assert_eq!(load(&config)?.id(), two_heads.id());
    Ok(())
}

/// Copy a fixture with tensors dropped / added, into a temp dir (with its config).
fn edited_fixture(
    dir: &tempfile::TempDir,
    drop: &str,
    add: Option<&str>,
) -> Result<PathBuf, Box<dyn std::error::Error>> {
    let src = fixtures().join("dinov2_tiny_d32_l2_h2.safetensors");
    let bytes = std::fs::read(&src)?;
    let st = SafeTensors::deserialize(&bytes)?;
    let extra = vec![0u8; 4 * 32];
    let mut views: Vec<(String, TensorView)> = st
        .tensors()
        .into_iter()
        .filter(|(k, _)| k != drop)
        .collect();
    if let Some(name) = add {
        views.push((
            name.to_string(),
            TensorView::new(safetensors::Dtype::F32, vec![32], &extra)?,
        ));
    }
    let out = dir.path().join("edited.safetensors");
    std::fs::write(&out, safetensors::serialize(views, None)?)?;
    std::fs::copy(
        fixtures().join("dinov2_tiny_d32_l2_h2.config.json"),
        dir.path().join("config.json"),
    )?;
    Ok(out)
}

/// A checkpoint whose MLP weight is not a matrix is a typed error, not a panic.
#[test]
fn an_mlp_weight_of_the_wrong_rank_is_an_error() -> TestResult {
    let dir = tempfile::tempdir()?;
    let key = "encoder.layer.0.mlp.fc1.weight";
    let path = edited_fixture(&dir, key, Some(key))?;
    let config = adacrop_model::encoder::dinov2::config_path_for(&path);
    match Dinov2Encoder::load_any(&path, config.as_deref(), None, &default_device()) {
        Err(Dinov2Error::Unsupported(message)) => assert!(message.contains(key), "{message}"),
        other => panic!("expected Unsupported, got {:?}", other.map(|e| e.id())),
    }
    Ok(())
}

#[test]
fn missing_key_is_reported_by_name() -> TestResult {
    let dir = tempfile::tempdir()?;
    let path = edited_fixture(&dir, "encoder.layer.1.attention.attention.key.bias", None)?;
    let config = adacrop_model::encoder::dinov2::config_path_for(&path);
    assert_eq!(config, Some(dir.path().join("config.json")));
    match Dinov2Encoder::load_any(&path, config.as_deref(), None, &default_device()) {
        Err(Dinov2Error::Keys {
            missing,
            unexpected,
        }) => {
            assert_eq!(
                missing,
                vec!["encoder.layer.1.attention.attention.key.bias".to_string()]
            );
            assert!(unexpected.is_empty(), "{unexpected:?}");
        }
        other => panic!("expected a missing-key error, got {other:?}"),
    }
    Ok(())
}

#[test]
fn unexpected_key_is_reported_by_name() -> TestResult {
    let dir = tempfile::tempdir()?;
    let path = edited_fixture(&dir, "", Some("encoder.layer.0.mlp.fc3.bias"))?;
    let config = dir.path().join("config.json");
    match Dinov2Encoder::load_any(&path, Some(&config), None, &default_device()) {
        Err(e @ Dinov2Error::Keys { .. }) => {
            let Dinov2Error::Keys {
                missing,
                unexpected,
            } = &e
            else {
                unreachable!()
            };
            assert!(missing.is_empty(), "{missing:?}");
            assert_eq!(
                unexpected,
                &vec!["encoder.layer.0.mlp.fc3.bias".to_string()]
            );
            assert!(
                e.to_string().contains("encoder.layer.0.mlp.fc3.bias"),
                "{e}"
            );
        }
        other => panic!("expected an unexpected-key error, got {other:?}"),
    }
    Ok(())
}

#[test]
fn a_whole_extra_block_is_unexpected_when_the_config_says_fewer_layers() -> TestResult {
    // Config depth 2 but the file pretends to have a block 2: its key is unexpected.
    let dir = tempfile::tempdir()?;
    let path = edited_fixture(&dir, "", Some("encoder.layer.2.norm1.weight"))?;
    let config = dir.path().join("config.json");
    match Dinov2Encoder::load_any(&path, Some(&config), None, &default_device()) {
        Err(Dinov2Error::Keys { unexpected, .. }) => {
            assert_eq!(unexpected, vec!["encoder.layer.2.norm1.weight".to_string()]);
        }
        other => panic!("expected an unexpected-key error, got {other:?}"),
    }
    Ok(())
}

#[test]
fn bad_input_size_is_an_error() -> TestResult {
    for size in [(43, 70), (42, 0), (0, 14)] {
        match load_fixture(PLAIN, Some(size)) {
            Err(Dinov2Error::BadInputSize {
                height,
                width,
                patch,
            }) => {
                assert_eq!((height, width, patch), (size.0, size.1, 14));
            }
            other => panic!("expected BadInputSize for {size:?}, got {other:?}"),
        }
    }
    Ok(())
}

#[test]
fn bad_image_batch_is_an_error_from_try_encode() -> TestResult {
    let device = default_device();
    let enc = load_fixture(PLAIN, Some((42, 70)))?;
    let gray = Tensor::<4>::zeros([1, 1, 42, 70], &device);
    assert!(matches!(
        enc.try_encode(gray),
        Err(Dinov2Error::BadImages { .. })
    ));
    let tiny = Tensor::<4>::zeros([1, 3, 13, 70], &device);
    assert!(matches!(
        enc.try_encode(tiny),
        Err(Dinov2Error::BadImages { .. })
    ));
    Ok(())
}

/// Through the `Encoder` trait a batch must be of the configured input size.
#[test]
fn bad_image_batch_is_an_error_from_the_encoder_trait() -> TestResult {
    let device = default_device();
    let enc = load_fixture(PLAIN, Some((42, 70)))?;
    let encode = |shape: [usize; 4]| enc.encode(Tensor::<4>::zeros(shape, &device));
    assert!(matches!(
        encode([1, 1, 42, 70]),
        Err(EncoderError::Channels { channels: 1 })
    ));
    assert!(matches!(
        encode([0, 3, 42, 70]),
        Err(EncoderError::EmptyBatch)
    ));
    assert!(matches!(
        encode([1, 3, 43, 70]),
        Err(EncoderError::InputSize { height: 43, .. })
    ));
    assert!(matches!(
        encode([1, 3, 56, 70]),
        Err(EncoderError::InputSize { height: 56, .. })
    ));
    assert_eq!(encode([2, 3, 42, 70])?.dims(), [2, enc.dim(), 3, 5]);
    Ok(())
}

#[test]
fn name_must_match_the_checkpoint_and_factory_wires_it() -> TestResult {
    let weights = fixtures().join("dinov2_tiny_d32_l2_h2_reg4.safetensors");
    let device = default_device();
    match Dinov2Encoder::load("dinov2-small-reg", &weights, None, &device) {
        Err(Dinov2Error::NameMismatch {
            dim,
            registers,
            expected,
            ..
        }) => {
            assert_eq!(
                (dim, registers, expected.as_str()),
                (32, 4, "dinov2-d32-reg")
            );
        }
        other => panic!("expected NameMismatch, got {other:?}"),
    }
    let spec = EncoderSpec {
        name: "dinov2-small".into(),
        weights: Some(weights),
        input_size: Some((28, 42)),
    };
    match build_encoder(&spec, &device) {
        Err(EncoderError::Dinov2(Dinov2Error::NameMismatch { .. })) => {}
        Err(other) => panic!("expected NameMismatch through build_encoder, got {other:?}"),
        Ok(_) => panic!("a width-32 checkpoint must not load as dinov2-small"),
    }
    // `dinov2` takes any DINOv2-family checkpoint and keeps its name in the id.
    let any = build_encoder(
        &EncoderSpec {
            name: "dinov2".into(),
            ..spec
        },
        &device,
    )?;
    assert_eq!((any.id().name.as_str(), any.dim()), ("dinov2", 32));
    Ok(())
}

#[test]
fn other_input_sizes_are_resampled_on_the_fly() -> TestResult {
    // Encoding at the configured size and at another size through the same encoder equals
    // loading one encoder per size.
    let device = default_device();
    let a = load_fixture(PLAIN, Some((42, 70)))?;
    let b = load_fixture(PLAIN, Some((70, 42)))?;
    let images = Tensor::<4>::random(
        [1, 3, 70, 42],
        burn::tensor::Distribution::Normal(0.0, 1.0),
        &device,
    );
    let x = a
        .try_encode(images.clone())?
        .into_data()
        .try_to_vec::<f32>()?;
    let y = b.try_encode(images)?.into_data().try_to_vec::<f32>()?;
    let diff = x
        .iter()
        .zip(&y)
        .map(|(p, q)| (p - q).abs())
        .fold(0f32, f32::max);
    assert!(diff <= 1e-6, "{diff}");
    Ok(())
}

/// A copy of `base` (or `{}`) with `edits` applied, written into `dir`.
fn edited_config(
    dir: &tempfile::TempDir,
    base: Option<&str>,
    edits: &[(&str, serde_json::Value)],
) -> Result<PathBuf, Box<dyn std::error::Error>> {
    let mut config: serde_json::Value = match base {
        Some(name) => serde_json::from_str(&std::fs::read_to_string(fixtures().join(name))?)?,
        None => serde_json::json!({}),
    };
    for (key, value) in edits {
        config[*key] = value.clone();
    }
    let path = dir.path().join("edited.config.json");
    std::fs::write(&path, serde_json::to_string(&config)?)?;
    Ok(path)
}

// The fixtures must be able to catch candle's three DINOv2 mistakes: each variation below is
// applied to our side only and has to push the difference far beyond the tolerance.

#[test]
fn fixtures_catch_a_wrong_interpolation_mode() -> TestResult {
    let dir = tempfile::tempdir()?;
    let plain_aa = edited_config(
        &dir,
        Some("dinov2_tiny_d32_l2_h2.config.json"),
        &[("interpolate_antialias", serde_json::json!(true))],
    )?;
    let (diff, ..) = max_diff_with_config(
        PLAIN,
        "dinov2_tiny_d32_l2_h2_in42x70.io.safetensors",
        Some(&plain_aa),
    )?;
    assert!(
        diff > 100.0 * TOLERANCE,
        "antialiasing the plain model changed only {diff}"
    );
    let reg_no_aa = edited_config(
        &dir,
        Some("dinov2_tiny_d32_l2_h2_reg4.config.json"),
        &[("interpolate_antialias", serde_json::json!(false))],
    )?;
    let (diff, ..) = max_diff_with_config(
        "dinov2_tiny_d32_l2_h2_reg4.safetensors",
        "dinov2_tiny_d32_l2_h2_reg4_in84x42.io.safetensors",
        Some(&reg_no_aa),
    )?;
    assert!(
        diff > 100.0 * TOLERANCE,
        "plain bicubic for the -reg model changed only {diff}"
    );
    let offset = edited_config(
        &dir,
        None,
        &[("interpolate_offset", serde_json::json!(0.1))],
    )?;
    let (diff, ..) = max_diff_with_config(
        "dinov2_tiny_d64_l2_h1_reg2_mlp2_hub.pth",
        "dinov2_tiny_d64_l2_h1_reg2_mlp2_hub_in70x56.io.safetensors",
        Some(&offset),
    )?;
    assert!(
        diff > 10.0 * TOLERANCE,
        "the +0.1 scale offset changed only {diff}"
    );
    Ok(())
}

#[test]
fn fixtures_catch_a_wrong_layer_norm_eps() -> TestResult {
    let dir = tempfile::tempdir()?;
    let eps = edited_config(
        &dir,
        Some("dinov2_tiny_d32_l2_h2_swiglu_f16_lowvar.config.json"),
        &[("layer_norm_eps", serde_json::json!(1e-5))],
    )?;
    let (diff, ..) = max_diff_with_config(
        "dinov2_tiny_d32_l2_h2_swiglu_f16_lowvar.safetensors",
        "dinov2_tiny_d32_l2_h2_swiglu_f16_lowvar_in98x56.io.safetensors",
        Some(&eps),
    )?;
    assert!(
        diff > 100.0 * TOLERANCE,
        "eps 1e-5 instead of 1e-6 changed only {diff}"
    );
    Ok(())
}

#[test]
fn fixtures_catch_a_height_width_swap() -> TestResult {
    // Transposing our 3x5 token grid (as a swapped reshape would) cannot match the reference.
    let tensors = read_f32(&fixtures().join("dinov2_tiny_d32_l2_h2_in42x70.io.safetensors"))?;
    let (shape, expected) = tensors
        .get("patch_tokens")
        .ok_or("no patch_tokens")?
        .clone();
    let (n, d, h, w) = (shape[0], shape[1], shape[2], shape[3]);
    let mut swapped = vec![0f32; expected.len()];
    for b in 0..n {
        for c in 0..d {
            for i in 0..h * w {
                // Read the grid as [w, h] row-major, as a swap would.
                let (y, x) = (i % h, i / h);
                swapped[((b * d + c) * h * w) + i] = expected[((b * d + c) * h + y) * w + x];
            }
        }
    }
    let diff = swapped
        .iter()
        .zip(&expected)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(diff > 0.1, "{diff}");
    Ok(())
}

#[test]
fn foreign_naming_schemes_are_refused_with_names() -> TestResult {
    let src = fixtures().join(PLAIN);
    let bytes = std::fs::read(&src)?;
    let st = SafeTensors::deserialize(&bytes)?;
    let dir = tempfile::tempdir()?;
    let config = fixtures().join("dinov2_tiny_d32_l2_h2.config.json");
    // A classification checkpoint's `dinov2.` prefix: not a DINOv2 backbone file.
    let prefixed: Vec<(String, TensorView)> = st
        .tensors()
        .into_iter()
        .map(|(k, v)| (format!("dinov2.{k}"), v))
        .collect();
    let path = dir.path().join("prefixed.safetensors");
    std::fs::write(&path, safetensors::serialize(prefixed, None)?)?;
    match Dinov2Encoder::load_any(&path, Some(&config), None, &default_device()) {
        Err(Dinov2Error::UnknownKeyFormat { sample }) => {
            assert!(
                sample.iter().all(|k| k.starts_with("dinov2.")),
                "{sample:?}"
            )
        }
        other => panic!("expected UnknownKeyFormat, got {other:?}"),
    }
    // transformers 5 module names (q_proj, ...): every renamed key is reported both ways.
    let renamed: Vec<(String, TensorView)> = st
        .tensors()
        .into_iter()
        .map(|(k, v)| {
            (
                k.replace("attention.attention.query", "attention.q_proj"),
                v,
            )
        })
        .collect();
    let path = dir.path().join("renamed.safetensors");
    std::fs::write(&path, safetensors::serialize(renamed, None)?)?;
    match Dinov2Encoder::load_any(&path, Some(&config), None, &default_device()) {
        Err(Dinov2Error::Keys {
            missing,
            unexpected,
        }) => {
            assert_eq!(missing.len(), 4, "{missing:?}"); // weight + bias, 2 blocks
            assert!(
                missing.contains(&"encoder.layer.1.attention.attention.query.bias".to_string())
            );
            assert!(unexpected.contains(&"encoder.layer.0.attention.q_proj.weight".to_string()));
            assert_eq!(unexpected.len(), 4, "{unexpected:?}");
        }
        other => panic!("expected a key error, got {other:?}"),
    }
    Ok(())
}

#[test]
fn config_structure_wins_and_the_tensor_is_named() -> TestResult {
    let dir = tempfile::tempdir()?;
    let two = edited_config(
        &dir,
        Some("dinov2_tiny_d32_l2_h2_reg4.config.json"),
        &[("num_register_tokens", serde_json::json!(2))],
    )?;
    let weights = fixtures().join("dinov2_tiny_d32_l2_h2_reg4.safetensors");
    match Dinov2Encoder::load_any(&weights, Some(&two), None, &default_device()) {
        Err(Dinov2Error::ShapeMismatch {
            key,
            expected,
            found,
        }) => {
            assert_eq!(key, "embeddings.register_tokens");
            assert_eq!((expected, found), (vec![1, 2, 32], vec![1, 4, 32]));
        }
        other => panic!("expected ShapeMismatch, got {other:?}"),
    }
    let swiglu = edited_config(
        &dir,
        Some("dinov2_tiny_d32_l2_h2.config.json"),
        &[("use_swiglu_ffn", serde_json::json!(true))],
    )?;
    match Dinov2Encoder::load_any(
        &fixtures().join(PLAIN),
        Some(&swiglu),
        None,
        &default_device(),
    ) {
        Err(Dinov2Error::Keys {
            missing,
            unexpected,
        }) => {
            assert!(
                missing.contains(&"encoder.layer.0.mlp.weights_in.weight".to_string()),
                "{missing:?}"
            );
            assert!(
                unexpected.contains(&"encoder.layer.1.mlp.fc2.bias".to_string()),
                "{unexpected:?}"
            );
        }
        other => panic!("expected a key error, got {other:?}"),
    }
    Ok(())
}
