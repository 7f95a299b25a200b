//! DINOv2 benchmark (`cargo bench -p adacrop-model --bench dinov2`): forward time per image of a
//! random ViT-S/14 at 224x308, batch 1 and 16, for both engines (the CPU kernels and the burn
//! ops), alternating in rounds with PyTorch (`benches/dinov2_torch.py`, transformers
//! `Dinov2Model`, SDPA) on the same weights when `python3` has torch + transformers; then the
//! full-size parity (max |diff| of the outputs, 37x37 -> 16x22 interpolation, 12 blocks).
//! Without Python it times the Rust engines on a random torch-hub-named checkpoint.
//!
//! Environment: `ADACROP_BENCH_ROUNDS` (default 2), `ADACROP_BENCH_REPS` (default 3, timed
//! passes per reading, after one warm-up), `ADACROP_BENCH_MODELS` (default `small`; `small,base`
//! adds dinov2-base at batch 16, PyTorch needed), `ADACROP_BENCH_ENGINE=cpu|burn` times one engine only (for profiling). The table's `best` is the fastest round (the host is shared: the least
//! disturbed reading), ratios are best against best.
//!
//! After the dinov2-small table it measures the per-frame latency of prediction at batch 1 with
//! the CPU engine and with the built-in encoder (112x154), alternating in rounds:
//! `ADACROP_BENCH_LATENCY_FRAMES` frames a round (default 40, after one warm-up; 0 skips it).

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use adacrop_model::backend::default_device;
use adacrop_model::codec::{HeatmapCodec, HeatmapCodecConfig};
use adacrop_model::decoder::KeypointDecoderConfig;
use adacrop_model::encoder::builtin::BuiltinEncoder;
use adacrop_model::encoder::dinov2::{Dinov2Encoder, Dinov2Engine};
use adacrop_model::encoder::{Encoder, PATCH};
use adacrop_model::preprocess::preprocess_items;
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use image::{Rgb, RgbImage};
use safetensors::tensor::TensorView;

const SIZE: (usize, usize) = (224, 308);

type BenchResult<T> = Result<T, Box<dyn std::error::Error>>;

/// Deterministic pseudo-random normal-ish values (xorshift + sum of uniforms).
struct Rng(u64);

impl Rng {
    fn next_f32(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
    fn normal(&mut self, std: f32) -> f32 {
        let s: f32 = (0..4).map(|_| self.next_f32()).sum();
        (s - 2.0) * std * 1.732
    }
}

/// Write a random ViT-S/14 checkpoint with the original torch-hub names (no config: the
/// architecture is inferred, 384 -> 6 heads).
fn write_random_vits(path: &Path) -> BenchResult<()> {
    let (d, depth, hidden, grid) = (384usize, 12usize, 1536usize, 37usize);
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let mut shapes: Vec<(String, Vec<usize>, f32)> = vec![
        ("cls_token".into(), vec![1, 1, d], 0.5),
        ("mask_token".into(), vec![1, d], 0.0),
        ("pos_embed".into(), vec![1, 1 + grid * grid, d], 0.5),
        ("patch_embed.proj.weight".into(), vec![d, 3, 14, 14], 0.04),
        ("patch_embed.proj.bias".into(), vec![d], 0.1),
        ("norm.weight".into(), vec![d], 1.0),
        ("norm.bias".into(), vec![d], 0.1),
    ];
    for i in 0..depth {
        let b = |s: &str| format!("blocks.{i}.{s}");
        shapes.extend([
            (b("norm1.weight"), vec![d], 1.0),
            (b("norm1.bias"), vec![d], 0.1),
            (b("attn.qkv.weight"), vec![3 * d, d], 0.05),
            (b("attn.qkv.bias"), vec![3 * d], 0.1),
            (b("attn.proj.weight"), vec![d, d], 0.05),
            (b("attn.proj.bias"), vec![d], 0.1),
            (b("ls1.gamma"), vec![d], 0.5),
            (b("norm2.weight"), vec![d], 1.0),
            (b("norm2.bias"), vec![d], 0.1),
            (b("mlp.fc1.weight"), vec![hidden, d], 0.05),
            (b("mlp.fc1.bias"), vec![hidden], 0.1),
            (b("mlp.fc2.weight"), vec![d, hidden], 0.025),
            (b("mlp.fc2.bias"), vec![d], 0.1),
            (b("ls2.gamma"), vec![d], 0.5),
        ]);
    }
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = shapes
        .into_iter()
        .map(|(name, shape, std)| {
            let n: usize = shape.iter().product();
            let ones = name.ends_with("norm1.weight")
                || name.ends_with("norm2.weight")
                || name == "norm.weight";
            let data: Vec<u8> = (0..n)
                .flat_map(|_| {
                    let v = if ones {
                        1.0 + rng.normal(0.1)
                    } else {
                        rng.normal(std)
                    };
                    v.to_le_bytes()
                })
                .collect();
            (name, shape, data)
        })
        .collect();
    let mut views = Vec::new();
    for (name, shape, data) in &bytes {
        views.push((
            name.clone(),
            TensorView::new(safetensors::Dtype::F32, shape.clone(), data)?,
        ));
    }
    std::fs::write(path, safetensors::serialize(views, None)?)?;
    Ok(())
}

/// Median ms/image of `reps` timed passes after one warm-up.
fn time_forward(encoder: &Dinov2Encoder, images: &Tensor<4>, reps: usize) -> BenchResult<f64> {
    let _ = encoder.try_encode(images.clone())?.into_data();
    let mut ms = Vec::new();
    for _ in 0..reps.max(1) {
        let start = Instant::now();
        let _ = encoder.try_encode(images.clone())?.into_data();
        ms.push(start.elapsed().as_secs_f64() * 1e3 / images.dims()[0] as f64);
    }
    ms.sort_by(f64::total_cmp);
    Ok(ms[ms.len() / 2])
}

/// One reading of the PyTorch side: writes (first call) or loads the model in `dir`, and
/// returns its ms/image per batch. `None` when python3, torch or transformers is missing.
fn run_torch(
    dir: &Path,
    size: &str,
    batches: &[usize],
    threads: usize,
    reps: usize,
) -> Option<Vec<(usize, f64)>> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/dinov2_torch.py");
    let list: Vec<String> = batches.iter().map(|b| b.to_string()).collect();
    let out = Command::new("python3")
        .arg(&script)
        .args(["--out", &dir.display().to_string(), "--size", size])
        .args([
            "--threads",
            &threads.to_string(),
            "--reps",
            &reps.to_string(),
        ])
        .args(["--batches", &list.join(",")])
        .output()
        .ok()?;
    if !out.status.success() {
        eprintln!(
            "PyTorch comparison skipped: {}",
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
        return None;
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let readings: Vec<(usize, f64)> = text
        .lines()
        .filter_map(|l| {
            let mut parts = l.strip_prefix("torch_ms_per_image ")?.split_whitespace();
            Some((parts.next()?.parse().ok()?, parts.next()?.parse().ok()?))
        })
        .collect();
    (readings.len() == batches.len()).then_some(readings)
}

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The reference input and output written by the PyTorch side.
fn read_io(dir: &Path) -> BenchResult<(Vec<usize>, Vec<f32>, Vec<f32>)> {
    let bytes = std::fs::read(dir.join("io.safetensors"))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)?;
    let f32s = |name: &str| -> BenchResult<(Vec<usize>, Vec<f32>)> {
        let v = st.tensor(name)?;
        let data = v
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Ok((v.shape().to_vec(), data))
    };
    let (shape, pixels) = f32s("pixel_values")?;
    Ok((shape, pixels, f32s("patch_tokens")?.1))
}

/// Time one model size at `batches`, alternating engines and PyTorch over `rounds`.
fn bench(size: &str, batches: &[usize], rounds: usize, reps: usize) -> BenchResult<()> {
    let device = default_device();
    let threads = rayon::current_num_threads();
    let dir = tempfile::tempdir()?;
    let name = format!("dinov2-{size}");
    let first_torch = run_torch(dir.path(), size, batches, threads, reps);
    let weights = if first_torch.is_some() {
        dir.path().join("model.safetensors")
    } else if size == "small" {
        let path = dir.path().join("vits14_random.safetensors");
        write_random_vits(&path)?;
        path
    } else {
        println!("{name}: skipped (needs python3 with torch + transformers)");
        return Ok(());
    };
    let load = |engine| Dinov2Encoder::load_any_with(&weights, None, Some(SIZE), &device, engine);
    let engines = [
        ("adacrop cpu", load(Dinov2Engine::Cpu)?),
        ("burn ops", load(Dinov2Engine::Burn)?),
    ];
    if first_torch.is_some() {
        let (shape, pixels, expected) = read_io(dir.path())?;
        for (label, encoder) in &engines {
            let images =
                Tensor::<4>::from_data(TensorData::new(pixels.clone(), shape.clone()), &device);
            let ours = encoder
                .try_encode(images)?
                .into_data()
                .try_to_vec::<f32>()?;
            let diff = ours
                .iter()
                .zip(&expected)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            println!(
                "{name} parity ({label}) at {}x{} (37x37 -> 16x22 bicubic): max |diff| vs PyTorch = {diff:.2e}",
                SIZE.0, SIZE.1
            );
        }
    }
    let images: Vec<Tensor<4>> = batches.iter().map(|&b| random_images(b, &device)).collect();
    // readings[impl][batch] over rounds; impl 0, 1: the engines, 2: PyTorch.
    let mut readings = vec![vec![Vec::new(); batches.len()]; 3];
    let mut torch = first_torch;
    for round in 0..rounds {
        if round > 0 && torch.is_some() {
            torch = run_torch(dir.path(), size, batches, threads, reps);
        }
        if let Some(t) = &torch {
            for (i, &(_, ms)) in t.iter().enumerate() {
                readings[2][i].push(ms);
            }
        }
        let order: [usize; 2] = if round % 2 == 0 { [0, 1] } else { [1, 0] };
        let only = std::env::var("ADACROP_BENCH_ENGINE").ok();
        for e in order {
            match (only.as_deref(), e) {
                (Some("cpu"), 1) | (Some("burn"), 0) => continue,
                _ => {}
            }
            for (i, batch) in images.iter().enumerate() {
                readings[e][i].push(time_forward(&engines[e].1, batch, reps)?);
            }
        }
    }
    let best = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    println!(
        "\n{name} at {}x{}, {threads} threads, {rounds} rounds x {reps} passes (ms/image per round; best)",
        SIZE.0, SIZE.1
    );
    println!("| implementation | batch | rounds (ms/image) | best ms/image | vs PyTorch |");
    println!("| --- | --- | --- | --- | --- |");
    let labels = [engines[0].0, engines[1].0, "PyTorch (HF, SDPA)"];
    for (k, label) in labels.iter().enumerate() {
        for (i, &batch) in batches.iter().enumerate() {
            let r = &readings[k][i];
            if r.is_empty() {
                continue;
            }
            let shown: Vec<String> = r.iter().map(|v| format!("{v:.1}")).collect();
            let ratio = match readings[2][i].is_empty() {
                true => "-".to_string(),
                false => format!("{:.2}", best(r) / best(&readings[2][i])),
            };
            println!(
                "| {label} | {batch} | {} | {:.1} | {ratio} |",
                shown.join(", "),
                best(r)
            );
        }
    }
    let frames = env_usize("ADACROP_BENCH_LATENCY_FRAMES", 40);
    if size == "small" && frames > 0 {
        let builtin = BuiltinEncoder::new((112, 154), &device);
        let encoders: [(&str, &dyn Encoder); 2] =
            [("builtin", &builtin), ("dinov2-small (cpu)", &engines[0].1)];
        println!(
            "\nper-frame latency at batch 1 ({frames} frames a round after one warm-up; ms, p50 / p99)"
        );
        println!("| encoder | input | round | encoder | decoder | codec | total |");
        println!("| --- | --- | --- | --- | --- | --- | --- |");
        for round in 0..rounds {
            let order: [usize; 2] = if round % 2 == 0 { [0, 1] } else { [1, 0] };
            for e in order {
                let (label, encoder) = encoders[e];
                let parts = frame_latency(encoder, frames, &device)?;
                let (h, w) = encoder.input_size();
                let cells: Vec<String> = parts
                    .iter()
                    .map(|p| format!("{:.2} / {:.2}", percentile(p, 0.5), percentile(p, 0.99)))
                    .collect();
                println!(
                    "| {label} | {h}x{w} | {} | {} |",
                    round + 1,
                    cells.join(" | ")
                );
            }
        }
    }
    Ok(())
}

/// The times (ms) of `frames` predictions at batch 1 after one warm-up, per part: the
/// preprocessing of a 320x224 RGB image with the encoder, a decoder of fresh weights (its time
/// does not depend on them), the codec's decode, and their total. The same steps, in the same
/// order, as `adacrop predict --latency` (`adacrop_train::evaluate::predict_frame`, which this
/// crate cannot call: `adacrop-train` depends on it), without the navigation geometry that adds
/// about 0.03 ms.
fn frame_latency(
    encoder: &dyn Encoder,
    frames: usize,
    device: &Device,
) -> BenchResult<[Vec<f64>; 4]> {
    let (ih, iw) = encoder.input_size();
    let (gh, gw) = (ih / PATCH, iw / PATCH);
    let decoder = KeypointDecoderConfig::new()
        .with_in_channels(encoder.dim())
        .init(device);
    let codec = HeatmapCodec::new(HeatmapCodecConfig::new((320, 224), (4 * gh, 4 * gw)))?;
    let image = RgbImage::from_fn(320, 224, |x, y| {
        Rgb([(x % 251) as u8, (y % 241) as u8, ((x * y) % 239) as u8])
    });
    let shape = [1, encoder.dim(), gh, gw];
    let mut parts: [Vec<f64>; 4] = Default::default();
    for frame in 0..=frames {
        let t0 = Instant::now();
        let x = preprocess_items(&[(&image, false)], (ih, iw), device)?;
        let features = encoder.encode(x)?.into_data().try_into_vec::<f32>()?;
        let t1 = Instant::now();
        let features = Tensor::<4>::from_data(TensorData::new(features, shape), device);
        let heatmaps = decoder
            .forward(features)
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()?;
        let t2 = Instant::now();
        let _ = codec.decode(&heatmaps)?;
        let t3 = Instant::now();
        if frame > 0 {
            let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
            for (part, v) in parts
                .iter_mut()
                .zip([ms(t0, t1), ms(t1, t2), ms(t2, t3), ms(t0, t3)])
            {
                part.push(v);
            }
        }
    }
    Ok(parts)
}

/// The `q` quantile of `values` (nearest rank; `NaN` when empty).
fn percentile(values: &[f64], q: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n => v[((q * n as f64).ceil() as usize).clamp(1, n) - 1],
    }
}

/// `batch` images of standard-normal pixels.
fn random_images(batch: usize, device: &Device) -> Tensor<4> {
    Tensor::<4>::random(
        [batch, 3, SIZE.0, SIZE.1],
        Distribution::Normal(0.0, 1.0),
        device,
    )
}

fn main() -> BenchResult<()> {
    let rounds = env_usize("ADACROP_BENCH_ROUNDS", 2).max(1);
    let reps = env_usize("ADACROP_BENCH_REPS", 3).max(1);
    let models = std::env::var("ADACROP_BENCH_MODELS").unwrap_or_else(|_| "small".into());
    for model in models.split(',').map(str::trim) {
        match model {
            "small" => bench("small", &[1, 16], rounds, reps)?,
            "base" => bench("base", &[16], rounds, reps)?,
            other => {
                return Err(
                    format!("ADACROP_BENCH_MODELS: unknown model `{other}` (small, base)").into(),
                );
            }
        }
    }
    Ok(())
}
