//! Rendering speed: stereo pairs per second at 320x224 (default rig, default quality) per domain,
//! rendered in parallel on all cores as `adacrop synth` does; also with PNG encoding.
//!
//! Run with `cargo xtask bench synth` (or `cargo bench -p adacrop-synth --bench synth`).
//! `SYNTH_BENCH_PAIRS` sets the pairs per domain (default 60), `SYNTH_BENCH_DOMAINS` (comma-separated)
//! restricts the domains.

use std::time::Instant;

use adacrop_geometry::Rig;
use adacrop_synth::{Domain, PoseRanges, RenderOptions, Synthesizer};
use rayon::prelude::*;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let pairs: u64 = std::env::var("SYNTH_BENCH_PAIRS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60);
    let rig = Rig::default_rig();
    println!(
        "synth bench: {} x {} stereo pairs, supersample {}, {} rayon threads, {pairs} pairs per domain",
        rig.camera.width,
        rig.camera.height,
        RenderOptions::default().supersample,
        rayon::current_num_threads()
    );
    let mut total_pairs = 0;
    let mut total_s = 0.0;
    let wanted = std::env::var("SYNTH_BENCH_DOMAINS").unwrap_or_default();
    for name in [
        "early-corn",
        "late-green-corn",
        "late-brown-corn",
        "orchard",
    ] {
        if !wanted.is_empty() && !wanted.split(',').any(|w| w == name) {
            continue;
        }
        // Each domain on the rig the demo renders it with: the orchard on its own (1 m high,
        // 15 deg tilt), whose 5 m rows the default rig's low camera does not see well.
        let domain_rig = if name == "orchard" {
            Rig::from_json_file(
                &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("../../configs/rigs/orchard.json"),
            )?
        } else {
            rig
        };
        let synth = Synthesizer::new(
            Domain::resolve(name)?,
            &domain_rig,
            RenderOptions::default(),
        )?;
        // Warm-up (page faults, thread pool).
        synth.render_frame(0, 0, &PoseRanges::default())?;
        let t = Instant::now();
        let checksum: u64 = (0..pairs)
            .into_par_iter()
            .map(|i| {
                synth.render_frame(1, i, &PoseRanges::default()).map(|f| {
                    u64::from(f.images.left.as_raw()[1000])
                        + f.images.right.map_or(0, |r| u64::from(r.as_raw()[1000]))
                })
            })
            .collect::<Result<Vec<u64>, _>>()?
            .iter()
            .sum();
        let secs = t.elapsed().as_secs_f64();
        total_pairs += pairs;
        total_s += secs;
        let t = Instant::now();
        let bytes: usize = (0..pairs.min(20))
            .into_par_iter()
            .map(|i| {
                let f = synth
                    .render_frame(2, i, &PoseRanges::default())
                    .map_err(|e| e.to_string())?;
                let mut n = 0;
                for img in std::iter::once(&f.images.left).chain(f.images.right.as_ref()) {
                    let mut buf = std::io::Cursor::new(Vec::new());
                    img.write_to(&mut buf, image::ImageFormat::Png)
                        .map_err(|e| e.to_string())?;
                    n += buf.into_inner().len();
                }
                Ok(n)
            })
            .collect::<Result<Vec<usize>, String>>()?
            .iter()
            .sum();
        let png_rate = pairs.min(20) as f64 / t.elapsed().as_secs_f64();
        println!(
            "{name:>16}: {:6.1} pairs/s rendered, {png_rate:6.1} pairs/s with PNG encoding ({:.0} KB/pair; checksum {checksum})",
            pairs as f64 / secs,
            bytes as f64 / 1024.0 / pairs.min(20) as f64,
        );
    }
    println!(
        "{:>16}: {:6.1} pairs/s rendered",
        "all domains",
        total_pairs as f64 / total_s
    );
    Ok(())
}
