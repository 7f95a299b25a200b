//! The DINOv2 vision transformer forward pass in burn (inference only: frozen weights held as
//! plain tensors, linear weights stored transposed as `[in, out]`).

use std::collections::BTreeMap;

use burn::tensor::activation::{gelu, silu};
use burn::tensor::module::{attention, layer_norm};
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Device, Tensor, TensorData};

use super::Dinov2Error;
use super::arch::{Dinov2Arch, MlpKind};
use super::weights::{RawTensor, block_key, take_param};

/// A linear layer `y = x W^T + b`, with `W^T` stored.
#[derive(Debug, Clone)]
struct Linear {
    weight_t: Tensor<2>,
    bias: Option<Tensor<1>>,
}

impl Linear {
    /// # Shapes
    /// - `x`: `[M, in]` -> `[M, out]`
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let y = x.matmul(self.weight_t.clone());
        match &self.bias {
            Some(b) => y + b.clone().unsqueeze::<2>(),
            None => y,
        }
    }
}

#[derive(Debug, Clone)]
struct Norm {
    weight: Tensor<1>,
    bias: Tensor<1>,
}

#[derive(Debug, Clone)]
enum Mlp {
    Gelu {
        fc1: Linear,
        fc2: Linear,
    },
    SwiGlu {
        w12: Linear,
        w3: Linear,
        hidden: usize,
    },
}

#[derive(Debug, Clone)]
struct Block {
    norm1: Norm,
    qkv: Linear,
    proj: Linear,
    ls1: Option<Tensor<1>>,
    norm2: Norm,
    mlp: Mlp,
    ls2: Option<Tensor<1>>,
}

/// The loaded network.
#[derive(Debug, Clone)]
pub(crate) struct Vit {
    arch: Dinov2Arch,
    /// CLS token plus its position embedding, `[1, 1, D]`.
    cls: Tensor<3>,
    /// Register tokens (no position embedding), `[1, R, D]`.
    registers: Option<Tensor<3>>,
    /// Patch projection as a linear map over flattened `[C, p, p]` patches.
    patch: Linear,
    blocks: Vec<Block>,
    norm: Norm,
    device: Device,
}

struct Params<'a> {
    map: &'a mut BTreeMap<String, RawTensor>,
    device: &'a Device,
}

impl Params<'_> {
    fn raw(&mut self, key: &str) -> Result<RawTensor, Dinov2Error> {
        take_param(self.map, key)
    }

    fn vector(&mut self, key: &str) -> Result<Tensor<1>, Dinov2Error> {
        let t = self.raw(key)?;
        let n = t.data.len();
        Ok(Tensor::from_data(TensorData::new(t.data, [n]), self.device))
    }

    fn tokens(&mut self, key: &str) -> Result<Tensor<3>, Dinov2Error> {
        let t = self.raw(key)?;
        let shape = [t.shape[0], t.shape[1], t.shape[2]];
        Ok(Tensor::from_data(
            TensorData::new(t.data, shape),
            self.device,
        ))
    }

    /// A linear layer from a `[out, in...]` weight (trailing dims flattened) and optional bias.
    fn linear(&mut self, prefix: &str, bias: bool) -> Result<Linear, Dinov2Error> {
        let w = self.raw(&format!("{prefix}.weight"))?;
        let out = w.shape[0];
        let inp = w.data.len() / out.max(1);
        let weight = Tensor::<2>::from_data(TensorData::new(w.data, [out, inp]), self.device);
        let bias = if bias {
            Some(self.vector(&format!("{prefix}.bias"))?)
        } else {
            None
        };
        Ok(Linear {
            weight_t: weight.transpose(),
            bias,
        })
    }

    fn norm(&mut self, prefix: &str) -> Result<Norm, Dinov2Error> {
        Ok(Norm {
            weight: self.vector(&format!("{prefix}.weight"))?,
            bias: self.vector(&format!("{prefix}.bias"))?,
        })
    }
}

impl Vit {
    /// Build from our-name parameters (as produced by `weights::take_params`), without
    /// `pos_embed`: `cls_pos` is its CLS entry (the caller keeps the patch grid).
    pub(crate) fn new(
        arch: Dinov2Arch,
        cls_pos: &[f32],
        mut map: BTreeMap<String, RawTensor>,
        device: &Device,
    ) -> Result<Self, Dinov2Error> {
        let mut p = Params {
            map: &mut map,
            device,
        };
        let d = arch.dim;
        let cls_pos = Tensor::<3>::from_data(TensorData::new(cls_pos.to_vec(), [1, 1, d]), device);
        let cls = p.tokens("cls_token")? + cls_pos;
        let registers = if arch.registers > 0 {
            Some(p.tokens("register_tokens")?)
        } else {
            None
        };
        let patch = p.linear("patch_embed.proj", true)?;
        let mut blocks = Vec::with_capacity(arch.depth);
        for i in 0..arch.depth {
            let k = |rest: &str| block_key(i, rest);
            let mlp = match arch.mlp {
                MlpKind::Gelu => Mlp::Gelu {
                    fc1: p.linear(&k("mlp.fc1"), true)?,
                    fc2: p.linear(&k("mlp.fc2"), true)?,
                },
                MlpKind::SwiGlu => Mlp::SwiGlu {
                    w12: p.linear(&k("mlp.w12"), true)?,
                    w3: p.linear(&k("mlp.w3"), true)?,
                    hidden: arch.mlp_hidden,
                },
            };
            blocks.push(Block {
                norm1: p.norm(&k("norm1"))?,
                qkv: p.linear(&k("attn.qkv"), arch.qkv_bias)?,
                proj: p.linear(&k("attn.proj"), true)?,
                ls1: if arch.layer_scale {
                    Some(p.vector(&k("ls1.gamma"))?)
                } else {
                    None
                },
                norm2: p.norm(&k("norm2"))?,
                mlp,
                ls2: if arch.layer_scale {
                    Some(p.vector(&k("ls2.gamma"))?)
                } else {
                    None
                },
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
            device: device.clone(),
        })
    }

    /// Encode a batch.
    ///
    /// # Shapes
    /// - `images`: `[N, 3, H, W]` with `H, W >= patch`; trailing rows/columns that do not fill a
    ///   patch are dropped (as a stride-`p` convolution does)
    /// - `pos`: `[(H / p) * (W / p), D]` row-major
    /// - returns: `[N, D, H / p, W / p]`, the patch tokens after the final LayerNorm
    pub(crate) fn forward(&self, images: Tensor<4>, pos: &[f32]) -> Tensor<4> {
        let [n, c, h, w] = images.dims();
        let (p, d) = (self.arch.patch, self.arch.dim);
        let (gh, gw) = (h / p, w / p);
        let tokens = gh * gw;
        let pos =
            Tensor::<3>::from_data(TensorData::new(pos.to_vec(), [1, tokens, d]), &self.device);
        let images = if h != gh * p || w != gw * p {
            images.narrow(2, 0, gh * p).narrow(3, 0, gw * p)
        } else {
            images
        };
        // Patchify: [N, C, gh, p, gw, p] -> [N, gh, gw, C, p, p] (row-major token order, like
        // PyTorch's conv output flattened over (H, W)).
        let patches = images
            .reshape([n, c, gh, p, gw, p])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([n * tokens, c * p * p]);
        let x = self.patch.forward(patches).reshape([n, tokens, d]) + pos;
        let mut parts = vec![self.cls.clone().expand([n, 1, d])];
        if let Some(r) = &self.registers {
            parts.push(r.clone().expand([n, self.arch.registers, d]));
        }
        parts.push(x);
        let mut x = Tensor::cat(parts, 1);
        for block in &self.blocks {
            x = self.block(block, x);
        }
        let first = 1 + self.arch.registers;
        let patches = x.narrow(1, first, tokens);
        let out = layer_norm(
            patches,
            self.norm.weight.clone(),
            Some(self.norm.bias.clone()),
            self.arch.layer_norm_eps,
        );
        out.reshape([n, gh, gw, d]).permute([0, 3, 1, 2])
    }

    /// One pre-norm block: `x + ls1 * attn(norm1(x))`, then `x + ls2 * mlp(norm2(x))`.
    ///
    /// # Shapes
    /// - `x`: `[N, T, D]` -> `[N, T, D]`
    fn block(&self, b: &Block, x: Tensor<3>) -> Tensor<3> {
        let [n, t, d] = x.dims();
        let heads = self.arch.heads;
        let hd = d / heads;
        let eps = self.arch.layer_norm_eps;
        let y = layer_norm(
            x.clone(),
            b.norm1.weight.clone(),
            Some(b.norm1.bias.clone()),
            eps,
        );
        // [N*T, 3D] -> [N, T, 3, heads, hd] -> [3, N, heads, T, hd]
        let qkv = b
            .qkv
            .forward(y.reshape([n * t, d]))
            .reshape([n, t, 3, heads, hd])
            .permute([2, 0, 3, 1, 4]);
        let part = |i: usize| qkv.clone().narrow(0, i, 1).reshape([n, heads, t, hd]);
        let a = attention(
            part(0),
            part(1),
            part(2),
            None,
            None,
            AttentionModuleOptions::default(),
        );
        let a = b.proj.forward(a.swap_dims(1, 2).reshape([n * t, d]));
        let a = match &b.ls1 {
            Some(g) => a * g.clone().unsqueeze::<2>(),
            None => a,
        };
        let x = x + a.reshape([n, t, d]);
        let y = layer_norm(
            x.clone(),
            b.norm2.weight.clone(),
            Some(b.norm2.bias.clone()),
            eps,
        )
        .reshape([n * t, d]);
        let m = match &b.mlp {
            Mlp::Gelu { fc1, fc2 } => fc2.forward(gelu(fc1.forward(y))),
            Mlp::SwiGlu { w12, w3, hidden } => {
                let h = w12.forward(y);
                let gate = h.clone().narrow(1, 0, *hidden);
                let up = h.narrow(1, *hidden, *hidden);
                w3.forward(silu(gate) * up)
            }
        };
        let m = match &b.ls2 {
            Some(g) => m * g.clone().unsqueeze::<2>(),
            None => m,
        };
        x + m.reshape([n, t, d])
    }
}
