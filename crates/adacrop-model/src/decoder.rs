//! The paper's trainable keypoint decoder: two bilinear up-sampling conv blocks and a 1x1 head
//! that turn a frozen token grid `[N, D, h, w]` into three keypoint heatmaps `[N, 3, 4h, 4w]`,
//! plus its parameter groups ([`TrainableParts`]: what a training phase may update), AdaBN
//! ([`BatchNormScope`]) and parameter-count listings.
//!
//! Architecture for `D = 384` (the paper's ViT-S/14 width), parameter counts in parentheses:
//! - `block1` (590,336): bilinear x2 (half-pixel, PyTorch `align_corners=False`), conv3x3
//!   384->128 (no bias) + BN + ReLU, conv3x3 128->128 (no bias) + BN + ReLU;
//! - `block2` (110,848): bilinear x2, conv3x3 128->64 + BN + ReLU, conv3x3 64->64 + BN + ReLU;
//! - `head` (195): conv1x1 64->3 with bias, raw heatmaps (no activation).
//!
//! Output channel order: vanishing point, left intercept, right intercept (see [`crate::codec`]
//! for what each channel's peak means). Batch-norm running statistics are buffers, not
//! parameters, and are not counted.
//!
//! A decoder may carry, per keypoint, another trunk of the same architecture ([`Trunk`]: `vp`,
//! `left`, `right`) that gives that keypoint in place of the main trunk: the composition
//! `adacrop adapt` builds when a step's VP or one of its intercepts is better by the label-free
//! evidence than the kept model's while the rest of it is not
//! ([`KeypointDecoder::with_keypoint_of`]). A composed decoder's heatmaps have five channels:
//! VP, left and right intercept, each from its own trunk, then the VP of the left intercept's
//! trunk and that of the right intercept's trunk, through which the codec extends each
//! intercept's row line (see [`crate::codec`]), so that every decoded keypoint is its trunk's
//! exactly. A composed decoder is for inference: it is not trained further (`adacrop adapt`
//! refuses it as a source). Its trunks' parameters sit under `vp.`, `left.` and `right.` in the
//! checkpoint, and the decoder config's `vp_trunk`, `left_trunk` and `right_trunk` say which
//! are there.

use crate::conv::{conv3x3, up_conv3x3};
use crate::norm::batch_norm_relu;
use burn::config::Config;
use burn::module::{Module, ModuleVisitor, Param, ParamId, RunningState};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// Number of keypoints (heatmap channels): vanishing point, left intercept, right intercept.
pub const NUM_KEYPOINTS: usize = 3;

/// Total up-sampling factor of the decoder: heatmaps are 4x the token grid in each dimension.
pub const UPSAMPLE: usize = 4;

/// Configuration of the [`KeypointDecoder`].
#[derive(Config, Debug, PartialEq)]
pub struct KeypointDecoderConfig {
    /// Feature width D of the encoder tokens (384 for ViT-S/14 and the built-in encoder).
    #[config(default = 384)]
    pub in_channels: usize,
    /// Channels of up-sampling block 1 (paper: 128).
    #[config(default = 128)]
    pub block1_channels: usize,
    /// Channels of up-sampling block 2 (paper: 64).
    #[config(default = 64)]
    pub block2_channels: usize,
    /// Number of output heatmaps (3: VP, left, right).
    #[config(default = 3)]
    pub num_keypoints: usize,
    /// Batch-norm epsilon (PyTorch default 1e-5).
    #[config(default = 1e-5)]
    pub bn_epsilon: f64,
    /// Batch-norm running-statistics momentum (PyTorch default 0.1).
    #[config(default = 0.1)]
    pub bn_momentum: f64,
    /// A trunk of its own computes the VP heatmap ([`Trunk`]); `false` for every decoder that
    /// training creates.
    #[config(default = false)]
    pub vp_trunk: bool,
    /// A trunk of its own computes the left intercept's heatmaps (and the VP its row line runs
    /// through); `false` for every decoder that training creates.
    #[config(default = false)]
    pub left_trunk: bool,
    /// The same for the right intercept.
    #[config(default = false)]
    pub right_trunk: bool,
}

/// One up-sampling block: bilinear x2, then twice (conv3x3 without bias, batch norm, ReLU).
#[derive(Module, Debug)]
pub struct UpBlock {
    /// First 3x3 convolution (`in -> out`, no bias).
    pub conv1: Conv2d,
    /// Batch norm after `conv1`.
    pub bn1: BatchNorm,
    /// Second 3x3 convolution (`out -> out`, no bias).
    pub conv2: Conv2d,
    /// Batch norm after `conv2`.
    pub bn2: BatchNorm,
}

impl UpBlock {
    fn new(
        channels_in: usize,
        channels_out: usize,
        config: &KeypointDecoderConfig,
        device: &Device,
    ) -> Self {
        let conv = |cin: usize| {
            Conv2dConfig::new([cin, channels_out], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .with_bias(false)
                .init(device)
        };
        let bn = || {
            BatchNormConfig::new(channels_out)
                .with_epsilon(config.bn_epsilon)
                .with_momentum(config.bn_momentum)
                .init(device)
        };
        Self {
            conv1: conv(channels_in),
            bn1: bn(),
            conv2: conv(channels_out),
            bn2: bn(),
        }
    }

    /// Apply the block.
    ///
    /// # Shapes
    /// - `x`: `[N, C_in, h, w]`
    /// - returns: `[N, C_out, 2h, 2w]`
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = batch_norm_relu(&self.bn1, self.apply_conv1(x));
        batch_norm_relu(&self.bn2, self.apply_conv2(x))
    }

    /// The up-sampling and `conv1` as one op, [`up_conv3x3`], faster than burn's
    /// `interpolate` + `Conv2d` on flex (the module keeps burn's `Conv2d` for its parameter and
    /// checkpoint layout).
    fn apply_conv1(&self, x: Tensor<4>) -> Tensor<4> {
        up_conv3x3(x, self.conv1.weight.val())
    }

    /// `conv2` through [`conv3x3`].
    fn apply_conv2(&self, x: Tensor<4>) -> Tensor<4> {
        conv3x3(x, self.conv2.weight.val())
    }

    /// Replace both batch norms' running statistics by those of the block's inputs `xs` (each
    /// `[N_i, C_in, h, w]`, all batches together), layer by layer; returns the block's outputs.
    fn with_statistics_of(mut self, xs: Vec<Tensor<4>>) -> (Self, Vec<Tensor<4>>) {
        let ys: Vec<Tensor<4>> = xs.into_iter().map(|x| self.apply_conv1(x)).collect();
        self.bn1 = with_running_statistics(self.bn1, &ys);
        let zs: Vec<Tensor<4>> = ys
            .into_iter()
            .map(|y| self.apply_conv2(relu(self.bn1.forward(y))))
            .collect();
        self.bn2 = with_running_statistics(self.bn2, &zs);
        let out = zs.into_iter().map(|z| relu(self.bn2.forward(z))).collect();
        (self, out)
    }

    /// Whether both batch norms normalise with batch statistics when trained (see
    /// [`KeypointDecoder::with_batch_statistics`]).
    fn with_batch_statistics(mut self, enabled: bool) -> Self {
        self.bn1.training = Param::from_bool(enabled);
        self.bn2.training = Param::from_bool(enabled);
        self
    }

    /// Set gradient tracking of the two convolutions (batch norms untouched).
    fn with_convs_trainable(mut self, trainable: bool) -> Self {
        self.conv1 = set_trainable(self.conv1, trainable);
        self.conv2 = set_trainable(self.conv2, trainable);
        self
    }

    /// Set gradient tracking (and batch-statistics mode) of the two batch norms.
    fn with_norms_trainable(mut self, trainable: bool) -> Self {
        self.bn1 = set_trainable(self.bn1, trainable);
        self.bn2 = set_trainable(self.bn2, trainable);
        self
    }
}

/// Bilinear x2 up-sampling with half-pixel centres (PyTorch `align_corners=False`).
fn upsample2(x: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    interpolate(
        x,
        InterpolateOptions::new(InterpolateMode::Bilinear)
            .with_align_corners(false)
            .with_output_size([2 * h, 2 * w]),
    )
}

/// `bn` with its running mean and (unbiased) variance set to the per-channel statistics of
/// all of `ys` (`[N_i, C, H, W]` each) over batch and space, in fresh running-state storage
/// (burn's running states are shared between clones of a module; fresh ones leave every
/// other copy untouched).
fn with_running_statistics(mut bn: BatchNorm, ys: &[Tensor<4>]) -> BatchNorm {
    let Some(first) = ys.first() else {
        return bn;
    };
    let [_, c, _, _] = first.dims();
    let count: usize = ys
        .iter()
        .map(|y| {
            let [n, _, h, w] = y.dims();
            n * h * w
        })
        .sum();
    let channel_sum = |t: Tensor<4>| t.sum_dim(0).sum_dim(2).sum_dim(3).reshape([c]);
    let mean = ys
        .iter()
        .map(|y| channel_sum(y.clone()))
        .reduce(|a, b| a + b)
        .map(|s| s.div_scalar(count as f64));
    let Some(mean) = mean else {
        return bn;
    };
    let centre = mean.clone().reshape([1, c, 1, 1]);
    let var = ys
        .iter()
        .map(|y| channel_sum((y.clone() - centre.clone()).square()))
        .reduce(|a, b| a + b)
        .map(|s| s.div_scalar(count.saturating_sub(1).max(1) as f64));
    let Some(var) = var else {
        return bn;
    };
    bn.running_mean = RunningState::new(mean);
    bn.running_var = RunningState::new(var);
    bn
}

/// A trainable part is unfrozen (gradients, batch statistics); a frozen one uses burn's
/// `freeze` (no gradients, and a frozen batch norm normalises with its running statistics
/// and leaves them unchanged).
fn set_trainable<M: Module>(module: M, trainable: bool) -> M {
    if trainable {
        module.unfreeze()
    } else {
        module.freeze()
    }
}

/// The keypoint decoder (see the module docs for the architecture).
#[derive(Module, Debug)]
pub struct KeypointDecoder {
    /// Up-sampling block 1 (`D -> 128`).
    pub block1: UpBlock,
    /// Up-sampling block 2 (`128 -> 64`).
    pub block2: UpBlock,
    /// 1x1 head (`64 -> 3`, with bias).
    pub head: Conv2d,
    /// The trunk that computes the VP heatmap, when not the main one.
    pub vp: Option<Trunk>,
    /// The trunk that computes the left intercept, when not the main one.
    pub left: Option<Trunk>,
    /// The trunk that computes the right intercept, when not the main one.
    pub right: Option<Trunk>,
}

/// A whole decoder trunk (blocks and head), another model's weights carried beside the main
/// trunk, whose channels for one keypoint replace the main trunk's (see the module docs).
#[derive(Module, Debug)]
pub struct Trunk {
    /// Up-sampling block 1.
    pub block1: UpBlock,
    /// Up-sampling block 2.
    pub block2: UpBlock,
    /// 1x1 head (all three channels kept; the keypoint's channel and the VP are used).
    pub head: Conv2d,
}

/// Blocks and head of a trunk, applied in order.
fn trunk_forward(block1: &UpBlock, block2: &UpBlock, head: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    head.forward(block2.forward(block1.forward(x)))
}

/// [`trunk_forward`] through burn's `Conv2d::forward`.
fn trunk_forward_burn(
    block1: &UpBlock,
    block2: &UpBlock,
    head: &Conv2d,
    mut x: Tensor<4>,
) -> Tensor<4> {
    for block in [block1, block2] {
        x = relu(block.bn1.forward(block.conv1.forward(upsample2(x))));
        x = relu(block.bn2.forward(block.conv2.forward(x)));
    }
    head.forward(x)
}

/// Channels of a composed decoder's heatmaps: VP, left, right (each from its own trunk), the VP
/// of the left intercept's trunk and the VP of the right intercept's trunk.
pub const COMPOSED_CHANNELS: usize = 5;

impl KeypointDecoderConfig {
    /// Initialise a decoder with fresh weights (PyTorch-default Kaiming-uniform convolutions,
    /// batch norms at identity) on `device`.
    pub fn init(&self, device: &Device) -> KeypointDecoder {
        KeypointDecoder {
            block1: UpBlock::new(self.in_channels, self.block1_channels, self, device),
            block2: UpBlock::new(self.block1_channels, self.block2_channels, self, device),
            head: Conv2dConfig::new([self.block2_channels, self.num_keypoints], [1, 1])
                .with_bias(true)
                .init(device),
            vp: self.vp_trunk.then(|| self.init_trunk(device)),
            left: self.left_trunk.then(|| self.init_trunk(device)),
            right: self.right_trunk.then(|| self.init_trunk(device)),
        }
    }

    /// A fresh trunk of this architecture.
    fn init_trunk(&self, device: &Device) -> Trunk {
        let main = Self {
            vp_trunk: false,
            left_trunk: false,
            right_trunk: false,
            ..self.clone()
        }
        .init(device);
        Trunk {
            block1: main.block1,
            block2: main.block2,
            head: main.head,
        }
    }

    /// Heatmap size `(height, width)` for a token grid `(h, w)`.
    pub fn heatmap_size(&self, grid: (usize, usize)) -> (usize, usize) {
        (grid.0 * UPSAMPLE, grid.1 * UPSAMPLE)
    }
}

impl KeypointDecoder {
    /// Raw heatmaps (logits; trained towards the codec's Gaussian targets).
    ///
    /// # Shapes
    /// - `tokens`: `[N, D, h, w]` (the encoder's token grid)
    /// - returns: `[N, 3, 4h, 4w]`, channels VP, left intercept, right intercept; a composed
    ///   decoder gives `[N, 5, 4h, 4w]` ([`COMPOSED_CHANNELS`], see the module docs)
    pub fn forward(&self, tokens: Tensor<4>) -> Tensor<4> {
        self.composed_forward(tokens, trunk_forward)
    }

    /// [`Self::forward`] with burn's `Conv2d::forward` in place of [`conv3x3`]: the same
    /// function with burn's generic convolution backward, the reference of the gradient tests
    /// and the baseline of `cargo xtask bench decoder`'s step comparison.
    pub fn forward_with_burn_convs(&self, tokens: Tensor<4>) -> Tensor<4> {
        self.composed_forward(tokens, trunk_forward_burn)
    }

    /// The heatmaps with every trunk run by `run`: the main trunk's alone, or each keypoint's
    /// from its own trunk (each trunk run once).
    fn composed_forward(
        &self,
        tokens: Tensor<4>,
        run: fn(&UpBlock, &UpBlock, &Conv2d, Tensor<4>) -> Tensor<4>,
    ) -> Tensor<4> {
        let main = run(&self.block1, &self.block2, &self.head, tokens.clone());
        if !self.is_composed() {
            return main;
        }
        let own = |trunk: &Option<Trunk>| match trunk {
            Some(t) => run(&t.block1, &t.block2, &t.head, tokens.clone()),
            None => main.clone(),
        };
        let (vp, left, right) = (own(&self.vp), own(&self.left), own(&self.right));
        Tensor::cat(
            vec![
                vp.narrow(1, 0, 1),
                left.clone().narrow(1, 1, 1),
                right.clone().narrow(1, 2, 1),
                left.narrow(1, 0, 1),
                right.narrow(1, 0, 1),
            ],
            1,
        )
    }

    /// Whether any keypoint comes from a trunk other than the main one.
    pub fn is_composed(&self) -> bool {
        self.vp.is_some() || self.left.is_some() || self.right.is_some()
    }

    /// The trunk of keypoint `k` (0 VP, 1 left, 2 right), when not the main one.
    pub fn trunk(&self, k: usize) -> Option<&Trunk> {
        match k {
            0 => self.vp.as_ref(),
            1 => self.left.as_ref(),
            _ => self.right.as_ref(),
        }
    }

    /// This decoder with keypoint `k` (0 VP, 1 left, 2 right; a larger `k` gives `None`) given
    /// by `donor`'s weights: `donor`'s own trunk for `k` when it has one, else its main trunk.
    /// Every other keypoint stays `self`'s, bit for bit (heatmaps and decoded points; `self`'s
    /// own trunk for `k`, if any, is replaced). `None` when the two decoders' architectures
    /// differ.
    pub fn with_keypoint_of(&self, k: usize, donor: &KeypointDecoder) -> Option<KeypointDecoder> {
        if k > 2 {
            return None;
        }
        let trunk = match donor.trunk(k) {
            Some(t) => t.clone(),
            None => Trunk {
                block1: donor.block1.clone(),
                block2: donor.block2.clone(),
                head: donor.head.clone(),
            },
        };
        let shape = |c: &Conv2d| c.weight.lazy_shape().as_slice().to_vec();
        let same = shape(&trunk.block1.conv1) == shape(&self.block1.conv1)
            && shape(&trunk.block2.conv1) == shape(&self.block2.conv1)
            && shape(&trunk.head) == shape(&self.head);
        if !same {
            return None;
        }
        let mut out = self.clone();
        match k {
            0 => out.vp = Some(trunk),
            1 => out.left = Some(trunk),
            _ => out.right = Some(trunk),
        }
        Some(out)
    }

    /// [`Self::with_keypoint_of`] for the VP.
    pub fn with_vp_of(&self, donor: &KeypointDecoder) -> Option<KeypointDecoder> {
        self.with_keypoint_of(0, donor)
    }

    /// Feature width D this decoder expects.
    pub fn in_channels(&self) -> usize {
        self.block1.conv1.weight.lazy_shape().as_slice()[1]
    }

    /// Freeze everything except what `parts` names (see [`TrainableParts`]).
    pub fn with_trainable(mut self, parts: TrainableParts) -> Self {
        self.block1 = self
            .block1
            .with_convs_trainable(parts.block1_convs)
            .with_norms_trainable(parts.block1_norms);
        self.block2 = self
            .block2
            .with_convs_trainable(parts.block2)
            .with_norms_trainable(parts.block2);
        self.head = set_trainable(self.head, parts.head);
        self
    }

    /// AdaBN (Li et al., "Revisiting Batch Normalization For Practical Domain Adaptation",
    /// 2016): every batch norm's running statistics are replaced by the statistics of its
    /// input over all of `batches` (token grids `[N_i, D, h, w]`, e.g. every image of an
    /// unlabelled target set), computed layer by layer so that each layer sees the
    /// re-normalised output of the layers before it. Weights are unchanged; no labels are
    /// used. Run it on an inference device (the batch norms then normalise with the new
    /// statistics, not with batch statistics).
    pub fn with_batch_norm_statistics_of(self, batches: &[Tensor<4>]) -> Self {
        self.with_statistics_in(batches, BatchNormScope::All)
    }

    /// AdaBN restricted to `scope`, for a decoder on a training (autodiff) device: the batch
    /// norms in `scope` get the statistics of `batches` (token grids on the matching inference
    /// device), computed in inference mode as
    /// [`with_batch_norm_statistics_of`](Self::with_batch_norm_statistics_of) does; the other
    /// batch norms are `self`'s modules, unchanged, and so is every weight.
    pub fn with_adapted_batch_norms(&self, batches: &[Tensor<4>], scope: BatchNormScope) -> Self {
        let mut out = self.valid().with_statistics_in(batches, scope).train();
        if scope == BatchNormScope::Block1 {
            out.block2 = self.block2.clone();
        }
        out
    }

    /// The running statistics of the batch norms in `scope` replaced by those of `batches`.
    fn with_statistics_in(mut self, batches: &[Tensor<4>], scope: BatchNormScope) -> Self {
        if batches.is_empty() {
            return self;
        }
        let (block1, x) = self.block1.with_statistics_of(batches.to_vec());
        self.block1 = block1;
        if scope == BatchNormScope::All {
            let (block2, _) = self.block2.with_statistics_of(x);
            self.block2 = block2;
        }
        self
    }

    /// With `enabled = false`, every batch norm normalises with its running statistics even
    /// while it is trained (its scale and shift still receive gradients where trainable) and
    /// leaves the statistics unchanged; `true` restores burn's default (batch statistics in
    /// training, running statistics updated). Apply after
    /// [`with_trainable`](Self::with_trainable), which resets it.
    pub fn with_batch_statistics(mut self, enabled: bool) -> Self {
        self.block1 = self.block1.with_batch_statistics(enabled);
        self.block2 = self.block2.with_batch_statistics(enabled);
        self
    }

    /// Every parameter (batch-norm running statistics excluded) with its dotted path, e.g.
    /// `block1.conv1.weight`, in declaration order.
    pub fn parameters(&self) -> Vec<ParamEntry> {
        let mut visitor = ParamCollector::default();
        self.visit(&mut visitor);
        visitor.entries
    }

    /// Parameter counts per module (see [`ParamCounts`]), measured on this decoder's tensors.
    pub fn param_counts(&self) -> ParamCounts {
        let params = self.parameters();
        let sum = |pred: &dyn Fn(&str) -> bool| -> usize {
            params
                .iter()
                .filter(|p| pred(&p.path))
                .map(|p| p.num_elements)
                .sum()
        };
        let is_norm = |p: &str| p.contains(".bn1.") || p.contains(".bn2.");
        ParamCounts {
            block1: sum(&|p| p.starts_with("block1.")),
            block1_convs: sum(&|p| p.starts_with("block1.") && !is_norm(p)),
            block1_norms: sum(&|p| p.starts_with("block1.") && is_norm(p)),
            block2: sum(&|p| p.starts_with("block2.")),
            head: sum(&|p| p.starts_with("head.")),
            total: sum(&|_| true),
        }
    }

    /// Number of parameters `parts` updates.
    pub fn trainable_count(&self, parts: TrainableParts) -> usize {
        self.parameters()
            .iter()
            .filter(|p| parts.contains(&p.path))
            .map(|p| p.num_elements)
            .sum()
    }
}

/// One decoder parameter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamEntry {
    /// Dotted path, e.g. `block2.bn1.gamma`.
    pub path: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Number of scalars.
    pub num_elements: usize,
    /// burn's parameter id (stable for the lifetime of the module, used to match gradients).
    #[serde(skip)]
    pub id: Option<ParamId>,
}

/// Parameter counts of the decoder's modules (batch-norm running statistics excluded).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParamCounts {
    /// Up block 1 (paper: 590,336 for D = 384).
    pub block1: usize,
    /// The two convolutions of block 1.
    pub block1_convs: usize,
    /// The two batch norms (gamma, beta) of block 1 (512).
    pub block1_norms: usize,
    /// Up block 2 (paper: 110,848).
    pub block2: usize,
    /// The 1x1 head (paper: 195).
    pub head: usize,
    /// Everything (the parameters of a composed decoder's other trunks included).
    pub total: usize,
}

#[derive(Default)]
struct ParamCollector {
    path: Vec<String>,
    entries: Vec<ParamEntry>,
}

impl ModuleVisitor for ParamCollector {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let path = self.path.join(".");
        // Running statistics are visited like parameters by burn, but are buffers.
        if path.ends_with("running_mean") || path.ends_with("running_var") {
            return;
        }
        let shape = param.lazy_shape().to_vec();
        self.entries.push(ParamEntry {
            num_elements: shape.iter().product(),
            shape,
            path,
            id: Some(param.id),
        });
    }
}

/// Which parts of the decoder a training phase updates; everything else is frozen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrainableParts {
    /// The two convolutions of block 1.
    pub block1_convs: bool,
    /// The two batch norms of block 1 (gamma, beta; running statistics follow).
    pub block1_norms: bool,
    /// All of block 2 (convolutions and batch norms).
    pub block2: bool,
    /// The head (weight and bias).
    pub head: bool,
}

impl TrainableParts {
    /// Every decoder parameter.
    pub const ALL: Self = Self {
        block1_convs: true,
        block1_norms: true,
        block2: true,
        head: true,
    };

    /// Whether the parameter at dotted `path` is trainable under these parts (never one of a
    /// composed decoder's other trunks: a composed decoder is not trained).
    pub fn contains(&self, path: &str) -> bool {
        if let Some(rest) = path.strip_prefix("block1.") {
            if rest.starts_with("bn") {
                self.block1_norms
            } else {
                self.block1_convs
            }
        } else if path.starts_with("block2.") {
            self.block2
        } else if path.starts_with("head.") {
            self.head
        } else {
            false
        }
    }
}

/// Which batch norms AdaBN re-estimates ([`KeypointDecoder::with_adapted_batch_norms`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BatchNormScope {
    /// The two batch norms of up block 1.
    Block1,
    /// All four batch norms.
    All,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{default_autodiff_device, default_device};
    use burn::optim::{AdamWConfig, GradientsParams};
    use burn::tensor::Distribution;

    #[test]
    fn paper_parameter_counts() {
        let decoder = KeypointDecoderConfig::new().init(&default_device());
        let counts = decoder.param_counts();
        assert_eq!(counts.block1, 590_336);
        assert_eq!(counts.block2, 110_848);
        assert_eq!(counts.head, 195);
        assert_eq!(counts.block1_norms, 512);
        assert_eq!(counts.block1_convs + counts.block1_norms, counts.block1);
        assert_eq!(counts.total, 590_336 + 110_848 + 195);
        let stage2 = decoder.trainable_count(TrainableParts {
            block1_convs: false,
            ..TrainableParts::ALL
        });
        assert_eq!(stage2, 111_555);
        // The paper's figure: block 2 plus the batch norms of block 1.
        assert_eq!(counts.block2 + counts.block1_norms, 111_360);
        assert_eq!(decoder.trainable_count(TrainableParts::ALL), counts.total);
    }

    /// Every parameter's gradient of a training loss is the same through the decoder's
    /// `conv3x3` as through burn's `Conv2d` (tiny widths, non-square grid, all trainable).
    #[test]
    fn gradients_match_the_burn_conv_path() {
        let device = default_autodiff_device();
        let decoder = KeypointDecoderConfig::new()
            .with_in_channels(6)
            .with_block1_channels(5)
            .with_block2_channels(4)
            .init(&device)
            .with_trainable(TrainableParts::ALL);
        let x = Tensor::<4>::random([2, 6, 3, 4], Distribution::Normal(0.0, 1.0), &device);
        let y = Tensor::<4>::random([2, 3, 12, 16], Distribution::Normal(0.0, 1.0), &device);
        let grads_of = |out: Tensor<4>| {
            let grads = (out - y.clone()).powi_scalar(2).mean().backward();
            let flat4 = |p: &Param<Tensor<4>>| p.grad(&grads).map(|g| g.reshape([-1]));
            let flat1 = |p: &Param<Tensor<1>>| p.grad(&grads);
            let mut all = Vec::new();
            for block in [&decoder.block1, &decoder.block2] {
                all.push(flat4(&block.conv1.weight));
                all.push(flat4(&block.conv2.weight));
                for bn in [&block.bn1, &block.bn2] {
                    all.push(flat1(&bn.gamma));
                    all.push(flat1(&bn.beta));
                }
            }
            all.push(flat4(&decoder.head.weight));
            all.push(decoder.head.bias.as_ref().and_then(flat1));
            all.into_iter()
                .map(|g| g.expect("every parameter has a gradient"))
                .collect::<Vec<Tensor<1>>>()
        };
        let ours = grads_of(decoder.forward(x.clone()));
        let reference = grads_of(decoder.forward_with_burn_convs(x));
        for (a, b) in ours.into_iter().zip(reference) {
            a.into_data()
                .assert_approx_eq::<f32>(&b.into_data(), burn::tensor::Tolerance::absolute(1e-5));
        }
    }

    #[test]
    fn first_conv_follows_feature_width() {
        let decoder = KeypointDecoderConfig::new()
            .with_in_channels(768)
            .init(&default_device());
        assert_eq!(decoder.in_channels(), 768);
        assert_eq!(
            decoder.param_counts().block1,
            768 * 128 * 9 + 128 * 128 * 9 + 512
        );
    }

    #[test]
    fn output_shape_is_four_times_the_grid() {
        let device = default_device();
        let decoder = KeypointDecoderConfig::new()
            .with_in_channels(8)
            .init(&device);
        let tokens = Tensor::<4>::random([2, 8, 3, 5], Distribution::Normal(0.0, 1.0), &device);
        assert_eq!(decoder.forward(tokens).dims(), [2, 3, 12, 20]);
    }

    fn values(decoder: &KeypointDecoder) -> Vec<(String, Vec<f32>)> {
        struct V(Vec<String>, Vec<(String, Vec<f32>)>);
        impl ModuleVisitor for V {
            fn enter_module(&mut self, name: &str, _: &str) {
                self.0.push(name.to_string());
            }
            fn exit_module(&mut self, _: &str, _: &str) {
                self.0.pop();
            }
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let data = param
                    .val()
                    .into_data()
                    .try_to_vec::<f32>()
                    .unwrap_or_default();
                self.1.push((self.0.join("."), data));
            }
        }
        let mut v = V(Vec::new(), Vec::new());
        decoder.visit(&mut v);
        v.1
    }

    /// Parameter groups the tests train: everything, block 1's batch norms with block 2 and the
    /// head, and the head alone.
    const PARTS: [TrainableParts; 3] = [
        TrainableParts::ALL,
        TrainableParts {
            block1_convs: false,
            ..TrainableParts::ALL
        },
        TrainableParts {
            block1_convs: false,
            block1_norms: false,
            block2: false,
            head: true,
        },
    ];

    /// One AdamW step with each choice of parts changes exactly those parameters (and the
    /// running statistics only of batch norms that train).
    #[test]
    fn training_step_updates_exactly_the_trainable_parameters() {
        let device = default_autodiff_device();
        let config = KeypointDecoderConfig::new()
            .with_in_channels(6)
            .with_block1_channels(8)
            .with_block2_channels(4);
        for parts in PARTS {
            let decoder = config.init(&device).with_trainable(parts);
            let before = values(&decoder);
            let tokens = Tensor::<4>::random([2, 6, 2, 3], Distribution::Normal(0.0, 1.0), &device);
            let target =
                Tensor::<4>::random([2, 3, 8, 12], Distribution::Normal(0.0, 1.0), &device);
            let loss = (decoder.forward(tokens) - target).powi_scalar(2).mean();
            let grads = GradientsParams::from_grads(loss.backward(), &decoder);
            let mut optim = AdamWConfig::new().init();
            let decoder = optim.step(1e-2, decoder, grads);
            // `valid()` syncs the batch norms' running statistics (burn updates them lazily).
            let after = values(&decoder.valid());
            assert_eq!(before.len(), after.len());
            let mut changed_params = 0;
            for ((path, b), (path_after, a)) in before.iter().zip(&after) {
                assert_eq!(path, path_after);
                let changed = b.iter().zip(a).any(|(x, y)| x != y);
                let expected = if let Some(bn) = path
                    .strip_suffix(".running_mean")
                    .or_else(|| path.strip_suffix(".running_var"))
                {
                    parts.contains(&format!("{bn}.gamma"))
                } else {
                    parts.contains(path)
                };
                assert_eq!(changed, expected, "{parts:?}: {path} changed = {changed}");
                if changed && !path.contains("running_") {
                    changed_params += b.len();
                }
            }
            assert_eq!(changed_params, decoder.trainable_count(parts));
        }
    }

    /// AdaBN: after re-estimation on a set of batches, every batch norm's output over that
    /// set has per-channel mean ~beta and variance ~gamma^2 (here 0 and 1), layer by layer;
    /// weights are unchanged and the original decoder (a clone sharing storage) keeps its
    /// statistics.
    #[test]
    fn batch_norm_statistics_are_those_of_the_given_batches() {
        let device = default_device();
        let config = KeypointDecoderConfig::new()
            .with_in_channels(6)
            .with_block1_channels(8)
            .with_block2_channels(4);
        let decoder = config.init(&device);
        let before = values(&decoder);
        let batches: Vec<Tensor<4>> = (0..3)
            .map(|i| Tensor::<4>::random([2 + i, 6, 3, 4], Distribution::Normal(2.0, 3.0), &device))
            .collect();
        let adapted = decoder.clone().with_batch_norm_statistics_of(&batches);
        assert_eq!(
            values(&decoder),
            before,
            "the original decoder must be untouched"
        );
        let after = values(&adapted);
        for ((path, b), (_, a)) in before.iter().zip(&after) {
            assert_eq!(b != a, path.contains("running_"), "{path}");
        }
        // Block 1, first batch norm: normalised conv outputs over all batches.
        let normed: Vec<Tensor<4>> = batches
            .iter()
            .map(|x| {
                adapted
                    .block1
                    .bn1
                    .forward(adapted.block1.conv1.forward(upsample2(x.clone())))
            })
            .collect();
        assert_standardised(normed, 8);
        // The last batch norm (block 2) too, through the whole re-normalised block 1.
        let out: Vec<Tensor<4>> = batches
            .iter()
            .map(|x| {
                let b2 = &adapted.block2;
                let y = b2
                    .conv1
                    .forward(upsample2(adapted.block1.forward(x.clone())));
                b2.bn2.forward(b2.conv2.forward(relu(b2.bn1.forward(y))))
            })
            .collect();
        assert_standardised(out, 4);
    }

    /// AdaBN of block 1 only, on a training-device decoder: block 1's statistics are those of
    /// the full AdaBN, block 2 and every weight are the decoder's own.
    #[test]
    fn adapted_batch_norms_of_block1_leave_block2_alone() {
        let device = default_autodiff_device();
        let infer = default_device();
        let config = KeypointDecoderConfig::new()
            .with_in_channels(6)
            .with_block1_channels(8)
            .with_block2_channels(4);
        let decoder = config.init(&device);
        let batches: Vec<Tensor<4>> = (0..2)
            .map(|i| Tensor::<4>::random([2 + i, 6, 3, 4], Distribution::Normal(2.0, 3.0), &infer))
            .collect();
        let before = values(&decoder.valid());
        let all = values(
            &decoder
                .with_adapted_batch_norms(&batches, BatchNormScope::All)
                .valid(),
        );
        let block1 = values(
            &decoder
                .with_adapted_batch_norms(&batches, BatchNormScope::Block1)
                .valid(),
        );
        for (((path, b), (_, a)), (_, one)) in before.iter().zip(&all).zip(&block1) {
            let running = path.contains("running_");
            assert_eq!(b != a, running, "{path}");
            if path.starts_with("block1.") {
                assert_eq!(one, a, "{path}");
            } else {
                assert_eq!(one, b, "{path}");
            }
        }
    }

    /// Over all of `batches` together, each of the `channels` channels has mean ~0 and
    /// variance ~1.
    fn assert_standardised(batches: Vec<Tensor<4>>, channels: usize) {
        let all = Tensor::cat(batches, 0);
        let [n, c, h, w] = all.dims();
        assert_eq!(c, channels);
        let flat = all.swap_dims(0, 1).reshape([c, n * h * w]);
        let mean = flat.clone().mean_dim(1).into_data().try_to_vec::<f32>();
        let var = flat.var(1).into_data().try_to_vec::<f32>();
        let (Ok(mean), Ok(var)) = (mean, var) else {
            panic!("statistics not readable");
        };
        for (m, v) in mean.iter().zip(&var) {
            assert!(m.abs() < 1e-3, "mean {m}");
            assert!((v - 1.0).abs() < 1e-2, "var {v}");
        }
    }

    /// Without batch statistics a trained batch norm normalises with its running statistics
    /// (the training forward equals the inference forward), leaves them unchanged, and its
    /// scale and shift still learn.
    #[test]
    fn running_statistics_mode_trains_affine_but_keeps_statistics() {
        let device = default_autodiff_device();
        let config = KeypointDecoderConfig::new()
            .with_in_channels(6)
            .with_block1_channels(8)
            .with_block2_channels(4);
        let decoder = config
            .init(&device)
            .with_trainable(TrainableParts {
                block1_convs: false,
                ..TrainableParts::ALL
            })
            .with_batch_statistics(false);
        let before = values(&decoder.valid());
        let tokens = Tensor::<4>::random([2, 6, 2, 3], Distribution::Normal(1.0, 2.0), &device);
        let train_out = decoder.forward(tokens.clone());
        let infer_out = decoder.valid().forward(tokens.clone().inner());
        let diff = (train_out.clone().inner() - infer_out)
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(
            diff < 1e-6,
            "training forward differs from inference: {diff}"
        );
        let target = Tensor::<4>::random([2, 3, 8, 12], Distribution::Normal(0.0, 1.0), &device);
        let loss = (train_out - target).powi_scalar(2).mean();
        let grads = GradientsParams::from_grads(loss.backward(), &decoder);
        let decoder = AdamWConfig::new().init().step(1e-2, decoder, grads);
        let after = values(&decoder.valid());
        for ((path, b), (_, a)) in before.iter().zip(&after) {
            let changed = b != a;
            if path.contains("running_") {
                assert!(!changed, "{path} changed");
            } else if path.contains(".bn") {
                assert!(changed, "{path} did not learn");
            }
        }
    }

    /// Each keypoint of a composition comes from its own trunk, with the VP its row line runs
    /// through (channels 3 and 4), bit for bit; the other keypoints stay the main trunk's; a
    /// donor that is itself composed gives its own trunk for the keypoint; another architecture
    /// is refused.
    #[test]
    fn each_trunk_carries_its_keypoint_and_only_it() {
        let device = default_device();
        let config = KeypointDecoderConfig::new()
            .with_in_channels(6)
            .with_block1_channels(5)
            .with_block2_channels(4);
        let main = config.init(&device);
        let vp_donor = config.init(&device);
        let left_donor = config.init(&device);
        let composed = main
            .with_vp_of(&vp_donor)
            .unwrap_or_else(|| panic!("same shapes"));
        let x = Tensor::<4>::random([2, 6, 3, 4], Distribution::Normal(0.0, 1.0), &device);
        let channel = |d: &KeypointDecoder, c: usize| -> Vec<u32> {
            d.forward(x.clone())
                .narrow(1, c, 1)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap_or_default()
                .iter()
                .map(|v| v.to_bits())
                .collect()
        };
        assert_eq!(
            composed.forward(x.clone()).dims(),
            [2, COMPOSED_CHANNELS, 12, 16]
        );
        assert_eq!(channel(&composed, 0), channel(&vp_donor, 0));
        assert_ne!(channel(&composed, 0), channel(&main, 0));
        for c in 1..3 {
            assert_eq!(channel(&composed, c), channel(&main, c));
        }
        for c in 3..5 {
            assert_eq!(channel(&composed, c), channel(&main, 0));
        }
        // The left intercept from a third model: its heatmap and its row line's VP.
        let both = composed
            .with_keypoint_of(1, &left_donor)
            .unwrap_or_else(|| panic!("same shapes"));
        assert_eq!(channel(&both, 0), channel(&vp_donor, 0));
        assert_eq!(channel(&both, 1), channel(&left_donor, 1));
        assert_eq!(channel(&both, 3), channel(&left_donor, 0));
        assert_eq!(channel(&both, 2), channel(&main, 2));
        assert_eq!(channel(&both, 4), channel(&main, 0));
        assert!(both.with_keypoint_of(3, &left_donor).is_none());
        // The burn-conv reference path composes the same way.
        both.forward_with_burn_convs(x.clone())
            .into_data()
            .assert_approx_eq::<f32>(
                &both.forward(x.clone()).into_data(),
                burn::tensor::Tolerance::absolute(1e-4),
            );
        // Composing again with a composed model as donor takes its trunk for that keypoint.
        let again = config
            .init(&device)
            .with_vp_of(&both)
            .and_then(|d| d.with_keypoint_of(1, &both))
            .unwrap_or_else(|| panic!("same shapes"));
        assert_eq!(channel(&again, 0), channel(&vp_donor, 0));
        assert_eq!(channel(&again, 1), channel(&left_donor, 1));
        // The trunks' parameters count in the total, and no training part contains them.
        let counts = both.param_counts();
        assert_eq!(counts.total, 3 * main.param_counts().total);
        assert_eq!(
            both.trainable_count(TrainableParts::ALL),
            main.param_counts().total
        );
        let other = KeypointDecoderConfig::new()
            .with_in_channels(6)
            .with_block1_channels(7)
            .with_block2_channels(4)
            .init(&device);
        assert!(main.with_vp_of(&other).is_none());
        assert!(main.with_keypoint_of(2, &other).is_none());
    }

    #[test]
    fn bilinear_upsampling_is_half_pixel() {
        // PyTorch align_corners=False on [0, 1] -> [0, 0.25, 0.75, 1].
        let device = default_device();
        let x = Tensor::<4>::from_floats([[[[0.0, 1.0]]]], &device);
        let y = interpolate(
            x,
            InterpolateOptions::new(InterpolateMode::Bilinear)
                .with_align_corners(false)
                .with_output_size([2, 4]),
        );
        let v = y.into_data().try_to_vec::<f32>().unwrap_or_default();
        let expected = [0.0, 0.25, 0.75, 1.0, 0.0, 0.25, 0.75, 1.0];
        assert_eq!(v.len(), 8);
        for (a, b) in v.iter().zip(expected) {
            assert!((a - b).abs() < 1e-6, "{v:?}");
        }
    }
}
