//! Tests of the weight-free built-in encoder: shape, determinism, flip equivariance, orientation
//! selectivity, the vanishing-point votes and feature scale.

use adacrop_model::backend::default_device;
use adacrop_model::encoder::Encoder;
use adacrop_model::encoder::builtin::{
    BUILTIN_DIM, BUILTIN_VERSION, BuiltinEncoder, CHANNEL_GROUPS, OFF_HOG, OFF_STRUCTURE,
    OFF_VOTES, flip_rules, mirror_features,
};
use adacrop_model::preprocess::{image_to_input, preprocess_batch};
use image::{Rgb, RgbImage};

/// A synthetic under-canopy view: brown soil, green rows converging to `vp` (pixels), plus
/// a deterministic speckle so that no patch is perfectly flat.
fn rows_image(w: u32, h: u32, vp: (f32, f32), bottoms: &[f32]) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let (xf, yf) = (x as f32, y as f32);
        let speckle = (x.wrapping_mul(2654435761u32.wrapping_mul(y + 1)) >> 27) as u8;
        let mut px = Rgb([120 + speckle, 90 + speckle, 60]);
        if yf < vp.1 {
            px = Rgb([150, 170, 200]);
        } else {
            let depth = (yf - vp.1) / (h as f32 - 1.0 - vp.1);
            for &ub in bottoms {
                let u_line = vp.0 + (ub - vp.0) * depth;
                let half_width = 1.0 + 12.0 * depth;
                if (xf - u_line).abs() <= half_width {
                    px = Rgb([50 + speckle, 140 + speckle, 40]);
                }
            }
        }
        px
    })
}

fn encode(img: &RgbImage, size: (usize, usize), flipped: bool) -> Vec<f32> {
    let input = image_to_input(img, size, flipped).expect("valid image");
    BuiltinEncoder::encode_planar(&input, 1, size.0, size.1).expect("valid input")
}

#[test]
fn tensor_api_gives_the_documented_shape_id_and_is_deterministic() {
    let device = default_device();
    let enc = BuiltinEncoder::new((56, 84), &device);
    assert_eq!(enc.dim(), BUILTIN_DIM);
    let id = enc.id();
    assert_eq!(
        (id.name.as_str(), id.weights_hash.as_str()),
        ("builtin", BUILTIN_VERSION)
    );
    assert_eq!((id.input_height, id.input_width), (56, 84));
    let a = rows_image(120, 80, (60.0, 20.0), &[10.0, 110.0]);
    let b = rows_image(120, 80, (40.0, 25.0), &[-30.0, 90.0]);
    let batch = preprocess_batch(&[&a, &b], (56, 84), false, &device).expect("batch");
    let out1 = enc.encode(batch.clone()).expect("valid batch");
    assert_eq!(out1.dims(), [2, BUILTIN_DIM, 4, 6]);
    let v1: Vec<f32> = out1.into_data().try_into_vec_as::<f32>().expect("f32");
    let v2: Vec<f32> = enc
        .encode(batch)
        .expect("valid batch")
        .into_data()
        .try_into_vec_as::<f32>()
        .expect("f32");
    assert_eq!(v1, v2, "the built-in encoder is not deterministic");
    // The batch equals the images encoded one by one, and the two images differ.
    let single = encode(&b, (56, 84), false);
    let per = BUILTIN_DIM * 24;
    assert_eq!(&v1[per..], &single[..]);
    assert_ne!(&v1[..per], &v1[per..]);
    assert!(v1.iter().all(|v| v.is_finite()));
}

#[test]
fn mirrored_image_gives_mirrored_features_for_every_channel() {
    let img = rows_image(200, 130, (80.0, 35.0), &[-40.0, 30.0, 150.0, 260.0]);
    let size = (98, 140);
    let (h, w) = (size.0 / 14, size.1 / 14);
    let f = encode(&img, size, false);
    let g = encode(&img, size, true);
    let mirrored = mirror_features(&f, h, w);
    let rules = flip_rules();
    let mut worst = (0.0f32, 0usize);
    for c in 0..BUILTIN_DIM {
        for k in 0..h * w {
            let (a, b) = (g[c * h * w + k], mirrored[c * h * w + k]);
            let err = (a - b).abs() / (1.0 + a.abs());
            if err > worst.0 {
                worst = (err, c);
            }
        }
    }
    assert!(
        worst.0 < 2e-3,
        "channel {} (rule {:?}) breaks flip equivariance by {}",
        worst.1,
        rules[worst.1],
        worst.0
    );
    // And the image is not symmetric: the mirror is not the identity on these features.
    let diff: f32 = f.iter().zip(&g).map(|(a, b)| (a - b).abs()).sum();
    assert!(diff > 1.0);
}

#[test]
fn a_vertical_edge_excites_the_horizontal_gradient_bin_and_a_horizontal_edge_the_vertical_one() {
    let size = (56, 84);
    let (h, w) = (4, 6);
    // Vertical edge through the middle of token column 2 (x = 35).
    let vertical = RgbImage::from_fn(84, 56, |x, _| {
        if x < 35 {
            Rgb([40, 40, 40])
        } else {
            Rgb([200, 200, 200])
        }
    });
    let horizontal = RgbImage::from_fn(84, 56, |_, y| {
        if y < 21 {
            Rgb([40, 40, 40])
        } else {
            Rgb([200, 200, 200])
        }
    });
    let fv = encode(&vertical, size, false);
    let fh = encode(&horizontal, size, false);
    let at = |f: &[f32], c: usize, i: usize, j: usize| f[c * h * w + i * w + j];
    for i in 0..h {
        let bins: Vec<f32> = (0..8).map(|k| at(&fv, OFF_HOG + k, i, 2)).collect();
        assert!(
            bins[0] > 3.0 * bins[4].max(0.05) && bins[0] > bins[2] && bins[0] > bins[6],
            "row {i}: {bins:?}"
        );
        // Structure tensor at scale 2: coherent, gradient along u → c·cos 2θ > 0.
        assert!(at(&fv, OFF_STRUCTURE + 1, i, 2) > 1.0);
        // A token away from the edge sees no gradient.
        assert!(at(&fv, OFF_HOG, i, 5) < 0.05 * bins[0]);
    }
    for j in 0..w {
        let bins: Vec<f32> = (0..8).map(|k| at(&fh, OFF_HOG + k, 1, j)).collect();
        assert!(bins[4] > 3.0 * bins[0].max(0.05), "column {j}: {bins:?}");
        assert!(at(&fh, OFF_STRUCTURE + 1, 1, j) < -1.0);
    }
}

#[test]
fn convergence_votes_peak_at_the_vanishing_point() {
    let size = (224, 308);
    let (h, w) = (16, 22);
    for (vp, bottoms) in [
        ((154.0, 56.0), vec![-60.0, 60.0, 250.0, 370.0]),
        ((100.0, 70.0), vec![-150.0, 20.0, 200.0, 330.0]),
    ] {
        let img = rows_image(308, 224, vp, &bottoms);
        let f = encode(&img, size, false);
        // ExG line-intersection density, 3x3 smoothed: channel OFF_VOTES + 5.
        let c = OFF_VOTES + 5;
        let plane = &f[c * h * w..(c + 1) * h * w];
        let (best, _) =
            plane.iter().enumerate().fold(
                (0, f32::MIN),
                |(bi, bv), (i, &v)| if v > bv { (i, v) } else { (bi, bv) },
            );
        let (bi, bj) = ((best / w) as f32 + 0.5, (best % w) as f32 + 0.5);
        let (ti, tj) = (vp.1 / 14.0, vp.0 / 14.0);
        assert!(
            (bi - ti).abs() <= 2.0 && (bj - tj).abs() <= 2.0,
            "vote peak at token ({bi}, {bj}), vanishing point at ({ti}, {tj})"
        );
    }
}

#[test]
fn features_are_roughly_unit_scale_per_group() {
    let img = rows_image(320, 224, (150.0, 60.0), &[-50.0, 70.0, 240.0, 380.0]);
    let f = encode(&img, (224, 308), false);
    let plane = 16 * 22;
    for g in CHANNEL_GROUPS {
        let vals = &f[g.offset * plane..(g.offset + g.len) * plane];
        let rms = (vals.iter().map(|v| v * v).sum::<f32>() / vals.len() as f32).sqrt();
        assert!(rms > 0.05 && rms < 5.0, "group {} has rms {rms}", g.name);
    }
}
