//! Diagnostic (ignored; needs a dataset): how well the vote channels alone locate the labelled
//! vanishing point. Run with
//! `ADACROP_PROBE_DATA=DIR cargo test --release -p adacrop-model --test builtin_probe -- --ignored --nocapture`.

use adacrop_data::Dataset;
use adacrop_model::encoder::builtin::{BuiltinEncoder, OFF_VOTES};
use adacrop_model::preprocess::image_to_input;

#[test]
#[ignore]
fn probe_vote_peaks() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::path::PathBuf::from(std::env::var("ADACROP_PROBE_DATA")?);
    let ds = Dataset::read(&dir)?;
    let (h, w) = (16usize, 22usize);
    let mut errs = vec![Vec::new(); 6];
    for f in &ds.frames {
        let Some(kp) = f.keypoints else { continue };
        let img = adacrop_data::read_rgb(&dir.join(&f.left))?;
        let input = image_to_input(&img, (224, 308), false)?;
        let feats = BuiltinEncoder::encode_planar(&input, 1, 224, 308);
        let vp = kp.left.vanishing_point;
        for (k, c) in [
            OFF_VOTES + 4,
            OFF_VOTES + 5,
            OFF_VOTES + 6,
            OFF_VOTES + 7,
            OFF_VOTES + 8,
            OFF_VOTES + 13,
        ]
        .into_iter()
        .enumerate()
        {
            let plane = &feats[c * h * w..(c + 1) * h * w];
            let best = plane
                .iter()
                .enumerate()
                .fold((0, f32::MIN), |a, (i, &v)| if v > a.1 { (i, v) } else { a })
                .0;
            let sx = f64::from(ds.rig.camera.width) / 308.0;
            let sy = f64::from(ds.rig.camera.height) / 224.0;
            let (u, v) = (
                ((best % w) as f64 + 0.5) * 14.0 * sx,
                ((best / w) as f64 + 0.5) * 14.0 * sy,
            );
            errs[k].push((u - vp[0]).abs() + (v - vp[1]).abs());
        }
    }
    for (k, e) in errs.iter().enumerate() {
        let mut s = e.clone();
        s.sort_by(|a, b| a.total_cmp(b));
        println!(
            "channel {k}: mean L1 {:.1} px, median {:.1} over {}",
            s.iter().sum::<f64>() / s.len() as f64,
            s[s.len() / 2],
            s.len()
        );
    }
    Ok(())
}

#[test]
#[ignore]
fn probe_dump_frame() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::path::PathBuf::from(std::env::var("ADACROP_PROBE_DATA")?);
    let ds = Dataset::read(&dir)?;
    let (h, w) = (16usize, 22usize);
    let f = &ds.frames[0];
    let img = adacrop_data::read_rgb(&dir.join(&f.left))?;
    let input = image_to_input(&img, (224, 308), false)?;
    let feats = BuiltinEncoder::encode_planar(&input, 1, 224, 308);
    println!("{:?}", f.keypoints.map(|k| k.left.vanishing_point));
    for c in [
        OFF_VOTES + 2,
        OFF_VOTES + 3,
        OFF_VOTES + 5,
        OFF_VOTES + 0,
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
