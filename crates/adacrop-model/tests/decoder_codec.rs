//! Decoder + codec together: a tiny decoder trained on the codec's Gaussian targets learns to
//! place its heatmap peaks where the keypoints are (off-image intercepts included), and a
//! checkpoint of it decodes to the same keypoints after reloading.

use adacrop_geometry::{Intrinsics, KeypointTriple};
use adacrop_model::backend::{default_autodiff_device, default_device};
use adacrop_model::checkpoint::{CheckpointMeta, load_checkpoint, save_checkpoint};
use adacrop_model::codec::{HeatmapCodec, HeatmapCodecConfig};
use adacrop_model::decoder::{KeypointDecoderConfig, TrainableParts};
use adacrop_model::encoder::{EncoderId, EncoderSpec};
use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Distribution, Tensor};

type TestResult = Result<(), Box<dyn std::error::Error>>;

#[test]
fn tiny_decoder_learns_codec_targets() -> TestResult {
    // 64x48 images, token grid 3x4 -> heatmaps 12x16.
    let codec = HeatmapCodec::new(HeatmapCodecConfig {
        sigma: 1.0,
        ..HeatmapCodecConfig::new((64, 48), (12, 16))
    })?;
    let keypoints = [
        KeypointTriple {
            vanishing_point: [30.0, 12.0],
            left_intercept: [-20.0, 47.0],
            right_intercept: [60.0, 47.0],
        },
        KeypointTriple {
            vanishing_point: [36.0, 16.0],
            left_intercept: [10.0, 47.0],
            right_intercept: [90.0, 47.0],
        },
    ];
    let device = default_autodiff_device();
    burn::tensor::Device::seed(&device, 7);
    let config = KeypointDecoderConfig::new()
        .with_in_channels(8)
        .with_block1_channels(16)
        .with_block2_channels(16);
    let mut decoder = config.init(&device).with_trainable(TrainableParts::ALL);
    let tokens = Tensor::<4>::random([2, 8, 3, 4], Distribution::Normal(0.0, 1.0), &device);
    let (targets, _) = codec.encode_batch(&keypoints, &device)?;
    let mut optim = AdamWConfig::new().with_weight_decay(0.0).init();
    let mut first_loss = None;
    let mut last_loss = 0.0;
    for _ in 0..150 {
        let loss = (decoder.forward(tokens.clone()) - targets.clone())
            .powi_scalar(2)
            .mean();
        last_loss = loss.clone().into_scalar::<f32>();
        first_loss.get_or_insert(last_loss);
        let grads = GradientsParams::from_grads(loss.backward(), &decoder);
        decoder = optim.step(3e-3, decoder, grads);
    }
    let first_loss = first_loss.ok_or("no steps")?;
    assert!(
        last_loss < 0.2 * first_loss,
        "loss {first_loss} -> {last_loss}"
    );

    // Training-mode forward (batch statistics, as during the fit) decodes near the labels.
    let decoded = codec.decode_batch(decoder.forward(tokens.clone()))?;
    for (d, kp) in decoded.iter().zip(&keypoints) {
        for (p, q) in d.keypoints.to_array().iter().zip(kp.to_array()) {
            let err = (p[0] - q[0]).abs() + (p[1] - q[1]).abs();
            // An off-image intercept is extrapolated from two heatmap peaks, so allow more.
            assert!(err < 4.0, "decoded {p:?} for label {q:?} (L1 {err})");
        }
    }

    // Checkpoint round trip: the reloaded decoder gives identical heatmaps and keypoints.
    let dir = tempfile::tempdir()?;
    let meta = CheckpointMeta::new(
        config,
        codec.config().clone(),
        EncoderId {
            name: "builtin".into(),
            weights_hash: "test".into(),
            input_height: 42,
            input_width: 56,
        },
        EncoderSpec::default(),
        Intrinsics {
            width: 64,
            height: 48,
            fx: 35.0,
            fy: 35.0,
            cx: 32.0,
            cy: 24.0,
        },
    );
    save_checkpoint(dir.path(), &decoder, &meta)?;
    let inference = default_device();
    let (loaded, _) = load_checkpoint(dir.path(), &inference)?;
    let tokens_plain = tokens.inner();
    let a = codec.decode_batch(decoder.valid().forward(tokens_plain.clone()))?;
    let b = codec.decode_batch(loaded.forward(tokens_plain))?;
    assert_eq!(a, b);
    Ok(())
}
