//! The decoder's up-sampled convolution, `conv3x3(up2(x), W)`, computed at the input's
//! resolution: a quarter of the multiply-adds of convolving the up-sampled batch.
//!
//! **The identity.** Write the 3x3 convolution as a sum over its nine taps `k = (a, b)`:
//! `conv3x3(u, W) = sum_k S_k (W_k u)`, where `W_k = W[:, :, a, b]` (`Cout x Cin`) mixes the
//! channels at every pixel and `S_k` shifts the image by the tap, `(S_k v)[y, x] =
//! v[y + a - 1, x + b - 1]` (zero outside it). Channel mixing commutes with any operator that
//! acts on each channel's pixels alike, the bilinear x2 up-sampling `U` included, so
//!
//! `conv3x3(U x, W) = sum_k S_k U (W_k x)`.
//!
//! The right side multiplies at the input's `h x w` pixels: one GEMM `Z = X [W_0 .. W_8]`,
//! `[N h w, Cin] x [Cin, 9 Cout]`, then a cheap pass ([`spread`]) that up-samples each tap's
//! `Cout` channels and adds them shifted into the `[2h, 2w]` output. The left side — what
//! PyTorch's `Upsample` + `Conv2d` and this crate's direct kernels compute — multiplies at the
//! `2h x 2w` output pixels, four times as many. Both gradients follow from the same
//! factorisation, with `dZ_k = U^T S_k^T dY` ([`spread_adjoint`]):
//!
//! - weight gradient `dW_k = dZ_k^T X`, one GEMM `[Cin, N h w] x [N h w, 9 Cout]`;
//! - input gradient `dX = sum_k dZ_k W_k`, one GEMM `[N h w, 9 Cout] x [9 Cout, Cin]`.
//!
//! Each is again a quarter of the multiply-adds at the output's resolution. The results equal
//! the direct kernels' to float rounding (a different summation order); the tests compare all
//! three products with the definition.
//!
//! **The spreading pass** is separable. With the up-sampling's two taps per output row
//! (`taps2`), first along `y`, for each column tap `b`:
//! `V[y, j, b] = sum_a [0 <= y + a - 1 < 2h] (U_h Z_{a,b})[y + a - 1, j]`, then along `x`:
//! `Y[y, x] = sum_b [0 <= x + b - 1 < 2w] (U_w V_b)[y, x + b - 1]`; about 15 multiply-adds per
//! output value, against `9 Cin` in the GEMM it replaces. [`spread_adjoint`] runs the two
//! passes' transposes in reverse order.
//!
//! **Layout.** `X` and `Z` are channels-last, `[N h w, C]` row-major (pixel-major, `Z`'s nine
//! taps of `Cout` channels adjacent per pixel). Inputs and outputs of the op are `[N, C, H, W]`;
//! the copies between the two are block transposes.

use super::kernels::{Mat, matmul, transpose_init};
use super::pool;
use rayon::prelude::*;

/// A batch `[n, c, h, w]` channels-last, `[n h w, c]` row-major: the up-sampled convolution's
/// GEMM operand, kept by the forward for the weight gradient. Its buffer comes from and goes
/// back to the [`pool`].
#[derive(Debug)]
pub(crate) struct ChannelsLast {
    data: pool::Pooled,
    n: usize,
    c: usize,
    h: usize,
    w: usize,
}

impl ChannelsLast {
    /// Copies `x` (`[n, c, h, w]`, contiguous).
    pub(crate) fn from_nchw(x: &[f32], n: usize, c: usize, h: usize, w: usize) -> Self {
        assert_eq!(x.len(), n * c * h * w, "input length and shape disagree");
        Self {
            data: pool::Pooled(nchw_to_nhwc(x, n, c, h * w)),
            n,
            c,
            h,
            w,
        }
    }

    /// `[n h w, c]` as a GEMM operand.
    fn mat(&self) -> Mat<'_> {
        Mat {
            data: &self.data,
            row_stride: self.c,
            col_stride: 1,
        }
    }

    fn pixels(&self) -> usize {
        self.n * self.h * self.w
    }
}

/// `[n, c, p]` -> `[n, p, c]` (per image, `c x p` transposed), in a buffer from the [`pool`].
fn nchw_to_nhwc(x: &[f32], n: usize, c: usize, p: usize) -> Vec<f32> {
    let mut out = pool::take(n * c * p);
    if c * p > 0 {
        out.par_chunks_mut(c * p)
            .zip(x.par_chunks(c * p))
            .for_each(|(dst, src)| transpose_init(src, p, dst, c, c, p));
    }
    out
}

/// `[n, p, c]` -> `[n, c, p]`, a fresh vector (the op's output tensor).
fn nhwc_to_nchw(x: &[f32], n: usize, c: usize, p: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; n * c * p];
    if c * p > 0 {
        out.par_chunks_mut(c * p)
            .zip(x.par_chunks(c * p))
            .for_each(|(dst, src)| transpose_init(src, c, dst, p, p, c));
    }
    out
}

/// The nine taps side by side: `[cin, 9 cout]` row-major, element `(ci, k cout + co)` =
/// `weight[co, ci, a, b]` with `k = 3a + b` (`weight` is `[cout, cin, 3, 3]`).
fn stacked_taps(weight: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    assert_eq!(
        weight.len(),
        cout * cin * 9,
        "weight length and shape disagree"
    );
    let mut out = vec![0.0f32; weight.len()];
    for co in 0..cout {
        for ci in 0..cin {
            for k in 0..9 {
                out[ci * 9 * cout + k * cout + co] = weight[(co * cin + ci) * 9 + k];
            }
        }
    }
    out
}

/// The two input indices of each of the `2 len` outputs of a bilinear x2 up-sampling along one
/// axis, `(near, far)` with weights 3/4 and 1/4 (half-pixel centres, PyTorch
/// `align_corners=False`: output `o` samples input coordinate `o / 2 - 1/4`, clamped to the
/// image, so `out[2i] = 3/4 x[i] + 1/4 x[max(i - 1, 0)]` and
/// `out[2i + 1] = 3/4 x[i] + 1/4 x[min(i + 1, len - 1)]`).
fn taps2(len: usize) -> Vec<(usize, usize)> {
    (0..2 * len)
        .map(|o| {
            let i = o / 2;
            let far = if o % 2 == 0 {
                i.saturating_sub(1)
            } else {
                (i + 1).min(len - 1)
            };
            (i, far)
        })
        .collect()
}

/// Whether `v + d` (a tap's offset `d` in -1..=1) lies in `0..len`, and then that index.
fn shifted(v: usize, d: usize, len: usize) -> Option<usize> {
    (v + d).checked_sub(1).filter(|&s| s < len)
}

/// Adds `wt * src` into `dst`, element-wise.
fn axpy(dst: &mut [f32], wt: f32, src: &[f32]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d += wt * s;
    }
}

/// The spreading pass of one image (module documentation): `z` `[h w, 9, c]` (the GEMM's
/// output) -> `out` `[2h 2w, c]`, the up-sampled, shifted sum of the taps; `v` is scratch of
/// `2h w 3 c` floats (any contents; `out`'s are overwritten).
fn spread(z: &[f32], h: usize, w: usize, c: usize, v: &mut [f32], out: &mut [f32]) {
    let (rows, cols) = (taps2(h), taps2(w));
    let (h2, w2) = (2 * h, 2 * w);
    v.fill(0.0);
    for y in 0..h2 {
        for a in 0..3 {
            let Some(ys) = shifted(y, a, h2) else {
                continue;
            };
            let (i0, i1) = rows[ys];
            for j in 0..w {
                let dst = &mut v[(y * w + j) * 3 * c..][..3 * c];
                // Taps (a, 0..3) of pixels (i0, j) and (i1, j): 3 c adjacent floats each.
                axpy(dst, 0.75, &z[((i0 * w + j) * 9 + 3 * a) * c..][..3 * c]);
                axpy(dst, 0.25, &z[((i1 * w + j) * 9 + 3 * a) * c..][..3 * c]);
            }
        }
    }
    out.fill(0.0);
    for y in 0..h2 {
        for x in 0..w2 {
            let dst = &mut out[(y * w2 + x) * c..][..c];
            for b in 0..3 {
                let Some(xs) = shifted(x, b, w2) else {
                    continue;
                };
                let (j0, j1) = cols[xs];
                axpy(dst, 0.75, &v[((y * w + j0) * 3 + b) * c..][..c]);
                axpy(dst, 0.25, &v[((y * w + j1) * 3 + b) * c..][..c]);
            }
        }
    }
}

/// The transpose of [`spread`] for one image: `dout` `[2h 2w, c]` -> `dz` `[h w, 9, c]`; `v`
/// is scratch of `2h w 3 c` floats (any contents; `dz`'s are overwritten).
fn spread_adjoint(dout: &[f32], h: usize, w: usize, c: usize, v: &mut [f32], dz: &mut [f32]) {
    let (rows, cols) = (taps2(h), taps2(w));
    let (h2, w2) = (2 * h, 2 * w);
    v.fill(0.0);
    for y in 0..h2 {
        for x in 0..w2 {
            let src = &dout[(y * w2 + x) * c..][..c];
            for b in 0..3 {
                let Some(xs) = shifted(x, b, w2) else {
                    continue;
                };
                let (j0, j1) = cols[xs];
                axpy(&mut v[((y * w + j0) * 3 + b) * c..][..c], 0.75, src);
                axpy(&mut v[((y * w + j1) * 3 + b) * c..][..c], 0.25, src);
            }
        }
    }
    dz.fill(0.0);
    for y in 0..h2 {
        for a in 0..3 {
            let Some(ys) = shifted(y, a, h2) else {
                continue;
            };
            let (i0, i1) = rows[ys];
            for j in 0..w {
                let src = &v[(y * w + j) * 3 * c..][..3 * c];
                axpy(
                    &mut dz[((i0 * w + j) * 9 + 3 * a) * c..][..3 * c],
                    0.75,
                    src,
                );
                axpy(
                    &mut dz[((i1 * w + j) * 9 + 3 * a) * c..][..3 * c],
                    0.25,
                    src,
                );
            }
        }
    }
}

/// The forward `conv3x3(up2(x), weight)` -> `[n, cout, 2h, 2w]` (`weight` `[cout, cin, 3, 3]`).
pub(crate) fn forward(x: &ChannelsLast, weight: &[f32], cout: usize) -> Vec<f32> {
    let (n, cin, h, w) = (x.n, x.c, x.h, x.w);
    let taps = stacked_taps(weight, cout, cin);
    let k9 = 9 * cout;
    let mut z = pool::take(x.pixels() * k9);
    matmul(
        x.pixels(),
        k9,
        cin,
        x.mat(),
        Mat {
            data: &taps,
            row_stride: k9,
            col_stride: 1,
        },
        &mut z,
        false,
    );
    let (image_in, image_out) = (h * w * k9, 4 * h * w * cout);
    let mut y = pool::take(n * image_out);
    y.par_chunks_mut(image_out)
        .zip(z.par_chunks(image_in))
        .for_each(|(out, z)| {
            let mut v = pool::take(6 * h * w * cout);
            spread(z, h, w, cout, &mut v, out);
            pool::give(v);
        });
    pool::give(z);
    let out = nhwc_to_nchw(&y, n, cout, 4 * h * w);
    pool::give(y);
    out
}

/// `(dX, dW)` of the forward for the output gradient `grad` (`[n, cout, 2h, 2w]`): `dX`
/// `[n, cin, h, w]` when `input` (needs `weight`), `dW` `[cout, cin, 3, 3]` when `x` is given
/// (the forward's operand).
pub(crate) fn grads(
    x: Option<&ChannelsLast>,
    weight: &[f32],
    grad: &[f32],
    [n, cin, h, w]: [usize; 4],
    input: bool,
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    let cout = weight.len() / (9 * cin);
    assert_eq!(
        weight.len(),
        9 * cin * cout,
        "weight length and shape disagree"
    );
    let k9 = 9 * cout;
    let (p_in, p_out) = (h * w, 4 * h * w);
    assert_eq!(
        grad.len(),
        n * cout * p_out,
        "gradient length and shape disagree"
    );
    if !input && x.is_none() {
        return (None, None);
    }
    let g = nchw_to_nhwc(grad, n, cout, p_out);
    let mut dz = pool::take(n * p_in * k9);
    dz.par_chunks_mut(p_in * k9)
        .zip(g.par_chunks(p_out * cout))
        .for_each(|(dz, g)| {
            let mut v = pool::take(6 * h * w * cout);
            spread_adjoint(g, h, w, cout, &mut v, dz);
            pool::give(v);
        });
    pool::give(g);
    let pixels = n * p_in;
    let dz_mat = Mat {
        data: &dz,
        row_stride: k9,
        col_stride: 1,
    };
    let dx = input.then(|| {
        let taps = stacked_taps(weight, cout, cin);
        let mut dx = pool::take(pixels * cin);
        // dX = dZ T^T with T = [W_0 .. W_8] ([cin, 9 cout]): T^T's element (k, ci) = T[ci, k].
        matmul(
            pixels,
            cin,
            k9,
            dz_mat,
            Mat {
                data: &taps,
                row_stride: 1,
                col_stride: k9,
            },
            &mut dx,
            false,
        );
        let out = nhwc_to_nchw(&dx, n, cin, p_in);
        pool::give(dx);
        out
    });
    let dw = x.map(|x| {
        assert_eq!(
            (x.n, x.c, x.h, x.w),
            (n, cin, h, w),
            "saved input and gradient disagree"
        );
        // [cin, 9 cout] = X^T dZ: X^T's element (ci, q) = X[q, ci].
        let mut s = vec![0.0f32; cin * k9];
        matmul(
            cin,
            k9,
            pixels,
            Mat {
                data: &x.data,
                row_stride: 1,
                col_stride: cin,
            },
            dz_mat,
            &mut s,
            false,
        );
        let mut out = vec![0.0f32; cout * cin * 9];
        for ci in 0..cin {
            for k in 0..9 {
                for co in 0..cout {
                    out[(co * cin + ci) * 9 + k] = s[ci * k9 + k * cout + co];
                }
            }
        }
        out
    });
    pool::give(dz);
    (dx, dw)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::kernels::tests::fill;

    /// The forward, the input gradient and the weight gradient for output gradient `g`.
    fn products(
        x: &[f32],
        weight: &[f32],
        g: &[f32],
        shape @ [n, c, h, w]: [usize; 4],
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let xs = ChannelsLast::from_nchw(x, n, c, h, w);
        let y = forward(&xs, weight, COUT);
        let (dx, dw) = grads(Some(&xs), weight, g, shape, true);
        (y, dx.expect("input gradient"), dw.expect("weight gradient"))
    }

    /// `f` on a thread pool of `threads` threads.
    fn with_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("thread pool")
            .install(f)
    }

    /// Bilinear x2 (half-pixel centres, clamped) by its definition, in f64: `[n, c, 2h, 2w]`.
    fn upsample(x: &[f32], [n, c, h, w]: [usize; 4]) -> Vec<f64> {
        let coord = |o: usize, len: usize| {
            let s = ((o as f64 + 0.5) / 2.0 - 0.5).max(0.0);
            let i0 = (s.floor() as usize).min(len - 1);
            (i0, (i0 + 1).min(len - 1), s - i0 as f64)
        };
        let mut out = vec![0.0f64; n * c * 4 * h * w];
        for p in 0..n * c {
            for yo in 0..2 * h {
                let (y0, y1, fy) = coord(yo, h);
                for xo in 0..2 * w {
                    let (x0, x1, fx) = coord(xo, w);
                    let v = |y: usize, xx: usize| f64::from(x[(p * h + y) * w + xx]);
                    out[(p * 2 * h + yo) * 2 * w + xo] = (1.0 - fy)
                        * ((1.0 - fx) * v(y0, x0) + fx * v(y0, x1))
                        + fy * ((1.0 - fx) * v(y1, x0) + fx * v(y1, x1));
                }
            }
        }
        out
    }

    /// `u[n, c, y, x]` with zero outside the `hh x ww` image.
    fn at(
        u: &[f64],
        c: usize,
        hh: usize,
        ww: usize,
        (ni, ci): (usize, usize),
        y: i64,
        x: i64,
    ) -> f64 {
        if y < 0 || x < 0 || y >= hh as i64 || x >= ww as i64 {
            0.0
        } else {
            u[((ni * c + ci) * hh + y as usize) * ww + x as usize]
        }
    }

    /// The convolution of the explicit up-sampling, by the definition, in f64.
    fn direct(x: &[f32], shape: [usize; 4], weight: &[f32], cout: usize) -> Vec<f64> {
        let [n, cin, h, w] = shape;
        let (hh, ww) = (2 * h, 2 * w);
        let u = upsample(x, shape);
        let mut out = vec![0.0f64; n * cout * hh * ww];
        for ni in 0..n {
            for co in 0..cout {
                for y in 0..hh {
                    for xx in 0..ww {
                        let mut acc = 0.0;
                        for ci in 0..cin {
                            for a in 0..3 {
                                for b in 0..3 {
                                    acc += f64::from(weight[((co * cin + ci) * 3 + a) * 3 + b])
                                        * at(
                                            &u,
                                            cin,
                                            hh,
                                            ww,
                                            (ni, ci),
                                            y as i64 + a as i64 - 1,
                                            xx as i64 + b as i64 - 1,
                                        );
                                }
                            }
                        }
                        out[((ni * cout + co) * hh + y) * ww + xx] = acc;
                    }
                }
            }
        }
        out
    }

    fn assert_close(a: &[f32], b: &[f64], tol: f64) {
        assert_eq!(a.len(), b.len());
        let worst = a
            .iter()
            .zip(b)
            .map(|(&x, &y)| (f64::from(x) - y).abs())
            .fold(0.0f64, f64::max);
        assert!(worst <= tol, "max |diff| {worst} > {tol}");
    }

    /// Non-square, a batch, 1-pixel-wide and -high images (clamped up-sampling on both sides
    /// of one pixel), channel counts that are not SIMD multiples.
    const SHAPES: [[usize; 4]; 3] = [[3, 5, 4, 7], [2, 3, 1, 5], [1, 4, 3, 1]];
    const COUT: usize = 6;

    #[test]
    fn forward_is_the_convolution_of_the_upsampling() {
        for (i, shape) in SHAPES.into_iter().enumerate() {
            let [n, c, h, w] = shape;
            let x = fill(n * c * h * w, 1 + i as u64);
            let weight = fill(COUT * c * 9, 10 + i as u64);
            let ours = forward(&ChannelsLast::from_nchw(&x, n, c, h, w), &weight, COUT);
            assert_close(&ours, &direct(&x, shape, &weight, COUT), 1e-5);
        }
    }

    /// Both gradients against the definition: `dW[co, ci, k] = d/dW <conv(up(x), W), g>` and
    /// `dX = d/dx <conv(up(x), W), g>`, each by the chain rule through the explicit
    /// up-sampling (the direct forward is linear in each argument, so its derivative along a
    /// basis vector is the forward of that vector).
    #[test]
    fn gradients_match_the_definition() {
        for (i, shape) in SHAPES.into_iter().enumerate() {
            let [n, c, h, w] = shape;
            let x = fill(n * c * h * w, 20 + i as u64);
            let weight = fill(COUT * c * 9, 30 + i as u64);
            let g = fill(n * COUT * 4 * h * w, 40 + i as u64);
            let xs = ChannelsLast::from_nchw(&x, n, c, h, w);
            let (dx, dw) = grads(Some(&xs), &weight, &g, shape, true);
            let (dx, dw) = (dx.expect("input gradient"), dw.expect("weight gradient"));
            let inner =
                |y: &[f64]| -> f64 { y.iter().zip(&g).map(|(a, &b)| a * f64::from(b)).sum() };
            let dw_ref: Vec<f64> = (0..weight.len())
                .map(|e| {
                    let mut basis = vec![0.0f32; weight.len()];
                    basis[e] = 1.0;
                    inner(&direct(&x, shape, &basis, COUT))
                })
                .collect();
            let dx_ref: Vec<f64> = (0..x.len())
                .map(|e| {
                    let mut basis = vec![0.0f32; x.len()];
                    basis[e] = 1.0;
                    inner(&direct(&basis, shape, &weight, COUT))
                })
                .collect();
            assert_close(&dw, &dw_ref, 1e-4);
            assert_close(&dx, &dx_ref, 1e-4);
            // Each gradient alone is the same.
            let (dx_only, none) = grads(None, &weight, &g, shape, true);
            assert!(none.is_none());
            assert_eq!(dx_only.as_deref(), Some(&dx[..]));
            let (none, dw_only) = grads(Some(&xs), &weight, &g, shape, false);
            assert!(none.is_none());
            assert_eq!(dw_only.as_deref(), Some(&dw[..]));
        }
    }

    /// At the decoder's channel count: GEMMs large enough for the thread pool and reductions
    /// longer than one of the `gemm` crate's blocks. The forward against the definition, and
    /// both gradients by the identities of a bilinear map `f(x, W)`:
    /// `<f(x, W), g> = <x, dX> = <W, dW>` (with `g` the output gradient). The same bits with
    /// one thread and with three.
    #[test]
    fn decoder_sized_products_match_and_do_not_depend_on_threads() {
        let shape @ [n, c, h, w] = [2, 384, 16, 20];
        let x = fill(n * c * h * w, 70);
        let weight = fill(COUT * c * 9, 71);
        let g = fill(n * COUT * 4 * h * w, 72);
        let run = |threads: usize| with_threads(threads, || products(&x, &weight, &g, shape));
        let one = run(1);
        assert_eq!(one, run(3));
        let (y, dx, dw) = one;
        let reference = direct(&x, shape, &weight, COUT);
        let scale = reference.iter().fold(1.0f64, |m, v| m.max(v.abs()));
        assert_close(&y, &reference, 1e-5 * scale);
        let dot = |a: &[f32], b: &[f32]| -> f64 {
            a.iter()
                .zip(b)
                .map(|(&p, &q)| f64::from(p) * f64::from(q))
                .sum()
        };
        let fg: f64 = reference
            .iter()
            .zip(&g)
            .map(|(a, &b)| a * f64::from(b))
            .sum();
        for (name, value) in [("<x, dX>", dot(&x, &dx)), ("<W, dW>", dot(&weight, &dw))] {
            assert!(
                (value - fg).abs() <= 1e-4 * fg.abs().max(1.0),
                "{name} = {value}, <f, g> = {fg}"
            );
        }
    }

    /// <spread(z), d> = <z, spread_adjoint(d)> on random data.
    #[test]
    fn spread_adjoint_is_the_transpose() {
        let (h, w, c) = (3, 4, 5);
        let z = fill(h * w * 9 * c, 50);
        let d = fill(4 * h * w * c, 51);
        let mut v = vec![0.0f32; 6 * h * w * c];
        let mut out = vec![0.0f32; 4 * h * w * c];
        spread(&z, h, w, c, &mut v, &mut out);
        let mut dz = vec![0.0f32; z.len()];
        spread_adjoint(&d, h, w, c, &mut v, &mut dz);
        let lhs: f64 = out.iter().zip(&d).map(|(a, b)| f64::from(a * b)).sum();
        let rhs: f64 = z.iter().zip(&dz).map(|(a, b)| f64::from(a * b)).sum();
        assert!(
            (lhs - rhs).abs() < 1e-4 * lhs.abs().max(1.0),
            "{lhs} vs {rhs}"
        );
    }

    /// The same bits with one thread and with three, and on NaN-filled pool buffers.
    #[test]
    fn results_do_not_depend_on_threads_or_stale_buffers() {
        let shape @ [n, c, h, w] = [4, 7, 5, 6];
        let x = fill(n * c * h * w, 60);
        let weight = fill(COUT * c * 9, 61);
        let g = fill(n * COUT * 4 * h * w, 62);
        let run = |threads: usize| with_threads(threads, || products(&x, &weight, &g, shape));
        let one = run(1);
        assert_eq!(one, run(3));
        let pixels = n * h * w;
        pool::poison(&[pixels * c, pixels * 9 * COUT, 4 * pixels * COUT, pixels * c]);
        assert_eq!(one, run(2));
        assert!(one.0.iter().all(|v| v.is_finite()));
    }
}
