//! Dense CPU kernels on `f32` slices shared by the handwritten inference and training paths
//! ([`crate::conv`], the DINOv2 CPU forward pass): a bounds-checked entry to the `gemm` crate
//! for strided operands, and the elementwise passes of a transformer (LayerNorm, softmax,
//! exact-erf GELU, SiLU gating) compiled once for the baseline target and once for AVX-512 /
//! AVX2+FMA, chosen at run time.
//!
//! **Accuracy.** `exp` is computed as `2^k e^r` with `k = round(x log2 e)` and `r = x - k ln 2`
//! (Cody-Waite split of `ln 2`), `e^r` by its degree-7 Taylor polynomial on `|r| <= ln 2 / 2`
//! (truncation below 5e-9 relative); `erf` by Abramowitz & Stegun 7.1.26 (Handbook of
//! Mathematical Functions, 1964: absolute error below 1.5e-7), which costs one `exp` and one
//! division. The tests compare each with `f64` references.

// `gemm::gemm` takes raw pointers and strides, and the SIMD variants are `#[target_feature]`
// functions, callable only after checking that the CPU has the feature: both need `unsafe`.
// Each use states why it is sound.
#![allow(unsafe_code)]

/// A read-only matrix view: element `(i, j)` is `data[i * row_stride + j * col_stride]`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Mat<'a> {
    pub(crate) data: &'a [f32],
    pub(crate) row_stride: usize,
    pub(crate) col_stride: usize,
}

impl<'a> Mat<'a> {
    /// A contiguous row-major matrix with `cols` columns.
    pub(crate) fn rows(data: &'a [f32], cols: usize) -> Self {
        Self {
            data,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// The transpose of a contiguous row-major matrix with `cols` columns (read in place).
    #[cfg(test)]
    pub(crate) fn transposed(data: &'a [f32], cols: usize) -> Self {
        Self {
            data,
            row_stride: 1,
            col_stride: cols,
        }
    }

    /// Whether every element of a `rows x cols` matrix lies inside `data` (without overflow),
    /// and its strides fit the `gemm` crate's `isize`.
    fn holds(&self, rows: usize, cols: usize) -> bool {
        let strides_fit =
            isize::try_from(self.row_stride).is_ok() && isize::try_from(self.col_stride).is_ok();
        let last = (rows.saturating_sub(1))
            .checked_mul(self.row_stride)
            .zip(cols.saturating_sub(1).checked_mul(self.col_stride))
            .and_then(|(a, b)| a.checked_add(b));
        strides_fit && (rows == 0 || cols == 0 || last.is_some_and(|l| l < self.data.len()))
    }
}

/// Whether a product runs on the thread pool.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Threads {
    /// On the pool when it is large enough ([`parallelism`]).
    Auto,
    /// On the calling thread (the caller parallelises over products).
    One,
}

/// `dst = lhs rhs`, or `dst += lhs rhs` with `accumulate`: `lhs` `m x k`, `rhs` `k x n`, `dst`
/// `m x n` row-major and contiguous; on the thread pool for products large enough.
/// The `gemm` crate blocks the reduction by `k` only, so every element is the same sum in the
/// same order whatever the thread count.
pub(crate) fn matmul(
    m: usize,
    n: usize,
    k: usize,
    lhs: Mat<'_>,
    rhs: Mat<'_>,
    dst: &mut [f32],
    accumulate: bool,
) {
    matmul_into(m, n, k, lhs, rhs, dst, n, accumulate, Threads::Auto);
}

/// [`matmul`] into rows of `dst` that are `dst_stride >= n` apart (the first `n` of each are
/// written), with the thread choice explicit.
#[allow(clippy::too_many_arguments)] // a GEMM's shape, operands and output, as in BLAS
pub(crate) fn matmul_into(
    m: usize,
    n: usize,
    k: usize,
    lhs: Mat<'_>,
    rhs: Mat<'_>,
    dst: &mut [f32],
    dst_stride: usize,
    accumulate: bool,
    threads: Threads,
) {
    let dst_fits = m == 0
        || n == 0
        || (m - 1)
            .checked_mul(dst_stride)
            .and_then(|l| l.checked_add(n))
            .is_some_and(|len| len <= dst.len());
    assert!(
        lhs.holds(m, k)
            && rhs.holds(k, n)
            && dst_stride >= n
            && dst_fits
            && isize::try_from(dst_stride).is_ok(),
        "matmul operands out of bounds"
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for row in dst.chunks_mut(dst_stride).take(m) {
                row[..n].fill(0.0);
            }
        }
        return;
    }
    let par = match threads {
        Threads::Auto => parallelism(m, n, k),
        Threads::One => gemm::Parallelism::None,
    };
    // SAFETY: the assertion bounds every element the call reads (lhs, rhs) and writes (dst,
    // `m` rows of `n` at row stride `dst_stride`).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_stride as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.data.as_ptr(),
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// Whether the gemm calls of a product of this size should use the thread pool.
pub(crate) fn parallelism(m: usize, n: usize, k: usize) -> gemm::Parallelism {
    if m * n * k >= 1 << 18 && rayon::current_num_threads() > 1 {
        gemm::Parallelism::Rayon(0)
    } else {
        gemm::Parallelism::None
    }
}

/// Compiles `$body` (a function of slices) three times: for AVX-512F, for AVX2 + FMA and for the
/// baseline target, and picks the first the CPU supports at run time. The body is plain scalar
/// code written to be vectorised (no branches on data, no calls).
macro_rules! multiversion {
    ($(#[$doc:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),*) $body:block) => {
        $(#[$doc])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn body($($arg: $ty),*) $body
            #[cfg(test)]
            if tests::FORCE_BASELINE.load(std::sync::atomic::Ordering::SeqCst) {
                return body($($arg),*);
            }
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                unsafe fn avx512($($arg: $ty),*) {
                    body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) {
                    body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU has every feature the variant was compiled for.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}

const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;
/// 1.5 * 2^23: adding and subtracting it rounds an `|x| < 2^22` to the nearest integer.
const ROUND_MAGIC: f32 = 12_582_912.0;

/// `e^x` for `x <= 88` (see the module documentation); `x < -87` gives a value below the
/// smallest normal float, flushed to 2^-126 times a tiny factor, i.e. effectively 0.
#[inline(always)]
fn exp_approx(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * std::f32::consts::LOG2_E + ROUND_MAGIC;
    let k = shifted - ROUND_MAGIC;
    // The integer k sits in the low mantissa bits of `shifted`.
    let ki = shifted.to_bits().wrapping_sub(ROUND_MAGIC.to_bits()) as i32;
    let r = x - k * LN2_HI - k * LN2_LO;
    // e^r, |r| <= ln2 / 2, Horner form of sum r^i / i!, i <= 7.
    let p = 1.0 / 5040.0;
    let p = p * r + 1.0 / 720.0;
    let p = p * r + 1.0 / 120.0;
    let p = p * r + 1.0 / 24.0;
    let p = p * r + 1.0 / 6.0;
    let p = p * r + 0.5;
    let p = p * r + 1.0;
    let p = p * r + 1.0;
    f32::from_bits((ki.wrapping_add(127) as u32) << 23) * p
}

/// `erf(x)` by Abramowitz & Stegun 7.1.26 (absolute error below 1.5e-7).
#[inline(always)]
fn erf_approx(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly = t
        * (0.254_829_6
            + t * (-0.284_496_74 + t * (1.421_413_8 + t * (-1.453_152_1 + t * 1.061_405_4))));
    let y = 1.0 - poly * exp_approx(-a * a);
    y.copysign(x)
}

multiversion! {
    /// `x <- x * (1 + erf(x / sqrt 2)) / 2` (the exact-erf GELU of DINOv2's MLP).
    pub(crate) fn gelu_in_place(xs: &mut [f32]) {
        for v in xs.iter_mut() {
            let x = *v;
            *v = 0.5 * x * (1.0 + erf_approx(x * std::f32::consts::FRAC_1_SQRT_2));
        }
    }
}

multiversion! {
    /// `gate <- silu(gate) * up` (the SwiGLU MLP's gating), element by element.
    pub(crate) fn silu_gate(gate: &mut [f32], up: &[f32]) {
        for (g, &u) in gate.iter_mut().zip(up) {
            let x = *g;
            *g = x / (1.0 + exp_approx(-x)) * u;
        }
    }
}

/// Lanes of the vectorisable reductions: the sum of a slice is taken as 16 interleaved partial
/// sums added at the end, a fixed order whatever the instruction set.
const LANES: usize = 16;

/// `sum(f(x))` over `xs` in the fixed lane order of [`LANES`].
#[inline(always)]
fn lane_sum(xs: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let chunks = xs.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v);
        }
    }
    for (a, &v) in acc.iter_mut().zip(tail) {
        *a += f(v);
    }
    acc.iter().sum()
}

/// The largest value of `xs` (`-inf` for an empty slice; NaNs ignored).
#[inline(always)]
fn lane_max(xs: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let chunks = xs.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = a.max(v);
        }
    }
    for (a, &v) in acc.iter_mut().zip(tail) {
        *a = a.max(v);
    }
    acc.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v))
}

multiversion! {
    /// `row <- softmax(row)` (max-shifted, so any finite input is safe).
    pub(crate) fn softmax_in_place(row: &mut [f32]) {
        let max = lane_max(row);
        for v in row.iter_mut() {
            *v = exp_approx(*v - max);
        }
        let inv = 1.0 / lane_sum(row, |v| v);
        for v in row.iter_mut() {
            *v *= inv;
        }
    }
}

multiversion! {
    /// `out <- (x - mean) / sqrt(var + eps) * weight + bias` over one row (biased variance, as
    /// `torch.nn.LayerNorm`; two passes, so no cancellation).
    pub(crate) fn layer_norm_row(x: &[f32], weight: &[f32], bias: &[f32], eps: f32, out: &mut [f32]) {
        let n = x.len() as f32;
        let mean = lane_sum(x, |v| v) / n;
        let var = lane_sum(x, |v| (v - mean) * (v - mean)) / n;
        let inv = 1.0 / (var + eps).sqrt();
        for (((o, &v), &w), &b) in out.iter_mut().zip(x).zip(weight).zip(bias) {
            *o = (v - mean) * inv * w + b;
        }
    }
}

multiversion! {
    /// `dst <- dst + src`, element by element.
    pub(crate) fn add_assign(dst: &mut [f32], src: &[f32]) {
        for (d, &s) in dst.iter_mut().zip(src) {
            *d += s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, Ordering};

    /// Makes every [`multiversion!`] function run its baseline body (for the test below; the
    /// other tests get the same bits either way, which is what that test checks).
    pub(super) static FORCE_BASELINE: AtomicBool = AtomicBool::new(false);

    #[test]
    fn the_simd_variants_give_the_baseline_s_bits() {
        let xs: Vec<f32> = (0..1000)
            .map(|i| ((i * 7919) % 1009) as f32 * 0.013 - 6.5)
            .collect();
        let w: Vec<f32> = (0..1000).map(|i| 1.0 + (i % 13) as f32 * 0.01).collect();
        let b: Vec<f32> = (0..1000).map(|i| (i % 7) as f32 * -0.02).collect();
        let run = || {
            let mut gelu = xs.clone();
            gelu_in_place(&mut gelu);
            let mut soft = xs[..353].to_vec();
            softmax_in_place(&mut soft);
            let mut ln = vec![0.0f32; 1000];
            layer_norm_row(&xs, &w, &b, 1e-6, &mut ln);
            let mut gate = xs.clone();
            silu_gate(&mut gate, &w);
            [gelu, soft, ln, gate]
                .concat()
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<u32>>()
        };
        let dispatched = run();
        FORCE_BASELINE.store(true, Ordering::SeqCst);
        let baseline = run();
        FORCE_BASELINE.store(false, Ordering::SeqCst);
        assert_eq!(dispatched, baseline);
    }

    #[test]
    fn exp_matches_f64_over_the_softmax_range() {
        let mut worst = 0f64;
        for i in 0..=200_000 {
            let x = -87.0 + 175.0 * i as f64 / 200_000.0;
            let got = exp_approx(x as f32) as f64;
            let want = (x as f32 as f64).exp();
            worst = worst.max(((got - want) / want).abs());
        }
        assert!(worst < 4e-7, "exp relative error {worst:e}");
        assert_eq!(exp_approx(0.0), 1.0);
        assert!(exp_approx(-1000.0) < 1e-37);
    }

    #[test]
    fn erf_and_gelu_match_f64() {
        // erf(x) from its Taylor series (x small) and continued to large x through the
        // complementary asymptotics is overkill here: f64 has no erf in std, so integrate
        // 2/sqrt(pi) e^{-t^2} with Simpson's rule at fine steps.
        fn erf64(x: f64) -> f64 {
            let n = 20_000;
            let h = x / n as f64;
            let f = |t: f64| (-t * t).exp();
            let mut s = f(0.0) + f(x);
            for i in 1..n {
                s += if i % 2 == 1 { 4.0 } else { 2.0 } * f(i as f64 * h);
            }
            s * h / 3.0 * 2.0 / std::f64::consts::PI.sqrt()
        }
        let mut worst = 0f64;
        for i in -120..=120 {
            let x = i as f64 / 20.0;
            worst = worst.max((erf_approx(x as f32) as f64 - erf64(x)).abs());
        }
        assert!(worst < 3e-7, "erf absolute error {worst:e}");
        let mut xs: Vec<f32> = (-200..=200).map(|i| i as f32 / 25.0).collect();
        let want: Vec<f64> = xs
            .iter()
            .map(|&x| 0.5 * x as f64 * (1.0 + erf64(x as f64 / 2f64.sqrt())))
            .collect();
        gelu_in_place(&mut xs);
        for (g, w) in xs.iter().zip(&want) {
            assert!((*g as f64 - w).abs() < 1e-6, "gelu {g} vs {w}");
        }
    }

    #[test]
    fn softmax_and_layer_norm_match_the_definitions() {
        let row: Vec<f32> = (0..353)
            .map(|i| ((i * 37) % 101) as f32 * 0.13 - 6.0)
            .collect();
        let mut got = row.clone();
        softmax_in_place(&mut got);
        let max = row
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, |m, v| m.max(v as f64));
        let sum: f64 = row.iter().map(|&v| (v as f64 - max).exp()).sum();
        for (g, &v) in got.iter().zip(&row) {
            let want = (v as f64 - max).exp() / sum;
            assert!(
                (*g as f64 - want).abs() < 1e-7 + 1e-6 * want,
                "{g} vs {want}"
            );
        }
        let w: Vec<f32> = (0..353).map(|i| 1.0 + i as f32 * 0.001).collect();
        let b: Vec<f32> = (0..353).map(|i| i as f32 * -0.002).collect();
        let mut out = vec![f32::NAN; 353];
        layer_norm_row(&row, &w, &b, 1e-6, &mut out);
        let mean = row.iter().map(|&v| v as f64).sum::<f64>() / 353.0;
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / 353.0;
        for i in 0..353 {
            let want = (row[i] as f64 - mean) / (var + 1e-6).sqrt() * w[i] as f64 + b[i] as f64;
            assert!((out[i] as f64 - want).abs() < 1e-5, "{} vs {want}", out[i]);
        }
        let mut gate = vec![-3.0f32, 0.0, 2.5];
        silu_gate(&mut gate, &[2.0, 5.0, -1.0]);
        for (g, (x, u)) in gate
            .iter()
            .zip([(-3.0f64, 2.0f64), (0.0, 5.0), (2.5, -1.0)])
        {
            let want = x / (1.0 + (-x).exp()) * u;
            assert!((*g as f64 - want).abs() < 1e-6);
        }
    }

    #[test]
    fn strided_matmul_writes_only_its_columns() {
        // lhs 2x3, rhs (transposed 2x3 storage) 3x2, into a 2x4 buffer at stride 4.
        let lhs = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let rhs_t = [1.0, 0.0, -1.0, 2.0, 1.0, 0.5];
        let mut dst = [9.0f32; 8];
        matmul_into(
            2,
            2,
            3,
            Mat::rows(&lhs, 3),
            Mat::transposed(&rhs_t, 3),
            &mut dst,
            4,
            false,
            Threads::One,
        );
        assert_eq!(dst, [-2.0, 5.5, 9.0, 9.0, -2.0, 16.0, 9.0, 9.0]);
        matmul_into(
            2,
            2,
            3,
            Mat::rows(&lhs, 3),
            Mat::transposed(&rhs_t, 3),
            &mut dst,
            4,
            true,
            Threads::Auto,
        );
        assert_eq!(dst, [-4.0, 11.0, 9.0, 9.0, -4.0, 32.0, 9.0, 9.0]);
    }
}
