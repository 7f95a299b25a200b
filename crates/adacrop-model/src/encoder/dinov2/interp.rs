//! Bicubic resampling of the DINOv2 position-embedding grid, written to match PyTorch's
//! `F.interpolate(mode="bicubic", align_corners=False)` with and without `antialias=True`.
//!
//! The grid is tiny (37x37 tokens for the real checkpoints), so this runs in plain Rust once per
//! input size. burn's own bicubic interpolation is not used: it has no antialiased mode (which
//! HF's `Dinov2WithRegistersModel` uses) and no scale-factor offset (the original torch-hub code's
//! `interpolate_offset`), and the reference's border handling has to be reproduced exactly.
//!
//! - Plain mode (`antialias = false`): Keys' cubic convolution with `a = -0.75`; output sample
//!   `i` reads source coordinate `(i + 0.5) * scale - 0.5` (not clamped), taps
//!   `floor(x) - 1 ..= floor(x) + 2` with indices clamped to the border (replicate padding).
//! - Antialiased mode: PIL-style separable filter, cubic with `a = -0.5`, support stretched by
//!   `scale` when shrinking, window clipped to the grid and weights renormalised to sum to one.
//!
//! Here `scale = in / (out + offset)`: with `offset = 0` this is `F.interpolate(size=out)`, with
//! `offset > 0` it is `F.interpolate(scale_factor=(out + offset) / in)` as the original DINOv2
//! code did (`interpolate_offset = 0.1`).

use serde::{Deserialize, Serialize};

/// How the position embeddings are resampled to a new token grid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PosEmbedInterpolation {
    /// PyTorch's `antialias=True` (HF `Dinov2WithRegistersModel`; original code for `-reg`).
    pub antialias: bool,
    /// Added to the output size when forming the scale factor (original DINOv2 code: 0.1 for the
    /// plain models; HF transformers: 0).
    pub offset: f64,
}

/// One output sample of a 1-D resampling: `(source index, weight)` pairs.
pub(crate) type Taps = Vec<(usize, f64)>;

fn cubic_near(x: f64, a: f64) -> f64 {
    ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
}

fn cubic_far(x: f64, a: f64) -> f64 {
    ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
}

fn cubic_aa(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        cubic_near(x, A)
    } else if x < 2.0 {
        cubic_far(x, A)
    } else {
        0.0
    }
}

/// Resampling taps for `in_len -> out_len` samples (both > 0).
pub(crate) fn taps_1d(in_len: usize, out_len: usize, mode: PosEmbedInterpolation) -> Vec<Taps> {
    let scale = in_len as f64 / (out_len as f64 + mode.offset);
    let last = in_len as i64 - 1;
    (0..out_len)
        .map(|i| {
            if mode.antialias {
                let support = if scale >= 1.0 { 2.0 * scale } else { 2.0 };
                let inv = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
                let center = scale * (i as f64 + 0.5);
                // PyTorch casts with truncation toward zero, then clips to the grid.
                let lo = ((center - support + 0.5) as i64).max(0);
                let hi = ((center + support + 0.5) as i64).min(in_len as i64);
                let mut taps: Taps = (lo..hi)
                    .map(|j| (j as usize, cubic_aa((j as f64 - center + 0.5) * inv)))
                    .collect();
                let total: f64 = taps.iter().map(|t| t.1).sum();
                if total != 0.0 {
                    taps.iter_mut().for_each(|t| t.1 /= total);
                }
                taps
            } else {
                const A: f64 = -0.75;
                let src = scale * (i as f64 + 0.5) - 0.5;
                let floor = src.floor();
                let t = src - floor;
                let weights = [
                    cubic_far(t + 1.0, A),
                    cubic_near(t, A),
                    cubic_near(1.0 - t, A),
                    cubic_far(2.0 - t, A),
                ];
                let base = floor as i64 - 1;
                weights
                    .iter()
                    .enumerate()
                    .map(|(k, &w)| ((base + k as i64).clamp(0, last) as usize, w))
                    .collect()
            }
        })
        .collect()
}

/// Resample a `[in_h, in_w, dim]` row-major grid to `[out_h, out_w, dim]`.
///
/// Separable: rows first, then columns; accumulation in f64.
pub(crate) fn resample_grid(
    grid: &[f32],
    (in_h, in_w): (usize, usize),
    dim: usize,
    (out_h, out_w): (usize, usize),
    mode: PosEmbedInterpolation,
) -> Vec<f32> {
    debug_assert_eq!(grid.len(), in_h * in_w * dim);
    let rows = taps_1d(in_h, out_h, mode);
    let cols = taps_1d(in_w, out_w, mode);
    // Vertical pass: [out_h, in_w, dim].
    let mut mid = vec![0f64; out_h * in_w * dim];
    for (y, taps) in rows.iter().enumerate() {
        for &(src, wt) in taps {
            for x in 0..in_w {
                let from = &grid[(src * in_w + x) * dim..][..dim];
                let to = &mut mid[(y * in_w + x) * dim..][..dim];
                to.iter_mut()
                    .zip(from)
                    .for_each(|(o, &v)| *o += wt * f64::from(v));
            }
        }
    }
    // Horizontal pass: [out_h, out_w, dim].
    let mut out = vec![0f32; out_h * out_w * dim];
    let mut acc = vec![0f64; dim];
    for y in 0..out_h {
        for (x, taps) in cols.iter().enumerate() {
            acc.iter_mut().for_each(|a| *a = 0.0);
            for &(src, wt) in taps {
                let from = &mid[(y * in_w + src) * dim..][..dim];
                acc.iter_mut().zip(from).for_each(|(a, &v)| *a += wt * v);
            }
            let to = &mut out[(y * out_w + x) * dim..][..dim];
            to.iter_mut().zip(&acc).for_each(|(o, &a)| *o = a as f32);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    const PLAIN: PosEmbedInterpolation = PosEmbedInterpolation {
        antialias: false,
        offset: 0.0,
    };
    const AA: PosEmbedInterpolation = PosEmbedInterpolation {
        antialias: true,
        offset: 0.0,
    };

    #[test]
    fn same_size_is_identity_in_both_modes() {
        for mode in [PLAIN, AA] {
            for (i, taps) in taps_1d(5, 5, mode).iter().enumerate() {
                let w: f64 = taps.iter().filter(|t| t.0 == i).map(|t| t.1).sum();
                let rest: f64 = taps.iter().filter(|t| t.0 != i).map(|t| t.1.abs()).sum();
                assert_relative_eq!(w, 1.0, epsilon = 1e-12);
                assert_relative_eq!(rest, 0.0, epsilon = 1e-12);
            }
        }
    }

    #[test]
    fn weights_sum_to_one_and_constant_grid_is_preserved() {
        for mode in [
            PLAIN,
            AA,
            PosEmbedInterpolation {
                antialias: false,
                offset: 0.1,
            },
        ] {
            for (inn, out) in [(4, 3), (4, 7), (37, 16), (37, 22), (37, 60)] {
                for taps in taps_1d(inn, out, mode) {
                    let sum: f64 = taps.iter().map(|t| t.1).sum();
                    assert_relative_eq!(sum, 1.0, epsilon = 1e-9);
                }
            }
            let grid = vec![0.25f32; 4 * 4 * 2];
            let out = resample_grid(&grid, (4, 4), 2, (3, 6), mode);
            assert_eq!(out.len(), 3 * 6 * 2);
            out.iter()
                .for_each(|&v| assert_relative_eq!(v, 0.25, epsilon = 1e-6));
        }
    }

    #[test]
    fn plain_upsampling_by_two_has_keys_weights() {
        // in 2 -> out 4: output 1 reads source 0.25: taps at -1, 0, 1, 2 (clamped).
        let taps = &taps_1d(2, 4, PLAIN)[1];
        let expected = [
            cubic_far(1.25, -0.75),
            cubic_near(0.25, -0.75),
            cubic_near(0.75, -0.75),
            cubic_far(1.75, -0.75),
        ];
        let idx: Vec<usize> = taps.iter().map(|t| t.0).collect();
        assert_eq!(idx, vec![0, 0, 1, 1]);
        for (t, e) in taps.iter().zip(expected) {
            assert_relative_eq!(t.1, e, epsilon = 1e-12);
        }
    }

    #[test]
    fn antialiased_shrinking_widens_the_window() {
        // 37 -> 16: scale 2.3125, support 4.625: about 9-10 taps per output, plain has 4.
        let aa = taps_1d(37, 16, AA);
        assert!(aa[8].len() >= 9, "{:?}", aa[8]);
        assert_eq!(taps_1d(37, 16, PLAIN)[8].len(), 4);
    }

    #[test]
    fn rows_and_columns_are_not_swapped() {
        // A grid that varies along rows only stays constant along each output row.
        let (h, w) = (4, 4);
        let grid: Vec<f32> = (0..h * w).map(|i| (i / w) as f32).collect();
        let out = resample_grid(&grid, (h, w), 1, (3, 5), PLAIN);
        for y in 0..3 {
            let row = &out[y * 5..(y + 1) * 5];
            row.iter()
                .for_each(|&v| assert_relative_eq!(v, row[0], epsilon = 1e-6));
        }
        assert!(out[0] < out[2 * 5], "{out:?}");
    }
}
