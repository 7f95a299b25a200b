//! Dense CPU kernels on `f32` slices shared by the handwritten inference and training paths
//! ([`crate::conv`], the DINOv2 CPU forward pass): a bounds-checked entry to the `gemm` crate
//! for strided operands; [`PackedRhs`], a GEMM whose frozen right-hand side is packed once
//! into column panels for a register-blocked AVX-512 or AVX2+FMA micro-kernel (the `gemm`
//! crate without either); and the elementwise passes of a transformer (LayerNorm, softmax,
//! exact-erf GELU, SiLU gating) compiled once for the baseline target and once for AVX-512 /
//! AVX2+FMA, chosen at run time.
//!
//! **Accuracy.** `exp` is computed as `2^k e^r` with `k = round(x log2 e)` and `r = x - k ln 2`
//! (Cody-Waite split of `ln 2`), `e^r` by its degree-7 Taylor polynomial on `|r| <= ln 2 / 2`
//! (truncation below 5e-9 relative); `erf` by Abramowitz & Stegun 7.1.26 (Handbook of
//! Mathematical Functions, 1964: absolute error below 1.5e-7), which costs one `exp` and one
//! division. The tests compare each with `f64` references.

// `gemm::gemm` takes raw pointers and strides, the SIMD variants and micro-kernels are
// `#[target_feature]` functions, callable only after checking that the CPU has the feature,
// and the micro-kernels load and store through pointers into slices checked up front: all
// need `unsafe`.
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

/// Largest reduction depth of one block of a [`PackedRhs`] product (`k` is cut into equal
/// blocks of at most this): a `KC x NR` micro-panel of the packed weights (48 KB at NR = 32)
/// is read by every row panel of a task while it is hot in L1/L2, and ViT-S's `k = 384`
/// products need a single pass over `C`.
const KC: usize = 384;
/// Row panels of a task, at most (so its `MC x KC` block of `A` stays in L2).
const MAX_PANELS_PER_TASK: usize = 16;
/// The largest `MR x NR` tile of any micro-kernel (the scratch tile of the edges).
const MAX_TILE: usize = 12 * 32;

/// The micro-kernel a [`PackedRhs`] was laid out for, chosen once at packing time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum GemmLevel {
    /// 12 x 32 tiles, two `zmm` registers per row (AVX-512F).
    Avx512,
    /// 6 x 16 tiles, two `ymm` registers per row (AVX2 + FMA).
    Avx2,
    /// No micro-kernel: the `gemm` crate's [`matmul_into`] on the row-major weights.
    Baseline,
}

impl GemmLevel {
    /// The best level this CPU supports.
    pub(crate) fn detect() -> Self {
        [Self::Avx512, Self::Avx2]
            .into_iter()
            .find(|l| l.supported())
            .unwrap_or(Self::Baseline)
    }

    /// Whether this CPU can run the level's micro-kernel.
    pub(crate) fn supported(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            Self::Baseline => true,
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Panel width `NR` of the packed weights (0: not packed in panels).
    fn nr(self) -> usize {
        match self {
            Self::Avx512 => Avx512Tile::NR,
            Self::Avx2 => Avx2Tile::NR,
            Self::Baseline => 0,
        }
    }
}

/// A frozen right-hand side `W` (`k x n`) laid out once for repeated products `C (+)= A W`.
///
/// The layout follows Goto & van de Geijn, "Anatomy of high-performance matrix
/// multiplication" (ACM TOMS 34(3), 2008) and the BLIS micro-kernel design (Van Zee & van de
/// Geijn, ACM TOMS 41(3), 2015): `W` is cut into equal blocks of at most [`KC`] rows, each
/// block into column panels `NR` wide (the last one zero-padded), each panel stored row after
/// row (`KC x NR` contiguous floats). A product reads `A` in place (its rows must be
/// contiguous, otherwise it is copied once), splits its rows into tasks of `MR`-row panels
/// and runs an `MR x NR` register-blocked micro-kernel (broadcast one `A` element,
/// multiply-add it with the `NR` weights of that row into `MR x NR` accumulators) over every
/// (row panel, column panel) pair, adding onto `C`. Each block of `k` is summed in order of
/// `k` from zero (one fused multiply-add a term) and then added to `C`, block after block:
/// the same sum in the same order whatever the thread count, and a small partial sum rounded
/// once onto a large `C` (the residual stream) per block rather than once per term.
#[derive(Debug, Clone)]
pub(crate) struct PackedRhs {
    k: usize,
    n: usize,
    /// Depth of the blocks of `k` (the last may be shorter).
    kc: usize,
    /// Checked to be supported by this CPU when packed (the micro-kernels rely on it).
    level: GemmLevel,
    /// The panels, or `W` row-major for [`GemmLevel::Baseline`].
    data: Vec<f32>,
}

impl PackedRhs {
    /// Pack `rhs` (`k x n`, any strides) for the best micro-kernel of this CPU.
    pub(crate) fn new(k: usize, n: usize, rhs: Mat<'_>) -> Self {
        Self::with_level(k, n, rhs, GemmLevel::detect())
    }

    /// Pack `rhs` for `level`, or for the baseline if this CPU cannot run it.
    pub(crate) fn with_level(k: usize, n: usize, rhs: Mat<'_>, level: GemmLevel) -> Self {
        assert!(rhs.holds(k, n), "PackedRhs: rhs out of bounds");
        let level = if level.supported() {
            level
        } else {
            GemmLevel::Baseline
        };
        let at = |p: usize, j: usize| rhs.data[p * rhs.row_stride + j * rhs.col_stride];
        let nr = level.nr();
        let kc_step = k.div_ceil(k.div_ceil(KC).max(1)).max(1);
        let data = if nr == 0 {
            (0..k * n).map(|e| at(e / n, e % n)).collect()
        } else {
            let panels = n.div_ceil(nr);
            let mut data = Vec::with_capacity(k * panels * nr);
            for k0 in (0..k).step_by(kc_step) {
                let kc = kc_step.min(k - k0);
                for j0 in (0..panels).map(|j| j * nr) {
                    for p in k0..k0 + kc {
                        data.extend((j0..j0 + nr).map(|j| if j < n { at(p, j) } else { 0.0 }));
                    }
                }
            }
            data
        };
        Self {
            k,
            n,
            kc: kc_step,
            level,
            data,
        }
    }

    /// Rows `k` of `W`.
    pub(crate) fn k(&self) -> usize {
        self.k
    }

    /// Columns `n` of `W`.
    pub(crate) fn n(&self) -> usize {
        self.n
    }

    /// The micro-kernel in use.
    #[cfg(test)]
    pub(crate) fn level(&self) -> GemmLevel {
        self.level
    }

    /// `dst = lhs W`, or `dst += lhs W` with `accumulate`: `lhs` `m x k` (any strides), `dst`
    /// `m` rows of `n` that are `dst_stride >= n` apart (only those are written). With
    /// [`Threads::Auto`] products large enough run on the current rayon pool, split over
    /// blocks of rows.
    #[allow(clippy::too_many_arguments)] // a GEMM's shape, operands and output, as in BLAS
    pub(crate) fn matmul_into(
        &self,
        m: usize,
        lhs: Mat<'_>,
        dst: &mut [f32],
        dst_stride: usize,
        accumulate: bool,
        threads: Threads,
    ) {
        let (n, k) = (self.n, self.k);
        let dst_len = if m == 0 || n == 0 {
            Some(0)
        } else {
            (m - 1)
                .checked_mul(dst_stride)
                .and_then(|l| l.checked_add(n))
        };
        assert!(
            lhs.holds(m, k) && dst_stride >= n && dst_len.is_some_and(|len| len <= dst.len()),
            "PackedRhs::matmul_into operands out of bounds"
        );
        if m == 0 || n == 0 {
            return;
        }
        let dst = &mut dst[..dst_len.unwrap_or(0)];
        if !accumulate {
            for row in dst.chunks_mut(dst_stride) {
                row[..n].fill(0.0);
            }
        }
        if k == 0 {
            return;
        }
        let copy: Vec<f32>;
        let lhs = if lhs.col_stride == 1 || self.level == GemmLevel::Baseline {
            lhs
        } else {
            copy = (0..m * k)
                .map(|e| lhs.data[(e / k) * lhs.row_stride + (e % k) * lhs.col_stride])
                .collect();
            Mat::rows(&copy, k)
        };
        match self.level {
            GemmLevel::Avx512 => self.run::<Avx512Tile>(m, lhs, dst, dst_stride, threads),
            GemmLevel::Avx2 => self.run::<Avx2Tile>(m, lhs, dst, dst_stride, threads),
            GemmLevel::Baseline => matmul_into(
                m,
                n,
                k,
                lhs,
                Mat::rows(&self.data, n),
                dst,
                dst_stride,
                true,
                threads,
            ),
        }
    }

    /// The panel product with micro-kernel `T`, in tasks of up to [`MAX_PANELS_PER_TASK`]
    /// row panels; on the pool at least three tasks per thread, so that a small batch (ViT-S
    /// at 224x308: 30 row panels of 12) splits evenly over the threads.
    fn run<T: Tile>(
        &self,
        m: usize,
        lhs: Mat<'_>,
        dst: &mut [f32],
        dst_stride: usize,
        threads: Threads,
    ) {
        let pool = rayon::current_num_threads();
        let parallel = threads == Threads::Auto && pool > 1 && m * self.n * self.k >= 1 << 18;
        let max_rows = T::MR * MAX_PANELS_PER_TASK;
        let task_rows = if parallel {
            m.div_ceil(T::MR)
                .div_ceil(3 * pool)
                .clamp(1, MAX_PANELS_PER_TASK)
                * T::MR
        } else {
            max_rows
        };
        let task = |(t, c): (usize, &mut [f32])| {
            let r0 = t * task_rows;
            self.rows_block::<T>(r0, task_rows.min(m - r0), lhs, c, dst_stride);
        };
        if parallel {
            use rayon::prelude::*;
            dst.par_chunks_mut(task_rows * dst_stride)
                .enumerate()
                .for_each(task);
        } else {
            dst.chunks_mut(task_rows * dst_stride)
                .enumerate()
                .for_each(task);
        }
    }

    /// `c (+)= lhs[r0 .. r0 + mc] W`, `c` holding those `mc` rows at stride `ldc`, `lhs`
    /// contiguous along its rows (`col_stride == 1`). Full row panels are read in place;
    /// the last, short one through a zero-padded copy.
    fn rows_block<T: Tile>(&self, r0: usize, mc: usize, lhs: Mat<'_>, c: &mut [f32], ldc: usize) {
        let (n, k, mr, nr) = (self.n, self.k, T::MR, T::NR);
        let lda = lhs.row_stride;
        let panels = n.div_ceil(nr);
        let (full, rest) = (mc / mr, mc % mr);
        let mut edge = vec![0.0f32; if rest > 0 { mr * self.kc } else { 0 }];
        for k0 in (0..k).step_by(self.kc) {
            let kc = self.kc.min(k - k0);
            for (r, dst) in edge.chunks_exact_mut(kc).take(rest).enumerate() {
                let row = (r0 + full * mr + r) * lda + k0;
                dst.copy_from_slice(&lhs.data[row..row + kc]);
            }
            for j in 0..panels {
                let b = &self.data[k0 * panels * nr + j * kc * nr..][..kc * nr];
                let cols = nr.min(n - j * nr);
                for i in 0..full + usize::from(rest > 0) {
                    let (a, a_stride, rows) = if i < full {
                        (&lhs.data[(r0 + i * mr) * lda + k0..], lda, mr)
                    } else {
                        (&edge[..], kc, rest)
                    };
                    let at = i * mr * ldc + j * nr;
                    if rows == mr && cols == nr {
                        // SAFETY: `self.level` was checked to run on this CPU when packed,
                        // and it selected `T`.
                        unsafe { T::tile(kc, a, a_stride, b, &mut c[at..], ldc) };
                    } else {
                        // An edge: through a full scratch tile.
                        let mut tmp = [0.0f32; MAX_TILE];
                        for r in 0..rows {
                            tmp[r * nr..r * nr + cols].copy_from_slice(&c[at + r * ldc..][..cols]);
                        }
                        // SAFETY: as above.
                        unsafe { T::tile(kc, a, a_stride, b, &mut tmp, nr) };
                        for r in 0..rows {
                            c[at + r * ldc..][..cols].copy_from_slice(&tmp[r * nr..r * nr + cols]);
                        }
                    }
                }
            }
        }
    }
}

/// An `MR x NR` register-blocked micro-kernel.
trait Tile {
    const MR: usize;
    const NR: usize;
    /// `c[r * ldc + j] += sum_p a[r * lda + p] * b[p * NR + j]` for `r < MR`, `j < NR`,
    /// `p < kc` (the sum taken in order of `p` from zero, then added to `c`).
    ///
    /// # Safety
    /// The CPU must have the kernel's target features. (Slice bounds are checked inside.)
    unsafe fn tile(kc: usize, a: &[f32], lda: usize, b: &[f32], c: &mut [f32], ldc: usize);
}

struct Avx512Tile;
struct Avx2Tile;

impl Tile for Avx512Tile {
    const MR: usize = 12;
    const NR: usize = 32;
    unsafe fn tile(kc: usize, a: &[f32], lda: usize, b: &[f32], c: &mut [f32], ldc: usize) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the caller guarantees AVX-512F.
        unsafe {
            simd::tile_avx512(kc, a, lda, b, c, ldc)
        };
        #[cfg(not(target_arch = "x86_64"))]
        unreachable!(
            "AVX-512 level on another architecture ({kc}, {a:?}, {lda}, {b:?}, {c:?}, {ldc})"
        );
    }
}

impl Tile for Avx2Tile {
    const MR: usize = 6;
    const NR: usize = 16;
    unsafe fn tile(kc: usize, a: &[f32], lda: usize, b: &[f32], c: &mut [f32], ldc: usize) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the caller guarantees AVX2 and FMA.
        unsafe {
            simd::tile_avx2(kc, a, lda, b, c, ldc)
        };
        #[cfg(not(target_arch = "x86_64"))]
        unreachable!(
            "AVX2 level on another architecture ({kc}, {a:?}, {lda}, {b:?}, {c:?}, {ldc})"
        );
    }
}

/// The x86-64 micro-kernels. Each checks its slices up front; the loads and stores then go
/// through pointers into those checked ranges.
#[cfg(target_arch = "x86_64")]
mod simd {
    use std::arch::x86_64::*;

    const MR512: usize = <super::Avx512Tile as super::Tile>::MR;
    const MR256: usize = <super::Avx2Tile as super::Tile>::MR;

    /// [`super::Tile::tile`] for 12 x 32 tiles with AVX-512F: 24 `zmm` accumulators, two
    /// weight registers, one broadcast.
    #[target_feature(enable = "avx512f")]
    pub(super) fn tile_avx512(
        kc: usize,
        a: &[f32],
        lda: usize,
        b: &[f32],
        c: &mut [f32],
        ldc: usize,
    ) {
        const NR: usize = 32;
        let (b, _) = b.as_chunks::<NR>();
        let a_len = (MR512 - 1).checked_mul(lda).and_then(|l| l.checked_add(kc));
        assert!(
            a_len.is_some_and(|l| l <= a.len())
                && b.len() >= kc
                && ldc >= NR
                && c.len() >= (MR512 - 1) * ldc + NR,
            "tile_avx512: operands out of bounds"
        );
        let cp = c.as_mut_ptr();
        let mut acc = [[_mm512_setzero_ps(); 2]; MR512];
        let ap = a.as_ptr();
        for (p, bp) in b[..kc].iter().enumerate() {
            // SAFETY: `bp` is an array of 32 floats: two loads of 16.
            let (b0, b1) = unsafe {
                (
                    _mm512_loadu_ps(bp.as_ptr()),
                    _mm512_loadu_ps(bp.as_ptr().add(16)),
                )
            };
            for (r, row) in acc.iter_mut().enumerate() {
                // SAFETY: `r * lda + p <= (MR512 - 1) * lda + kc - 1`, inside `a` (asserted).
                let av = _mm512_set1_ps(unsafe { *ap.add(r * lda + p) });
                row[0] = _mm512_fmadd_ps(av, b0, row[0]);
                row[1] = _mm512_fmadd_ps(av, b1, row[1]);
            }
        }
        for (r, row) in acc.iter().enumerate() {
            // SAFETY: row `r < MR` of the tile, 32 floats from `r * ldc`, lies in `c`
            // (asserted above).
            unsafe {
                let (lo, hi) = (cp.add(r * ldc), cp.add(r * ldc + 16));
                _mm512_storeu_ps(lo, _mm512_add_ps(_mm512_loadu_ps(lo), row[0]));
                _mm512_storeu_ps(hi, _mm512_add_ps(_mm512_loadu_ps(hi), row[1]));
            }
        }
    }

    /// [`super::Tile::tile`] for 6 x 16 tiles with AVX2 + FMA: 12 `ymm` accumulators, two
    /// weight registers, one broadcast.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn tile_avx2(
        kc: usize,
        a: &[f32],
        lda: usize,
        b: &[f32],
        c: &mut [f32],
        ldc: usize,
    ) {
        const NR: usize = 16;
        let (b, _) = b.as_chunks::<NR>();
        let a_len = (MR256 - 1).checked_mul(lda).and_then(|l| l.checked_add(kc));
        assert!(
            a_len.is_some_and(|l| l <= a.len())
                && b.len() >= kc
                && ldc >= NR
                && c.len() >= (MR256 - 1) * ldc + NR,
            "tile_avx2: operands out of bounds"
        );
        let cp = c.as_mut_ptr();
        let mut acc = [[_mm256_setzero_ps(); 2]; MR256];
        let ap = a.as_ptr();
        for (p, bp) in b[..kc].iter().enumerate() {
            // SAFETY: `bp` is an array of 16 floats: two loads of 8.
            let (b0, b1) = unsafe {
                (
                    _mm256_loadu_ps(bp.as_ptr()),
                    _mm256_loadu_ps(bp.as_ptr().add(8)),
                )
            };
            for (r, row) in acc.iter_mut().enumerate() {
                // SAFETY: `r * lda + p <= (MR256 - 1) * lda + kc - 1`, inside `a` (asserted).
                let av = _mm256_set1_ps(unsafe { *ap.add(r * lda + p) });
                row[0] = _mm256_fmadd_ps(av, b0, row[0]);
                row[1] = _mm256_fmadd_ps(av, b1, row[1]);
            }
        }
        for (r, row) in acc.iter().enumerate() {
            // SAFETY: row `r < MR` of the tile, 16 floats from `r * ldc`, lies in `c`
            // (asserted above).
            unsafe {
                let (lo, hi) = (cp.add(r * ldc), cp.add(r * ldc + 8));
                _mm256_storeu_ps(lo, _mm256_add_ps(_mm256_loadu_ps(lo), row[0]));
                _mm256_storeu_ps(hi, _mm256_add_ps(_mm256_loadu_ps(hi), row[1]));
            }
        }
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

    /// Deterministic values in about [-1, 1).
    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    /// Every level this CPU can run (each test below runs them all).
    fn levels() -> Vec<GemmLevel> {
        [GemmLevel::Avx512, GemmLevel::Avx2, GemmLevel::Baseline]
            .into_iter()
            .filter(|l| l.supported())
            .collect()
    }

    /// `C (+)= A W` with a packed `W` against an `f64` reference: `A` with a row stride past
    /// its `k` columns, `C` with a stride past its `n` columns (the gap must stay untouched).
    fn check_packed(
        level: GemmLevel,
        m: usize,
        n: usize,
        k: usize,
        accumulate: bool,
        threads: Threads,
    ) {
        let (lda, ldc) = (k + 3, n + 5);
        let a = values(m.max(1) * lda, 1 + m as u64);
        let w = values(k * n, 2 + n as u64);
        let c0 = values(m * ldc, 3 + k as u64);
        let packed = PackedRhs::with_level(k, n, Mat::rows(&w, n), level);
        assert_eq!(packed.level(), level);
        let mut c = c0.clone();
        let lhs = Mat {
            data: &a,
            row_stride: lda,
            col_stride: 1,
        };
        packed.matmul_into(m, lhs, &mut c, ldc, accumulate, threads);
        for i in 0..m {
            for j in 0..ldc {
                let got = c[i * ldc + j] as f64;
                if j >= n {
                    assert_eq!(got, c0[i * ldc + j] as f64, "{level:?} wrote past n");
                    continue;
                }
                let mut want = if accumulate {
                    c0[i * ldc + j] as f64
                } else {
                    0.0
                };
                let mut scale = want.abs();
                for p in 0..k {
                    let t = a[i * lda + p] as f64 * w[p * n + j] as f64;
                    want += t;
                    scale += t.abs();
                }
                assert!(
                    (got - want).abs() <= 1e-6 * scale + 1e-30,
                    "{level:?} m {m} n {n} k {k} acc {accumulate} ({i}, {j}): {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn packed_gemm_matches_f64_over_odd_shapes() {
        let shapes = [
            (1, 1, 1),
            (1, 7, 1),
            (5, 3, 2),
            (11, 31, 1),
            (13, 33, 17),
            (7, 15, 300),
            (25, 65, 257),
            (37, 97, 513),
            (12, 32, 256),
            (6, 16, 64),
            (0, 5, 3),
            (4, 0, 3),
            (3, 4, 0),
        ];
        for level in levels() {
            for &(m, n, k) in &shapes {
                for accumulate in [false, true] {
                    check_packed(level, m, n, k, accumulate, Threads::One);
                }
            }
        }
    }

    #[test]
    fn packed_gemm_on_the_pool_gives_the_single_thread_bits()
    -> Result<(), rayon::ThreadPoolBuildError> {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build()?;
        let (m, n, k) = (353, 200, 390);
        let a = values(m * k, 7);
        let w = values(k * n, 8);
        let c0 = values(m * n, 9);
        for level in levels() {
            let packed = PackedRhs::with_level(k, n, Mat::rows(&w, n), level);
            let mut one = c0.clone();
            packed.matmul_into(m, Mat::rows(&a, k), &mut one, n, true, Threads::One);
            let mut many = c0.clone();
            pool.install(|| {
                packed.matmul_into(m, Mat::rows(&a, k), &mut many, n, true, Threads::Auto)
            });
            if level != GemmLevel::Baseline {
                assert_eq!(one, many, "{level:?}");
            }
            pool.install(|| check_packed(level, m, n, k, true, Threads::Auto));
            pool.install(|| check_packed(level, 97, 1536, 384, false, Threads::Auto));
        }
        Ok(())
    }

    #[test]
    fn packed_gemm_reads_a_transposed_rhs_and_a_short_last_row() {
        // W given as the transpose of a [n, k] matrix (the checkpoint's [out, in]); dst holds
        // only `n` floats in its last row.
        let (m, n, k) = (14, 35, 9);
        let w_t = values(n * k, 4);
        let a = values(m * k, 5);
        for level in levels() {
            let packed = PackedRhs::with_level(k, n, Mat::transposed(&w_t, k), level);
            let stride = n + 2;
            let mut c = vec![0.5f32; (m - 1) * stride + n];
            packed.matmul_into(m, Mat::rows(&a, k), &mut c, stride, true, Threads::One);
            for i in 0..m {
                for j in 0..n {
                    let want: f64 = 0.5
                        + (0..k)
                            .map(|p| a[i * k + p] as f64 * w_t[j * k + p] as f64)
                            .sum::<f64>();
                    assert!((c[i * stride + j] as f64 - want).abs() < 1e-5, "{level:?}");
                }
            }
        }
    }

    /// Timing, not a check: `cargo test --release -p adacrop-model --lib -- --ignored
    /// --nocapture packed_gemm_speed` prints GFLOP/s of ViT-S's four projections at batch 1
    /// and 16 (224x308: 353 tokens an image) on the global pool, packed against the `gemm`
    /// crate's [`matmul_into`] on the same `[in, out]` weights.
    #[test]
    #[ignore]
    fn packed_gemm_speed() {
        for images in [1usize, 16] {
            let m = 353 * images;
            for (name, k, n) in [
                ("qkv", 384, 1152),
                ("proj", 384, 384),
                ("fc1", 384, 1536),
                ("fc2", 1536, 384),
            ] {
                let a = values(m * k, 1);
                let w = values(k * n, 2);
                let mut c = vec![0.0f32; m * n];
                let packed = PackedRhs::new(k, n, Mat::rows(&w, n));
                let reps = (4 * 353 * 16 / m).max(2);
                let time = |f: &mut dyn FnMut()| {
                    f();
                    let start = std::time::Instant::now();
                    for _ in 0..reps {
                        f();
                    }
                    2.0 * (m * n * k) as f64 * reps as f64 / start.elapsed().as_secs_f64() / 1e9
                };
                let ours = time(&mut || {
                    packed.matmul_into(m, Mat::rows(&a, k), &mut c, n, true, Threads::Auto)
                });
                let crate_ = time(&mut || {
                    matmul_into(
                        m,
                        n,
                        k,
                        Mat::rows(&a, k),
                        Mat::rows(&w, n),
                        &mut c,
                        n,
                        true,
                        Threads::Auto,
                    )
                });
                println!(
                    "{images:2} images {name:4} {m}x{n}x{k}: packed {ours:6.1} GFLOP/s ({:?}), gemm crate {crate_:6.1}",
                    packed.level()
                );
            }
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
