//! DINOv2 ViT-S/14 benchmark (`cargo bench -p adacrop-model --bench dinov2`): forward images/s
//! at 224x308 with random weights, plus, when `python3` has torch + transformers, the same
//! random model in PyTorch in the same run (`benches/dinov2_torch.py`): its forward time, the
//! ratio, and the max |diff| of the outputs at full size (a full-scale parity check).

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use adacrop_model::backend::default_device;
use adacrop_model::encoder::Encoder;
use adacrop_model::encoder::dinov2::Dinov2Encoder;
use burn::tensor::{Distribution, Tensor, TensorData};
use safetensors::tensor::TensorView;

const SIZE: (usize, usize) = (224, 308);
const BATCH: usize = 4;
const REPS: usize = 3;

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

/// Median ms/image of `REPS` timed batches after one warm-up.
fn time_forward(encoder: &Dinov2Encoder, images: &Tensor<4>) -> BenchResult<f64> {
    let _ = encoder.try_encode(images.clone())?.into_data();
    let mut ms = Vec::new();
    for _ in 0..REPS {
        let start = Instant::now();
        let _ = encoder.try_encode(images.clone())?.into_data();
        ms.push(start.elapsed().as_secs_f64() * 1e3 / images.dims()[0] as f64);
    }
    ms.sort_by(f64::total_cmp);
    Ok(ms[ms.len() / 2])
}

/// Run the PyTorch side: writes `model.safetensors`, `config.json`, `io.safetensors` into `dir`
/// and returns its printed ms/image. `None` when python3, torch or transformers is missing.
fn run_torch(dir: &Path, threads: usize) -> Option<f64> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/dinov2_torch.py");
    let out = Command::new("python3")
        .arg(&script)
        .args([
            "--out",
            &dir.display().to_string(),
            "--threads",
            &threads.to_string(),
        ])
        .args(["--batch", &BATCH.to_string(), "--reps", &REPS.to_string()])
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
    text.lines()
        .find_map(|l| l.strip_prefix("torch_ms_per_image "))
        .and_then(|v| v.trim().parse().ok())
}

fn main() -> BenchResult<()> {
    let device = default_device();
    let threads = rayon::current_num_threads();
    let dir = tempfile::tempdir()?;
    let torch_ms = run_torch(dir.path(), threads);
    let (encoder, images, reference) = if torch_ms.is_some() {
        // Same random weights and input as the PyTorch run.
        let encoder = Dinov2Encoder::load(
            "dinov2-small",
            &dir.path().join("model.safetensors"),
            Some(SIZE),
            &device,
        )?;
        let bytes = std::fs::read(dir.path().join("io.safetensors"))?;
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
        let images = Tensor::<4>::from_data(TensorData::new(pixels, shape), &device);
        (encoder, images, Some(f32s("patch_tokens")?.1))
    } else {
        let path = dir.path().join("vits14_random.safetensors");
        write_random_vits(&path)?;
        let encoder = Dinov2Encoder::load("dinov2-small", &path, Some(SIZE), &device)?;
        let images = Tensor::<4>::random(
            [BATCH, 3, SIZE.0, SIZE.1],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        (encoder, images, None)
    };
    if let Some(expected) = reference {
        let ours = encoder
            .try_encode(images.clone())?
            .into_data()
            .try_to_vec::<f32>()?;
        let diff = ours
            .iter()
            .zip(&expected)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        println!(
            "dinov2-small parity at {}x{} (37x37 -> 16x22 bicubic): max |diff| vs PyTorch = {diff:.2e}",
            SIZE.0, SIZE.1
        );
    }
    let ms = time_forward(&encoder, &images)?;
    println!(
        "dinov2-small (burn flex) {}x{}, batch {BATCH}, {threads} threads: {:.1} ms/image ({:.2} images/s), D = {}",
        SIZE.0,
        SIZE.1,
        ms,
        1e3 / ms,
        encoder.dim()
    );
    match torch_ms {
        Some(t) => println!(
            "dinov2-small (PyTorch {threads} threads, same weights/input): {t:.1} ms/image; burn/PyTorch time ratio {:.2}",
            ms / t
        ),
        None => println!(
            "PyTorch ViT-S/14 comparison: skipped (needs python3 with torch + transformers)"
        ),
    }
    Ok(())
}
