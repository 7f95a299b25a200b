//! The DINOv2 forward pass on plain `f32` slices for the CPU: the same network as
//! [`super::vit`], laid out once for inference instead of through burn's generic tensor ops.
//!
//! - **Weights** are frozen, so what can be folded is folded at load time: the attention scale
//!   `1 / sqrt(head_dim)` into the query rows of the fused qkv projection (exact for the
//!   power-of-two scale of every 64-wide head), LayerScale `gamma` into the rows of the output
//!   projection and of the MLP's second layer (`gamma * (x W^T + b) = x (diag(gamma) W)^T +
//!   gamma * b`). Every weight is then packed once, as the right-hand side `W^T` (`[in, out]`)
//!   of [`linalg::PackedRhs`]: column panels for the micro-kernel of the CPU found at load
//!   time (AVX-512 or AVX2+FMA), so no product repacks it.
//! - **Biases** are written into the output buffer first and the GEMM accumulates onto them;
//!   the residual adds are GEMMs accumulating onto the residual stream itself.
//! - **Attention** runs per (image, head) in parallel: for blocks of [`QUERY_BLOCK`] queries,
//!   scores `Q K^T` (read straight out of the qkv buffer with its strides), a row softmax, and
//!   `S V`; the score buffer is one query block against all keys of one head, never the whole
//!   score tensor of the batch.
//! - **Elementwise** passes (LayerNorm, GELU, softmax) are [`crate::linalg`]'s, vectorised for
//!   the CPU found at run time; they run over rows in parallel.
//!
//! The token order, and so every sum, is that of the reference (CLS, registers, patches in
//! row-major order). `tests/dinov2_parity.rs` holds this path to the PyTorch fixtures.

use std::collections::BTreeMap;

use rayon::prelude::*;

use super::Dinov2Error;
use super::arch::{Dinov2Arch, MlpKind};
use super::weights::{RawTensor, block_key, take_param};
use crate::linalg::{self, Mat, PackedRhs, Threads};

/// Queries per block of the attention's score buffer.
const QUERY_BLOCK: usize = 128;
/// Rows per task of the row-parallel elementwise passes.
const ROW_CHUNK: usize = 16;

/// `y = x W^T + b` at load time: `W` is `[out, in]` row-major as in the checkpoint, until
/// [`Dense::freeze`] packs it into a [`Linear`].
#[derive(Debug, Clone)]
struct Dense {
    weight: Vec<f32>,
    bias: Vec<f32>,
    inp: usize,
    out: usize,
}

impl Dense {
    /// Pack `W^T` (`[in, out]`, read in place from the `[out, in]` weights) for the GEMM,
    /// after every fold.
    fn freeze(self) -> Linear {
        let w_t = Mat {
            data: &self.weight,
            row_stride: 1,
            col_stride: self.inp,
        };
        Linear {
            weight: PackedRhs::new(self.inp, self.out, w_t),
            bias: self.bias,
        }
    }

    /// Scale output row `start + i` (its weights and bias) by `factor[i]`.
    fn scale_rows(&mut self, start: usize, factor: &[f32]) {
        for (i, &f) in factor.iter().enumerate() {
            let row = start + i;
            for w in &mut self.weight[row * self.inp..(row + 1) * self.inp] {
                *w *= f;
            }
            self.bias[row] *= f;
        }
    }
}

/// A frozen `y = x W^T + b`, `W^T` packed once for the GEMM.
#[derive(Debug, Clone)]
struct Linear {
    weight: PackedRhs,
    bias: Vec<f32>,
}

impl Linear {
    fn inp(&self) -> usize {
        self.weight.k()
    }

    fn out(&self) -> usize {
        self.weight.n()
    }

    /// `dst[r, :out] (+)= x[r, :] W^T + b` for `m` rows of `x` (`inp` wide, `x_stride`
    /// apart), into rows of `dst` `stride` apart. With `accumulate` the product and bias are
    /// added to `dst`, otherwise they replace it.
    fn apply(
        &self,
        m: usize,
        (x, x_stride): (&[f32], usize),
        dst: &mut [f32],
        stride: usize,
        accumulate: bool,
    ) {
        let out = self.out();
        for row in dst.chunks_mut(stride).take(m) {
            if accumulate {
                linalg::add_assign(&mut row[..out], &self.bias);
            } else {
                row[..out].copy_from_slice(&self.bias);
            }
        }
        let x = Mat {
            data: x,
            row_stride: x_stride,
            col_stride: 1,
        };
        self.weight
            .matmul_into(m, x, dst, stride, true, Threads::Auto);
    }
}

#[derive(Debug, Clone)]
struct Norm {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

#[derive(Debug, Clone)]
enum Mlp {
    Gelu { fc1: Linear, fc2: Linear },
    SwiGlu { w12: Linear, w3: Linear },
}

#[derive(Debug, Clone)]
struct Block {
    norm1: Norm,
    /// Query rows pre-scaled by `1 / sqrt(head_dim)`.
    qkv: Linear,
    /// LayerScale 1 folded in.
    proj: Linear,
    norm2: Norm,
    /// LayerScale 2 folded into the last layer.
    mlp: Mlp,
}

/// The loaded network, CPU layout.
#[derive(Debug, Clone)]
pub(crate) struct CpuVit {
    arch: Dinov2Arch,
    /// CLS token plus its position embedding, `[D]`.
    cls: Vec<f32>,
    /// Register tokens, `[R, D]`.
    registers: Vec<f32>,
    /// Patch projection over flattened `[C, p, p]` patches.
    patch: Linear,
    blocks: Vec<Block>,
    norm: Norm,
}

struct Params<'a> {
    map: &'a mut BTreeMap<String, RawTensor>,
}

impl Params<'_> {
    fn raw(&mut self, key: &str) -> Result<RawTensor, Dinov2Error> {
        take_param(self.map, key)
    }

    fn vector(&mut self, key: &str) -> Result<Vec<f32>, Dinov2Error> {
        Ok(self.raw(key)?.data)
    }

    fn dense(&mut self, prefix: &str, bias: bool) -> Result<Dense, Dinov2Error> {
        let w = self.raw(&format!("{prefix}.weight"))?;
        let out = w.shape.first().copied().unwrap_or(0);
        let inp = w.data.len() / out.max(1);
        let bias = if bias {
            self.vector(&format!("{prefix}.bias"))?
        } else {
            vec![0.0; out]
        };
        Ok(Dense {
            weight: w.data,
            bias,
            inp,
            out,
        })
    }

    fn norm(&mut self, prefix: &str) -> Result<Norm, Dinov2Error> {
        Ok(Norm {
            weight: self.vector(&format!("{prefix}.weight"))?,
            bias: self.vector(&format!("{prefix}.bias"))?,
        })
    }
}

impl CpuVit {
    /// Build from our-name parameters (as produced by `weights::take_params`), without
    /// `pos_embed` (the caller keeps the grid).
    pub(crate) fn new(
        arch: Dinov2Arch,
        cls_pos: &[f32],
        mut map: BTreeMap<String, RawTensor>,
    ) -> Result<Self, Dinov2Error> {
        let mut p = Params { map: &mut map };
        let d = arch.dim;
        let mut cls = p.vector("cls_token")?;
        linalg::add_assign(&mut cls, cls_pos);
        let registers = if arch.registers > 0 {
            p.vector("register_tokens")?
        } else {
            Vec::new()
        };
        let patch = p.dense("patch_embed.proj", true)?.freeze();
        let scale = 1.0 / ((d / arch.heads) as f32).sqrt();
        let mut blocks = Vec::with_capacity(arch.depth);
        for i in 0..arch.depth {
            let k = |rest: &str| block_key(i, rest);
            let norm1 = p.norm(&k("norm1"))?;
            let mut qkv = p.dense(&k("attn.qkv"), arch.qkv_bias)?;
            qkv.scale_rows(0, &vec![scale; d]);
            let mut proj = p.dense(&k("attn.proj"), true)?;
            let norm2 = p.norm(&k("norm2"))?;
            let (mlp_in, mut mlp_out) = match arch.mlp {
                MlpKind::Gelu => (p.dense(&k("mlp.fc1"), true)?, p.dense(&k("mlp.fc2"), true)?),
                MlpKind::SwiGlu => (p.dense(&k("mlp.w12"), true)?, p.dense(&k("mlp.w3"), true)?),
            };
            if arch.layer_scale {
                proj.scale_rows(0, &p.vector(&k("ls1.gamma"))?);
                mlp_out.scale_rows(0, &p.vector(&k("ls2.gamma"))?);
            }
            let mlp = match arch.mlp {
                MlpKind::Gelu => Mlp::Gelu {
                    fc1: mlp_in.freeze(),
                    fc2: mlp_out.freeze(),
                },
                MlpKind::SwiGlu => Mlp::SwiGlu {
                    w12: mlp_in.freeze(),
                    w3: mlp_out.freeze(),
                },
            };
            blocks.push(Block {
                norm1,
                qkv: qkv.freeze(),
                proj: proj.freeze(),
                norm2,
                mlp,
            });
        }
        let norm = p.norm("norm")?;
        Ok(Self {
            arch,
            cls,
            registers,
            patch,
            blocks,
            norm,
        })
    }

    /// Encode a batch of `n` images `[n, 3, h, w]` (row-major `f32`) with position embeddings
    /// `pos` (`[(h / p) * (w / p), D]`); trailing rows/columns that do not fill a patch are
    /// dropped. Returns `[n, D, h / p, w / p]`, the patch tokens after the final LayerNorm.
    pub(crate) fn forward(
        &self,
        images: &[f32],
        (n, c, h, w): (usize, usize, usize, usize),
        pos: &[f32],
    ) -> Vec<f32> {
        let (p, d) = (self.arch.patch, self.arch.dim);
        let (gh, gw) = (h / p, w / p);
        let tokens = gh * gw;
        let first = 1 + self.arch.registers;
        let t = first + tokens;
        let rows = n * t;
        assert!(
            images.len() == n * c * h * w
                && pos.len() == tokens * d
                && self.patch.inp() == c * p * p,
            "DINOv2 CPU forward: inconsistent shapes"
        );

        // Patchify: token (i, r, col) gets the [C, p, p] pixels of its patch.
        let cpp = c * p * p;
        let mut patches = vec![0.0f32; n * tokens * cpp];
        patches
            .par_chunks_mut(gw * cpp)
            .enumerate()
            .for_each(|(row_of_patches, dst)| {
                let (img, gy) = (row_of_patches / gh, row_of_patches % gh);
                for gx in 0..gw {
                    for ch in 0..c {
                        for py in 0..p {
                            let src = ((img * c + ch) * h + gy * p + py) * w + gx * p;
                            let at = gx * cpp + (ch * p + py) * p;
                            dst[at..at + p].copy_from_slice(&images[src..src + p]);
                        }
                    }
                }
            });

        // Tokens: CLS (+ its position), registers, patch embeddings + positions.
        let mut x = vec![0.0f32; rows * d];
        for img in 0..n {
            let seq = &mut x[img * t * d..(img + 1) * t * d];
            seq[..d].copy_from_slice(&self.cls);
            seq[d..first * d].copy_from_slice(&self.registers);
            let body = &mut seq[first * d..];
            body.copy_from_slice(pos);
            self.patch.apply(
                tokens,
                (&patches[img * tokens * cpp..(img + 1) * tokens * cpp], cpp),
                body,
                d,
                true,
            );
        }
        drop(patches);

        let mut y = vec![0.0f32; rows * d];
        let mut qkv = vec![0.0f32; rows * 3 * d];
        let mut attn = vec![0.0f32; rows * d];
        let hidden = match &self.arch.mlp {
            MlpKind::Gelu => self.arch.mlp_hidden,
            MlpKind::SwiGlu => 2 * self.arch.mlp_hidden,
        };
        let mut h_buf = vec![0.0f32; rows * hidden];
        for block in &self.blocks {
            layer_norm_rows(&x, &mut y, d, &block.norm1, self.arch.layer_norm_eps);
            block.qkv.apply(rows, (&y, d), &mut qkv, 3 * d, false);
            self.attention(&qkv, &mut attn, n, t);
            block.proj.apply(rows, (&attn, d), &mut x, d, true);
            layer_norm_rows(&x, &mut y, d, &block.norm2, self.arch.layer_norm_eps);
            match &block.mlp {
                Mlp::Gelu { fc1, fc2 } => {
                    fc1.apply(rows, (&y, d), &mut h_buf, hidden, false);
                    h_buf
                        .par_chunks_mut(ROW_CHUNK * hidden)
                        .for_each(linalg::gelu_in_place);
                    fc2.apply(rows, (&h_buf, hidden), &mut x, d, true);
                }
                Mlp::SwiGlu { w12, w3 } => {
                    let half = hidden / 2;
                    w12.apply(rows, (&y, d), &mut h_buf, hidden, false);
                    // Gate in place into the first half of each row, then the product reads
                    // those halves with the row stride of the buffer.
                    h_buf.par_chunks_mut(hidden).for_each(|row| {
                        let (gate, up) = row.split_at_mut(half);
                        linalg::silu_gate(gate, up);
                    });
                    w3.apply(rows, (&h_buf, hidden), &mut x, d, true);
                }
            }
        }
        drop((qkv, attn, h_buf));

        // Final LayerNorm of the patch tokens, written channels-first.
        let mut out = vec![0.0f32; n * d * tokens];
        out.par_chunks_mut(d * tokens)
            .enumerate()
            .for_each(|(img, dst)| {
                let mut row = vec![0.0f32; d];
                for tok in 0..tokens {
                    let src = &x[(img * t + first + tok) * d..][..d];
                    linalg::layer_norm_row(
                        src,
                        &self.norm.weight,
                        &self.norm.bias,
                        self.arch.layer_norm_eps as f32,
                        &mut row,
                    );
                    for (ch, &v) in row.iter().enumerate() {
                        dst[ch * tokens + tok] = v;
                    }
                }
            });
        out
    }

    /// Multi-head self-attention of `n` sequences of `t` tokens: `qkv` `[n t, 3 D]` (queries
    /// pre-scaled) -> `out` `[n t, D]`, heads side by side as the reference concatenates them.
    fn attention(&self, qkv: &[f32], out: &mut [f32], n: usize, t: usize) {
        let d = self.arch.dim;
        let heads = self.arch.heads;
        let hd = d / heads;
        // One task per (image, head), each into its own `[t, hd]` slab, then interleaved.
        let mut slabs = vec![0.0f32; n * heads * t * hd];
        slabs
            .par_chunks_mut(t * hd)
            .enumerate()
            .for_each(|(task, slab)| {
                let (img, head) = (task / heads, task % heads);
                let seq = &qkv[img * t * 3 * d..(img + 1) * t * 3 * d];
                let q = &seq[head * hd..];
                let k = &seq[d + head * hd..];
                let v = &seq[2 * d + head * hd..];
                let mut scores = vec![0.0f32; QUERY_BLOCK.min(t) * t];
                for q0 in (0..t).step_by(QUERY_BLOCK) {
                    let m = QUERY_BLOCK.min(t - q0);
                    let s = &mut scores[..m * t];
                    linalg::matmul_into(
                        m,
                        t,
                        hd,
                        Mat {
                            data: &q[q0 * 3 * d..],
                            row_stride: 3 * d,
                            col_stride: 1,
                        },
                        Mat {
                            data: k,
                            row_stride: 1,
                            col_stride: 3 * d,
                        },
                        s,
                        t,
                        false,
                        Threads::One,
                    );
                    for row in s.chunks_mut(t) {
                        linalg::softmax_in_place(row);
                    }
                    linalg::matmul_into(
                        m,
                        hd,
                        t,
                        Mat::rows(s, t),
                        Mat {
                            data: v,
                            row_stride: 3 * d,
                            col_stride: 1,
                        },
                        &mut slab[q0 * hd..],
                        hd,
                        false,
                        Threads::One,
                    );
                }
            });
        out.par_chunks_mut(t * d)
            .enumerate()
            .for_each(|(img, seq)| {
                for head in 0..heads {
                    let slab = &slabs[(img * heads + head) * t * hd..][..t * hd];
                    for (tok, src) in slab.chunks_exact(hd).enumerate() {
                        seq[tok * d + head * hd..][..hd].copy_from_slice(src);
                    }
                }
            });
    }
}

/// `y = LayerNorm(x)` row by row (`d` wide), in parallel.
fn layer_norm_rows(x: &[f32], y: &mut [f32], d: usize, norm: &Norm, eps: f64) {
    y.par_chunks_mut(ROW_CHUNK * d)
        .zip(x.par_chunks(ROW_CHUNK * d))
        .for_each(|(ys, xs)| {
            for (yr, xr) in ys.chunks_exact_mut(d).zip(xs.chunks_exact(d)) {
                linalg::layer_norm_row(xr, &norm.weight, &norm.bias, eps as f32, yr);
            }
        });
}
