//! Render a few stereo pairs of each named domain side by side into one PNG per domain (a quick look).
//!
//! `cargo run --release -p adacrop-synth --example preview -- OUT_DIR [domain ...]`

use adacrop_geometry::Rig;
use adacrop_synth::{Domain, PoseRanges, RenderOptions, Synthesizer};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = std::path::PathBuf::from(args.first().map_or("preview", String::as_str));
    std::fs::create_dir_all(&out)?;
    let names: Vec<String> = if args.len() > 1 {
        args[1..].to_vec()
    } else {
        [
            "early-corn",
            "late-green-corn",
            "late-brown-corn",
            "orchard",
            "debug-markers",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let rig = Rig::default_rig();
    for name in names {
        let synth = Synthesizer::new(Domain::resolve(&name)?, &rig, RenderOptions::default())?;
        let (w, h) = (rig.camera.width, rig.camera.height);
        let n = 3;
        let mut sheet = image::RgbImage::new(2 * w, n * h);
        for i in 0..n {
            let f = synth.render_frame(7, u64::from(i), &PoseRanges::default())?;
            image::imageops::replace(&mut sheet, &f.images.left, 0, i64::from(i * h));
            if let Some(r) = &f.images.right {
                image::imageops::replace(&mut sheet, r, i64::from(w), i64::from(i * h));
            }
        }
        sheet.save(out.join(format!("{name}.png")))?;
    }
    Ok(())
}
