//! Diagnostic of the built-in encoder on a labelled dataset: how well its vote channels alone
//! locate the labelled vanishing point (`peaks`), or the vote planes of the first frame as text
//! (`dump`).
//!
//! `cargo run --release -p adacrop-model --example builtin_probe -- DATA_DIR [peaks|dump]`

use std::path::{Path, PathBuf};

use adacrop_data::Dataset;
use adacrop_model::encoder::PATCH;
use adacrop_model::encoder::builtin::{BuiltinEncoder, OFF_VOTES};
use adacrop_model::preprocess::image_to_input;

/// Encoder input size (the built-in encoder's default).
const INPUT: (usize, usize) = (224, 308);
/// The token grid of [`INPUT`].
const GRID: (usize, usize) = (INPUT.0 / PATCH, INPUT.1 / PATCH);

type Res<T> = Result<T, Box<dyn std::error::Error>>;

fn main() -> Res<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: builtin_probe DATA_DIR [peaks|dump]";
    let dir = PathBuf::from(args.first().ok_or(usage)?);
    let ds = Dataset::read(&dir)?;
    match args.get(1).map_or("peaks", String::as_str) {
        "peaks" => vote_peaks(&dir, &ds),
        "dump" => dump_first_frame(&dir, &ds),
        other => Err(format!("unknown probe `{other}`; {usage}").into()),
    }
}

/// The built-in features of one image, planar `[channel][row][column]` over [`GRID`].
fn features(dir: &Path, image: &str) -> Res<Vec<f32>> {
    let img = adacrop_data::read_rgb(&dir.join(image))?;
    let input = image_to_input(&img, INPUT, false)?;
    Ok(BuiltinEncoder::encode_planar(&input, 1, INPUT.0, INPUT.1)?)
}

/// Per vote channel, the L1 distance (px) from the channel's strongest token to the labelled
/// vanishing point of each left image, summarised as mean and median.
fn vote_peaks(dir: &Path, ds: &Dataset) -> Res<()> {
    let (h, w) = GRID;
    let channels = [
        OFF_VOTES + 4,
        OFF_VOTES + 5,
        OFF_VOTES + 6,
        OFF_VOTES + 7,
        OFF_VOTES + 8,
        OFF_VOTES + 13,
    ];
    let sx = f64::from(ds.rig.camera.width) / INPUT.1 as f64;
    let sy = f64::from(ds.rig.camera.height) / INPUT.0 as f64;
    let mut errs = vec![Vec::new(); channels.len()];
    for f in &ds.frames {
        let Some(kp) = f.keypoints else { continue };
        let feats = features(dir, &f.left)?;
        let vp = kp.left.vanishing_point;
        for (k, c) in channels.into_iter().enumerate() {
            let plane = &feats[c * h * w..(c + 1) * h * w];
            let best = plane
                .iter()
                .enumerate()
                .fold((0, f32::MIN), |a, (i, &v)| if v > a.1 { (i, v) } else { a })
                .0;
            let (u, v) = (
                ((best % w) as f64 + 0.5) * PATCH as f64 * sx,
                ((best / w) as f64 + 0.5) * PATCH as f64 * sy,
            );
            errs[k].push((u - vp[0]).abs() + (v - vp[1]).abs());
        }
    }
    for (k, e) in errs.iter_mut().enumerate() {
        if e.is_empty() {
            println!("channel {k}: no labelled frame");
            continue;
        }
        e.sort_by(f64::total_cmp);
        println!(
            "channel {k}: mean L1 {:.1} px, median {:.1} over {}",
            e.iter().sum::<f64>() / e.len() as f64,
            e[e.len() / 2],
            e.len()
        );
    }
    Ok(())
}

/// The labelled vanishing point of the first frame and five of its vote planes, x10 per token.
fn dump_first_frame(dir: &Path, ds: &Dataset) -> Res<()> {
    let (h, w) = GRID;
    let f = ds.frames.first().ok_or("the dataset has no frame")?;
    let feats = features(dir, &f.left)?;
    println!("{:?}", f.keypoints.map(|k| k.left.vanishing_point));
    for c in [
        OFF_VOTES + 2,
        OFF_VOTES + 3,
        OFF_VOTES + 5,
        OFF_VOTES,
        OFF_VOTES + 1,
    ] {
        println!("channel {c}");
        for i in 0..h {
            let row: Vec<String> = (0..w)
                .map(|j| format!("{:3.0}", 10.0 * feats[c * h * w + i * w + j]))
                .collect();
            println!("{}", row.join(""));
        }
    }
    Ok(())
}
