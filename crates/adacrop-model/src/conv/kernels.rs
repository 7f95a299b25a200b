//! CPU kernels of the 3x3 convolution (stride 1, zero padding 1, no bias) on `f32` slices:
//! the forward pass and both gradients as GEMMs read straight out of one zero-padded,
//! channels-last copy of the input, with no im2col buffer.
//!
//! **Layout.** A batch `[N, C, H, W]` is copied to a flat array of `R = G + P + G` rows of `C`
//! floats: the `P = N (H + 2)(W + 2)` pixels of the zero-padded images in row-major order,
//! channels last, plus `G = W + 3` zero guard rows before and after. In it a kernel tap
//! `(a, b)` (`a`, `b` in 0..3) is a constant row offset `(a - 1)(W + 2) + (b - 1)`, and — the
//! point of the layout — the three taps `b = 0, 1, 2` of one kernel row `a` are *adjacent*
//! rows, so the `3 C` inputs that kernel row multiplies at padded position `p` are one
//! contiguous run of the array, starting at row `G + p + (a - 1)(W + 2) - 1`. Seen as a matrix
//! with row stride `C` (the runs of consecutive positions overlap), that is the im2col matrix
//! of kernel row `a`, and the `gemm` crate reads it in place.
//!
//! - **Forward**: `Y[p, :] = sum_a X_a[p, :] W_a`, three `[P, 3 Cin] x [3 Cin, Cout]` GEMMs
//!   accumulated into one `[P, Cout]` buffer (`W_a[b Cin + ci, co] = W[co, ci, a, b]`); the
//!   interior pixels of `Y` are then copied out as `[N, Cout, H, W]`. The GEMMs run per image
//!   over the span from its first interior pixel to its last, so of the padding ring only the
//!   left and right columns between those are computed (and discarded).
//! - **Input gradient**: the forward with the adjoint kernel (channel axes swapped, taps
//!   rotated by 180 degrees): `dX = conv(dY, W')`, `W'[ci, co, a, b] = W[co, ci, 2 - a, 2 - b]`.
//! - **Weight gradient**: `dW_a = X_a^T G` with `G` the padded, channels-last output gradient
//!   (its zero ring keeps products from crossing image borders): three `[3 Cin, P] x
//!   [P, Cout]` GEMMs. Their output is small and their reduction long, so the positions are
//!   cut into [`REDUCTION_CHUNKS`] fixed slices computed in parallel and summed in a fixed
//!   order (the result does not depend on the thread count).
//!
//! - **Buffers**: the padded operands, the GEMM outputs and the weight gradient's partial sums
//!   come from and go back to [`pool`] (their contents are unspecified: each is written before
//!   it is read; a test runs every kernel on NaN-filled buffers); the layout copies are block
//!   transposes ([`transpose`], 4x4 SSE tiles on x86_64).
//!
//! The decoder's up-sampled convolutions do not come here: [`super::upconv`] computes them at
//! the input's resolution.
//!
//! These are the textbook identities of convolution backpropagation; the tests compare every
//! kernel with a direct loop over the definition.

// The one module of the workspace with `unsafe` (the workspace lint denies it elsewhere): the
// `gemm` crate's entry point takes raw pointers and strides, which is what lets it read the
// overlapping im2col rows above in place. Each call states why its reads and writes stay in
// bounds; the shapes are checked by assertions before.
#![allow(unsafe_code)]

use super::pool;
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// A batch in the flat, zero-padded, channels-last layout of the module documentation. Its
/// buffer comes from and goes back to the [`pool`].
#[derive(Debug)]
pub(crate) struct Padded {
    data: pool::Pooled,
    n: usize,
    c: usize,
    h: usize,
    w: usize,
}

/// How many fixed slices the weight gradient's reduction over positions is cut into.
pub(crate) const REDUCTION_CHUNKS: usize = 8;

/// Transposes a `rows x cols` block: `dst[i * dst_stride + j] = src[j * src_stride + i]` for
/// `j < rows`, `i < cols` — the layout copies between channels-first and channels-last.
fn transpose(
    src: &[f32],
    src_stride: usize,
    dst: &mut [MaybeUninit<f32>],
    dst_stride: usize,
    rows: usize,
    cols: usize,
) {
    if rows == 0 || cols == 0 {
        return;
    }
    assert!(
        (rows - 1) * src_stride + cols <= src.len() && (cols - 1) * dst_stride + rows <= dst.len(),
        "transpose block out of bounds"
    );
    // SAFETY: the assertion bounds every index the kernel reads and writes (see its contract).
    unsafe {
        transpose_raw(
            src.as_ptr(),
            src_stride,
            dst.as_mut_ptr().cast::<f32>(),
            dst_stride,
            rows,
            cols,
        )
    }
}

/// [`transpose`] into an initialised slice.
pub(super) fn transpose_init(
    src: &[f32],
    src_stride: usize,
    dst: &mut [f32],
    dst_stride: usize,
    rows: usize,
    cols: usize,
) {
    // SAFETY: `MaybeUninit<f32>` has the layout of `f32`, and `transpose` only writes
    // initialised values, so `dst` stays initialised.
    let dst = unsafe { &mut *(std::ptr::from_mut(dst) as *mut [MaybeUninit<f32>]) };
    transpose(src, src_stride, dst, dst_stride, rows, cols);
}

/// The kernel of [`transpose`]: 4x4 tiles with SSE shuffles on x86_64 (SSE is part of its
/// baseline), element by element for the edges and on other targets.
///
/// # Safety
///
/// `src + j * src_stride + i` must be readable and `dst + i * dst_stride + j` writable for every
/// `j < rows`, `i < cols`.
unsafe fn transpose_raw(
    src: *const f32,
    src_stride: usize,
    dst: *mut f32,
    dst_stride: usize,
    rows: usize,
    cols: usize,
) {
    #[cfg(target_arch = "x86_64")]
    let (rows4, cols4) = (rows / 4 * 4, cols / 4 * 4);
    #[cfg(not(target_arch = "x86_64"))]
    let (rows4, cols4) = (0, 0);
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{
            _mm_loadu_ps, _mm_movehl_ps, _mm_movelh_ps, _mm_storeu_ps, _mm_unpackhi_ps,
            _mm_unpacklo_ps,
        };
        for j in (0..rows4).step_by(4) {
            for i in (0..cols4).step_by(4) {
                // SAFETY: rows j..j + 4 and columns i..i + 4 are inside the block.
                unsafe {
                    let s = src.add(j * src_stride + i);
                    let r0 = _mm_loadu_ps(s);
                    let r1 = _mm_loadu_ps(s.add(src_stride));
                    let r2 = _mm_loadu_ps(s.add(2 * src_stride));
                    let r3 = _mm_loadu_ps(s.add(3 * src_stride));
                    // (r0_0 r1_0 r0_1 r1_1), (r2_0 r3_0 r2_1 r3_1), and the same of lanes 2, 3.
                    let lo01 = _mm_unpacklo_ps(r0, r1);
                    let lo23 = _mm_unpacklo_ps(r2, r3);
                    let hi01 = _mm_unpackhi_ps(r0, r1);
                    let hi23 = _mm_unpackhi_ps(r2, r3);
                    let d = dst.add(i * dst_stride + j);
                    _mm_storeu_ps(d, _mm_movelh_ps(lo01, lo23));
                    _mm_storeu_ps(d.add(dst_stride), _mm_movehl_ps(lo23, lo01));
                    _mm_storeu_ps(d.add(2 * dst_stride), _mm_movelh_ps(hi01, hi23));
                    _mm_storeu_ps(d.add(3 * dst_stride), _mm_movehl_ps(hi23, hi01));
                }
            }
        }
    }
    // The edges: columns cols4.. of the first rows4 rows, then every column of the rest.
    for j in 0..rows {
        let from = if j < rows4 { cols4 } else { 0 };
        for i in from..cols {
            // SAFETY: j < rows, i < cols.
            unsafe { *dst.add(i * dst_stride + j) = *src.add(j * src_stride + i) };
        }
    }
}

impl Padded {
    /// A padded batch of `n` images `[c, h, w]` whose guard rows and padding ring are zero and
    /// whose interior is unspecified, and the interior rows to fill, per image: the closure
    /// gets each image's `(h + 2)(w + 2) c` floats and fills pixels `1..=w` of rows `1..=h`.
    fn filled(
        n: usize,
        c: usize,
        h: usize,
        w: usize,
        fill: impl Fn(usize, &mut [f32]) + Sync,
    ) -> Self {
        let row = w + 2;
        let guard = row + 1;
        let image = (h + 2) * row * c;
        let mut data = pool::take(2 * guard * c + n * image);
        let (head, rest) = data.split_at_mut(guard * c);
        let (images, tail) = rest.split_at_mut(n * image);
        head.fill(0.0);
        tail.fill(0.0);
        images
            .par_chunks_mut(image)
            .enumerate()
            .for_each(|(i, img)| {
                img[..row * c].fill(0.0);
                img[(h + 1) * row * c..].fill(0.0);
                for y in 1..=h {
                    let r = &mut img[y * row * c..(y + 1) * row * c];
                    r[..c].fill(0.0);
                    r[(w + 1) * c..].fill(0.0);
                }
                fill(i, img);
            });
        Self {
            data: pool::Pooled(data),
            n,
            c,
            h,
            w,
        }
    }

    /// Copies `x` (`[n, c, h, w]`, contiguous) into the padded layout.
    pub(crate) fn from_nchw(x: &[f32], n: usize, c: usize, h: usize, w: usize) -> Self {
        assert_eq!(x.len(), n * c * h * w, "input length and shape disagree");
        let row = w + 2;
        Self::filled(n, c, h, w, |i, dst| {
            let src = &x[i * c * h * w..(i + 1) * c * h * w];
            for y in 0..h {
                // Row y of every channel ([c, w], stride h w) -> pixels 1..=w of padded row y + 1.
                let out_row = &mut dst[(y + 1) * row * c + c..(y + 2) * row * c];
                transpose_init(&src[y * w..], h * w, out_row, c, c, w);
            }
        })
    }

    fn row(&self) -> usize {
        self.w + 2
    }

    fn guard(&self) -> usize {
        self.row() + 1
    }

    /// Padded positions `P`.
    fn positions(&self) -> usize {
        self.n * (self.h + 2) * self.row()
    }

    /// Pointer to the start of kernel row `a`'s im2col run for position 0.
    fn tap_row_ptr(&self, a: usize) -> *const f32 {
        // G + (a - 1)(W + 2) - 1 = a (W + 2) for G = W + 3: in bounds for a in 0..3.
        let offset = a * self.row() * self.c;
        debug_assert!(offset < self.data.len());
        // SAFETY: `offset` is within `data` (the guard rows are at least one kernel row long).
        unsafe { self.data.as_ptr().add(offset) }
    }
}

// The GEMM entry shared with the other CPU kernels.
use crate::linalg::parallelism;
pub(super) use crate::linalg::{Mat, matmul};

/// The forward convolution of `x` with `weight` (`[cout, cin, 3, 3]`), as `[n, cout, h, w]`.
pub(crate) fn forward(x: &Padded, weight: &[f32], cout: usize) -> Vec<f32> {
    let y = forward_positions(x, weight, cout);
    let out = interior_nchw(&y, x.n, cout, x.h, x.w);
    pool::give(y);
    out
}

/// The forward convolution at the padded positions of `x`: `[P, cout]` row-major (the
/// positions of the padded layout without its guard rows), in a buffer from the [`pool`]. Only
/// the span of each image from its first interior pixel to its last is computed; the other
/// positions (padding ring) hold unspecified values, to be ignored.
///
/// Per image, the three tap-row GEMMs accumulate into that image's span (`(H - 1)(W + 2) + W`
/// rows), which stays in cache between them; with at least two images per thread the images
/// run in parallel, each GEMM on one thread, and otherwise each GEMM uses the thread pool. Every
/// output element is the same sum in the same order either way (the `gemm` crate's blocking of
/// the reduction depends on its length only), so the result does not depend on the thread
/// count or the batch size.
fn forward_positions(x: &Padded, weight: &[f32], cout: usize) -> Vec<f32> {
    let (n, cin, h, w) = (x.n, x.c, x.h, x.w);
    assert_eq!(
        weight.len(),
        cout * cin * 9,
        "weight length and shape disagree"
    );
    let k = 3 * cin;
    // W_a[b cin + ci, co] = W[co, ci, a, b].
    let mut taps = vec![0.0f32; 3 * k * cout];
    for co in 0..cout {
        for ci in 0..cin {
            for a in 0..3 {
                for b in 0..3 {
                    taps[a * k * cout + (b * cin + ci) * cout + co] =
                        weight[((co * cin + ci) * 3 + a) * 3 + b];
                }
            }
        }
    }
    let row = w + 2;
    let image = (h + 2) * row;
    // Image i's span: positions first + i image .. + span.
    let (first, span) = (row + 1, (h - 1) * row + w);
    // Unspecified contents are fine: the first GEMM (`read_dst` false) overwrites each span.
    let mut y = pool::take(x.positions() * cout);
    let images_in_parallel = n >= 2 * rayon::current_num_threads();
    let parallel = if images_in_parallel {
        gemm::Parallelism::None
    } else {
        parallelism(span, cout, k)
    };
    let run = |i: usize, dst: &mut [f32]| {
        let start = i * image + first;
        assert!(dst.len() >= span * cout, "span of the output too short");
        for a in 0..3 {
            // SAFETY: the lhs reads rows `a (W + 2) + start + p' .. + 3` (in units of cin) for
            // p' < span, whose last element is at most (P + 2 G) cin - 1 = data.len() - 1 (as
            // for a GEMM over all P positions); the rhs is `taps[a]` ([k, cout] row-major); dst
            // is `span` rows of `cout` inside `dst` (asserted above).
            unsafe {
                gemm::gemm(
                    span,
                    cout,
                    k,
                    dst.as_mut_ptr(),
                    1,
                    cout as isize,
                    a > 0,
                    x.tap_row_ptr(a).add(start * cin),
                    1,
                    cin as isize,
                    taps.as_ptr().add(a * k * cout),
                    1,
                    cout as isize,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    parallel,
                );
            }
        }
    };
    // Image i's output rows start at (i image + first) cout; the chunks below begin there.
    let spans = y[first * cout..].chunks_mut(image * cout);
    if images_in_parallel {
        spans
            .collect::<Vec<_>>()
            .into_par_iter()
            .enumerate()
            .for_each(|(i, dst)| run(i, dst));
    } else {
        spans.enumerate().for_each(|(i, dst)| run(i, dst));
    }
    y
}

/// The interior pixels of `y` (`[P, c]` at the padded positions of an `[n, c, h, w]` batch),
/// as `[n, c, h, w]`.
fn interior_nchw(y: &[f32], n: usize, c: usize, h: usize, w: usize) -> Vec<f32> {
    let row = w + 2;
    let len = n * c * h * w;
    assert_eq!(
        y.len(),
        n * (h + 2) * row * c,
        "positions and shape disagree"
    );
    let mut out: Vec<f32> = Vec::with_capacity(len);
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(c * h * w)
        .zip(y.par_chunks((h + 2) * row * c))
        .for_each(|(dst, src)| {
            for yy in 0..h {
                // Pixels 1..=w of padded row yy + 1 ([w, c]) -> row yy of every channel.
                let in_row = &src[(yy + 1) * row * c + c..(yy + 2) * row * c];
                transpose(in_row, c, &mut dst[yy * w..], h * w, w, c);
            }
        });
    // SAFETY: the loop above wrote every element of `out[..len]`: each image's chunk of
    // `c h w` values at every (channel, row, column).
    unsafe { out.set_len(len) };
    out
}

/// The adjoint kernel `W'[ci, co, a, b] = W[co, ci, 2 - a, 2 - b]` (`[cin, cout, 3, 3]`).
pub(crate) fn adjoint(weight: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; weight.len()];
    for co in 0..cout {
        for ci in 0..cin {
            for a in 0..3 {
                for b in 0..3 {
                    out[((ci * cout + co) * 3 + a) * 3 + b] =
                        weight[((co * cin + ci) * 3 + (2 - a)) * 3 + (2 - b)];
                }
            }
        }
    }
    out
}

/// The weight gradient `[cout, cin, 3, 3]` of a convolution of `x` whose output gradient is
/// `grad` (both padded; same batch and image size).
pub(crate) fn weight_grad(x: &Padded, grad: &Padded) -> Vec<f32> {
    assert_eq!(
        (x.n, x.h, x.w),
        (grad.n, grad.h, grad.w),
        "input and gradient disagree"
    );
    let (cin, cout) = (x.c, grad.c);
    let p = x.positions();
    let k = 3 * cin;
    let chunk = p.div_ceil(REDUCTION_CHUNKS);
    // Per chunk: the three [3 cin, cout] tap-row products over its positions.
    let partials: Vec<Vec<f32>> = (0..REDUCTION_CHUNKS)
        .into_par_iter()
        .map(|s| {
            let start = (s * chunk).min(p);
            let len = chunk.min(p - start);
            if len == 0 {
                return vec![0.0f32; 3 * k * cout];
            }
            // Unspecified contents are fine: each GEMM (`read_dst` false) overwrites its part.
            let mut dst = pool::take(3 * k * cout);
            for a in 0..3 {
                // SAFETY: lhs element (i, q) is x.data[(a (W + 2) + start + q) cin + i] with
                // i < 3 cin, q < len: within data as in `forward`. rhs element (q, co) is
                // grad.data[(G + start + q) cout + co], within grad.data (q < P). dst is
                // [3 cin, cout] row-major inside `dst`.
                unsafe {
                    gemm::gemm(
                        k,
                        cout,
                        len,
                        dst.as_mut_ptr().add(a * k * cout),
                        1,
                        cout as isize,
                        false,
                        x.tap_row_ptr(a).add(start * cin),
                        cin as isize,
                        1,
                        grad.data.as_ptr().add((grad.guard() + start) * cout),
                        1,
                        cout as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
            }
            dst
        })
        .collect();
    let mut sum = vec![0.0f32; 3 * k * cout];
    for part in partials {
        for (s, v) in sum.iter_mut().zip(&part) {
            *s += v;
        }
        pool::give(part);
    }
    // sum[a][(b cin + ci) cout + co] -> dW[co, ci, a, b].
    let mut out = vec![0.0f32; cout * cin * 9];
    for a in 0..3 {
        for b in 0..3 {
            for ci in 0..cin {
                let src = &sum[a * k * cout + (b * cin + ci) * cout..][..cout];
                for (co, &v) in src.iter().enumerate() {
                    out[((co * cin + ci) * 3 + a) * 3 + b] = v;
                }
            }
        }
    }
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A deterministic pseudo-random fill in [-1, 1) (xorshift), for this module's and
    /// [`super::super::upconv`]'s tests.
    pub(crate) fn fill(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// `x[n, c, y, x]` with zero outside the image.
    fn at(x: &[f32], [_, c, h, w]: [usize; 4], ni: usize, ci: usize, y: i64, xx: i64) -> f32 {
        if y < 0 || xx < 0 || y >= h as i64 || xx >= w as i64 {
            0.0
        } else {
            x[((ni * c + ci) * h + y as usize) * w + xx as usize]
        }
    }

    /// The convolution by its definition.
    fn direct(x: &[f32], shape: [usize; 4], weight: &[f32], cout: usize) -> Vec<f32> {
        let [n, cin, h, w] = shape;
        let mut out = vec![0.0f32; n * cout * h * w];
        for ni in 0..n {
            for co in 0..cout {
                for y in 0..h {
                    for xx in 0..w {
                        let mut acc = 0.0f64;
                        for ci in 0..cin {
                            for a in 0..3 {
                                for b in 0..3 {
                                    acc += f64::from(weight[((co * cin + ci) * 3 + a) * 3 + b])
                                        * f64::from(at(
                                            x,
                                            shape,
                                            ni,
                                            ci,
                                            y as i64 + a as i64 - 1,
                                            xx as i64 + b as i64 - 1,
                                        ));
                                }
                            }
                        }
                        out[((ni * cout + co) * h + y) * w + xx] = acc as f32;
                    }
                }
            }
        }
        out
    }

    fn assert_close(a: &[f32], b: &[f32], tol: f32) {
        assert_eq!(a.len(), b.len());
        let worst = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst <= tol, "max |diff| {worst} > {tol}");
    }

    /// Non-square images, a batch, channel counts that are not multiples of a SIMD width.
    const SHAPE: [usize; 4] = [3, 5, 6, 9];
    const COUT: usize = 7;

    #[test]
    fn forward_matches_the_definition() {
        let x = fill(SHAPE.iter().product(), 1);
        let weight = fill(COUT * SHAPE[1] * 9, 2);
        let [n, c, h, w] = SHAPE;
        let ours = forward(&Padded::from_nchw(&x, n, c, h, w), &weight, COUT);
        assert_close(&ours, &direct(&x, SHAPE, &weight, COUT), 1e-5);
    }

    /// <conv(x, W), g> = <x, conv(g, W')>: the adjoint kernel gives the input gradient.
    #[test]
    fn input_gradient_is_the_adjoint() {
        let [n, c, h, w] = SHAPE;
        let x = fill(n * c * h * w, 3);
        let weight = fill(COUT * c * 9, 4);
        let g = fill(n * COUT * h * w, 5);
        let y = direct(&x, SHAPE, &weight, COUT);
        let dx = forward(
            &Padded::from_nchw(&g, n, COUT, h, w),
            &adjoint(&weight, COUT, c),
            c,
        );
        let lhs: f64 = y.iter().zip(&g).map(|(a, b)| f64::from(a * b)).sum();
        let rhs: f64 = x.iter().zip(&dx).map(|(a, b)| f64::from(a * b)).sum();
        assert!(
            (lhs - rhs).abs() < 1e-3 * lhs.abs().max(1.0),
            "{lhs} vs {rhs}"
        );
        // And element-wise: dx = conv(g, W') by the definition.
        assert_close(
            &dx,
            &direct(&g, [n, COUT, h, w], &adjoint(&weight, COUT, c), c),
            1e-5,
        );
    }

    /// dW[co, ci, a, b] = sum over the batch and pixels of g[co] x[ci] shifted by the tap.
    #[test]
    fn weight_gradient_matches_the_definition() {
        let [n, c, h, w] = SHAPE;
        let x = fill(n * c * h * w, 6);
        let g = fill(n * COUT * h * w, 7);
        let ours = weight_grad(
            &Padded::from_nchw(&x, n, c, h, w),
            &Padded::from_nchw(&g, n, COUT, h, w),
        );
        let mut reference = vec![0.0f32; COUT * c * 9];
        for co in 0..COUT {
            for ci in 0..c {
                for a in 0..3 {
                    for b in 0..3 {
                        let mut acc = 0.0f64;
                        for ni in 0..n {
                            for y in 0..h {
                                for xx in 0..w {
                                    acc += f64::from(g[((ni * COUT + co) * h + y) * w + xx])
                                        * f64::from(at(
                                            &x,
                                            SHAPE,
                                            ni,
                                            ci,
                                            y as i64 + a as i64 - 1,
                                            xx as i64 + b as i64 - 1,
                                        ));
                                }
                            }
                        }
                        reference[((co * c + ci) * 3 + a) * 3 + b] = acc as f32;
                    }
                }
            }
        }
        assert_close(&ours, &reference, 1e-4);
    }

    /// The block transpose against its definition, for every block size up to 9x10 (whole
    /// 4x4 tiles, edges, both) with strides wider than the block.
    #[test]
    fn transpose_matches_the_definition() {
        for rows in 0..10 {
            for cols in 0..11 {
                let (src_stride, dst_stride) = (cols + 3, rows + 2);
                let src = fill(rows.max(1) * src_stride, (rows * 16 + cols) as u64);
                let mut dst = vec![f32::NAN; cols.max(1) * dst_stride];
                transpose_init(&src, src_stride, &mut dst, dst_stride, rows, cols);
                for i in 0..cols {
                    for j in 0..dst_stride {
                        let got = dst[i * dst_stride + j];
                        if j < rows {
                            assert_eq!(got, src[j * src_stride + i], "{rows}x{cols} ({j}, {i})");
                        } else {
                            assert!(got.is_nan(), "{rows}x{cols}: wrote outside the block");
                        }
                    }
                }
            }
        }
    }

    /// Floats the padded layout of an `[n, c, h, w]` batch takes.
    fn padded_len([n, c, h, w]: [usize; 4]) -> usize {
        2 * (w + 3) * c + n * (h + 2) * (w + 2) * c
    }

    /// With the pool full of NaN buffers of exactly the sizes the kernels ask for, every
    /// kernel still gives the definition's values: no kernel reads a value it did not write.
    #[test]
    fn kernels_do_not_read_stale_pool_buffers() {
        let [n, c, h, w] = SHAPE;
        let x = fill(n * c * h * w, 18);
        let weight = fill(COUT * c * 9, 19);
        let positions = |[n, _, h, w]: [usize; 4]| n * (h + 2) * (w + 2);
        for _ in 0..2 {
            pool::poison(&[padded_len(SHAPE), positions(SHAPE) * COUT, 9 * c * COUT]);
            let padded = Padded::from_nchw(&x, n, c, h, w);
            assert_close(
                &forward(&padded, &weight, COUT),
                &direct(&x, SHAPE, &weight, COUT),
                1e-5,
            );
            let g = fill(n * COUT * h * w, 20);
            let fresh = weight_grad(&padded, &Padded::from_nchw(&g, n, COUT, h, w));
            assert!(fresh.iter().all(|v| v.is_finite()));
            // The same weight gradient as with the buffers of the previous iteration.
            let again = weight_grad(&padded, &Padded::from_nchw(&g, n, COUT, h, w));
            assert_eq!(fresh, again);
        }
    }

    /// Fewer positions than reduction chunks (a 1x1 image): empty chunks contribute nothing.
    #[test]
    fn tiny_inputs_work() {
        let x = fill(2, 8);
        let weight = fill(3 * 2 * 9, 9);
        let padded = Padded::from_nchw(&x, 1, 2, 1, 1);
        assert_close(
            &forward(&padded, &weight, 3),
            &direct(&x, [1, 2, 1, 1], &weight, 3),
            1e-6,
        );
        let g = fill(3, 10);
        let dw = weight_grad(&padded, &Padded::from_nchw(&g, 1, 3, 1, 1));
        // Only the centre tap sees the single pixel.
        for co in 0..3 {
            for ci in 0..2 {
                for t in 0..9 {
                    let v = dw[(co * 2 + ci) * 9 + t];
                    let want = if t == 4 { g[co] * x[ci] } else { 0.0 };
                    assert!((v - want).abs() < 1e-6, "tap {t}: {v} vs {want}");
                }
            }
        }
    }

    /// The forward gives the same bits with the images in parallel (one thread: 3 images >= 2
    /// per thread) and with each GEMM on the thread pool (3 threads), and for one image alone.
    #[test]
    fn forward_does_not_depend_on_the_thread_count_or_the_batch() {
        let [n, c, h, w] = SHAPE;
        let x = fill(n * c * h * w, 21);
        let weight = fill(COUT * c * 9, 22);
        let padded = Padded::from_nchw(&x, n, c, h, w);
        let with_threads = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("thread pool")
                .install(|| forward(&padded, &weight, COUT))
        };
        let one = with_threads(1);
        assert_eq!(one, with_threads(3));
        let per_image = c * h * w;
        let last = Padded::from_nchw(&x[(n - 1) * per_image..], 1, c, h, w);
        assert_eq!(
            &one[(n - 1) * COUT * h * w..],
            &forward(&last, &weight, COUT)[..]
        );
    }

    /// The same inputs give bit-identical weight gradients under one and several threads.
    #[test]
    fn weight_gradient_does_not_depend_on_the_thread_count() {
        let [n, c, h, w] = SHAPE;
        let x = Padded::from_nchw(&fill(n * c * h * w, 11), n, c, h, w);
        let g = Padded::from_nchw(&fill(n * COUT * h * w, 12), n, COUT, h, w);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .expect("thread pool")
            .install(|| weight_grad(&x, &g));
        let many = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .expect("thread pool")
            .install(|| weight_grad(&x, &g));
        assert_eq!(one, many);
    }
}
