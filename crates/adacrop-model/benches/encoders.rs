//! Encoder and feature-cache benchmark (`cargo xtask bench encoders`): images/s of the built-in
//! encoder at 224x308 and feature-cache write/read MB/s (f16 and f32).

use std::time::Instant;

use adacrop_model::backend::default_device;
use adacrop_model::encoder::Encoder;
use adacrop_model::encoder::builtin::BuiltinEncoder;
use adacrop_model::preprocess::preprocess_batch;
use image::{Rgb, RgbImage};

/// A 320x224 synthetic field-like image (soil, sky, green rows converging), varied by `seed`.
fn field_image(seed: u32) -> RgbImage {
    let vp = (
        140.0 + (seed % 7) as f32 * 6.0,
        50.0 + (seed % 5) as f32 * 4.0,
    );
    RgbImage::from_fn(320, 224, |x, y| {
        let (xf, yf) = (x as f32, y as f32);
        let n = (x.wrapping_mul(2654435761u32.wrapping_mul(y + 1 + seed)) >> 27) as u8;
        if yf < vp.1 {
            return Rgb([150, 170, 200]);
        }
        let depth = (yf - vp.1) / (223.0 - vp.1);
        for ub in [-80.0, 60.0, 260.0, 400.0] {
            if (xf - (vp.0 + (ub - vp.0) * depth)).abs() <= 1.0 + 12.0 * depth {
                return Rgb([50 + n, 140 + n, 40]);
            }
        }
        Rgb([120 + n, 90 + n, 60])
    })
}

fn bench_builtin() {
    let device = default_device();
    let size = (224, 308);
    let encoder = BuiltinEncoder::new(size, &device);
    let images: Vec<RgbImage> = (0..16).map(field_image).collect();
    let refs: Vec<&RgbImage> = images.iter().collect();
    let batch = match preprocess_batch(&refs, size, false, &device) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("preprocess failed: {e}");
            return;
        }
    };
    if let Err(e) = encoder.encode(batch.clone()) {
        eprintln!("encode failed: {e}");
        return;
    }
    let reps = 5;
    let start = Instant::now();
    for _ in 0..reps {
        let _ = encoder.encode(batch.clone());
    }
    let secs = start.elapsed().as_secs_f64();
    let n = (reps * images.len()) as f64;
    println!(
        "builtin encoder 224x308, batch 16, {} threads: {:.1} images/s ({:.1} ms/image)",
        rayon::current_num_threads(),
        n / secs,
        1e3 * secs / n
    );
    let start = Instant::now();
    for _ in 0..reps {
        let _ = preprocess_batch(&refs, size, false, &device);
    }
    let secs = start.elapsed().as_secs_f64();
    println!("preprocess 320x224 -> 224x308: {:.1} images/s", n / secs);
}

/// Cache write and read throughput for 384x16x22 feature maps (one 224x308 image each).
fn bench_cache() {
    use adacrop_model::cache::{CacheDtype, FeatureCache, FeatureKey, content_hash};
    let device = default_device();
    let id = BuiltinEncoder::new((224, 308), &device).id();
    let shape = [384usize, 16, 22];
    let per: usize = shape.iter().product();
    let (n, batch) = (256usize, 16usize);
    let keys: Vec<FeatureKey> = (0..n)
        .map(|i| FeatureKey {
            content_hash: content_hash(&i.to_le_bytes()),
            flipped: i % 2 == 1,
        })
        .collect();
    let values: Vec<f32> = (0..per * batch)
        .map(|i| ((i * 7919) % 1000) as f32 / 250.0 - 2.0)
        .collect();
    for dtype in [CacheDtype::F16, CacheDtype::F32] {
        let dir = match tempfile::tempdir() {
            Ok(d) => d,
            Err(e) => {
                eprintln!("no temp dir: {e}");
                return;
            }
        };
        let cache = match FeatureCache::open(dir.path(), &id, dtype) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("cannot open cache: {e}");
                return;
            }
        };
        // Megabytes of f32 features delivered (what training consumes), not bytes on disk.
        let mb = (n * per * 4) as f64 / 1e6;
        let start = Instant::now();
        for chunk in keys.chunks(batch) {
            if let Err(e) = cache.insert(chunk, &values[..per * chunk.len()], shape) {
                eprintln!("insert failed: {e}");
                return;
            }
        }
        let write = start.elapsed().as_secs_f64();
        let start = Instant::now();
        for chunk in keys.chunks(batch) {
            if let Err(e) = cache.read_batch(chunk, &device) {
                eprintln!("read failed: {e}");
                return;
            }
        }
        let read = start.elapsed().as_secs_f64();
        println!(
            "cache {} ({n} maps of 384x16x22, batches of {batch}): write {:.0} MB/s, read_batch {:.0} MB/s \
             (MB of f32 features; {:.1} MB on disk; warm page cache)",
            dtype.as_str(),
            mb / write,
            mb / read,
            (n * per * if dtype == CacheDtype::F16 { 2 } else { 4 }) as f64 / 1e6
        );
    }
}

// ---------------------------------------------------------------------------------------------
// DINOv2-small with random weights at 224x308: the DINOv2 helper adds `bench_dinov2_small()`
// here and calls it from `main`.
// ---------------------------------------------------------------------------------------------

fn main() {
    bench_builtin();
    bench_cache();
}
