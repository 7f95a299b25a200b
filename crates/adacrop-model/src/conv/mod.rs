//! The decoder's 3x3 convolution (stride 1, zero padding 1, no bias) as a burn backend
//! extension with a handwritten backward pass, and on flex handwritten kernels for all three
//! products.
//!
//! burn's generic convolution backward was slow on flex: it computes the weight gradient as a
//! convolution of the swapped input with the output gradient as a 32x32 or 64x64 "kernel", a
//! GEMM whose one side has nine rows, and the input gradient as a transposed convolution.
//! Measured on this 2-core machine (`cargo xtask bench decoder`), both ran at a third to a half
//! of flex's matmul rate. Here:
//!
//! - **Input gradient**: the adjoint of a stride-1, pad-1 3x3 convolution is another one, with
//!   the kernel's two channel axes swapped and its taps rotated by 180 degrees:
//!   `dX[ci, y, x] = sum_{co, a, b} dY[co, y + 1 - a, x + 1 - b] W[co, ci, a, b]`
//!   `= conv(dY, W')[ci, y, x]` with `W'[ci, co, a, b] = W[co, ci, 2 - a, 2 - b]`.
//! - **Weight gradient**: per kernel tap a GEMM `X[p + s, :]^T G[p, :]` over zero-padded,
//!   channels-last, flattened copies of the input and of the output gradient, where the tap is
//!   a constant row offset `s` and the padding ring of `G` keeps products from crossing image
//!   borders.
//!
//! On **flex** (`kernels`) the forward pass and both gradients run on one zero-padded,
//! channels-last copy per operand, where the three taps of a kernel row are adjacent rows, so
//! each product is three GEMMs the `gemm` crate reads in place (no im2col buffer; flex's own
//! `conv2d` builds tiled im2col copies).
//! The up-sampled convolution (`up_conv3x3`, the first convolution of each decoder block)
//! runs at the input's resolution instead (`upconv`): the channel mixing commutes with the
//! up-sampling, so its three products multiply at a quarter of the pixels.
//!
//! On other backends (wgpu) the forward is the backend's `conv2d` and the gradients are the two
//! formulas above written with backend tensor ops (`input_grad`, `weight_grad`).
//!
//! Both formulas are the textbook identities of convolution backpropagation; the tests compare
//! them (and the flex kernels) with burn's own `conv2d` and its gradients.

use burn::backend::autodiff::{
    Autodiff,
    checkpoint::{base::Checkpointer, strategy::CheckpointStrategy},
    grads::Gradients,
    ops::{Backward, Ops, OpsKind},
};
use burn::backend::ops::ModuleOps;
use burn::backend::{
    Backend, Dispatch, Flex, TensorMetadata, backend_extension, tensor::FloatTensor,
};
use burn::tensor::ops::{ConvOptions, InterpolateMode, InterpolateOptions, PadMode};
use burn::tensor::{Shape, Slice, Tensor};

use crate::flex_raw::{flex_f32, flex_tensor};
use std::borrow::Cow;
use std::sync::Arc;

mod kernels;
mod pool;
mod upconv;

/// A 3x3 convolution with stride 1, zero padding 1 and no bias, differentiated by the formulas
/// in the module documentation.
#[backend_extension(Flex, Autodiff, Cube: cfg(feature = "wgpu"))]
pub trait Conv3x3Backend: Backend {
    /// `x` `[N, Cin, H, W]`, `weight` `[Cout, Cin, 3, 3]` -> `[N, Cout, H, W]`.
    fn conv3x3(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::conv2d(x, weight, None, same_padding())
    }

    /// `x` `[N, Cin, h, w]` up-sampled bilinearly x2 (half-pixel centres), then
    /// [`conv3x3`](Conv3x3Backend::conv3x3) with `weight` -> `[N, Cout, 2h, 2w]`.
    fn up_conv3x3(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        let up = upsample2_backend::<Self>(x);
        Self::conv3x3(up, weight)
    }
}

impl Conv3x3Backend for Flex {
    fn up_conv3x3(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        match flex_forward(&x, &weight, true) {
            Some((out, _, _)) => out,
            None => {
                let up = upsample2_backend::<Self>(x);
                Self::conv3x3(up, weight)
            }
        }
    }

    fn conv3x3(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        match flex_forward(&x, &weight, false) {
            Some((out, _, _)) => out,
            None => Self::conv2d(x, weight, None, same_padding()),
        }
    }
}

/// What flex's forward multiplied and its backward reads again: the zero-padded,
/// channels-last input of a `conv3x3` ([`kernels`]), or the channels-last, not up-sampled
/// input of an `up_conv3x3` ([`upconv`]).
#[derive(Debug)]
enum Operand {
    Padded(kernels::Padded),
    ChannelsLast(upconv::ChannelsLast),
}

/// The kernels' forward on flex (`upsample`: of `up_conv3x3`): the output, the operand its
/// GEMMs read and the input's `[N, Cin, H, W]`; `None` for operands the kernels do not take
/// (empty, not f32, mismatched channels), which go to the backend's own ops.
fn flex_forward(
    x: &FloatTensor<Flex>,
    weight: &FloatTensor<Flex>,
    upsample: bool,
) -> Option<(FloatTensor<Flex>, Operand, [usize; 4])> {
    let ((xs, dims @ [n, cin, h, w]), (ws, [cout, wcin, 3, 3])) = (flex4(x)?, flex4(weight)?)
    else {
        return None;
    };
    if wcin != cin {
        return None;
    }
    Some(if upsample {
        let operand = upconv::ChannelsLast::from_nchw(&xs, n, cin, h, w);
        let out = flex_tensor(
            upconv::forward(&operand, &ws, cout),
            &[n, cout, 2 * h, 2 * w],
            x,
        );
        (out, Operand::ChannelsLast(operand), dims)
    } else {
        let padded = kernels::Padded::from_nchw(&xs, n, cin, h, w);
        let out = flex_tensor(kernels::forward(&padded, &ws, cout), &[n, cout, h, w], x);
        (out, Operand::Padded(padded), dims)
    })
}

#[cfg(feature = "wgpu")]
impl Conv3x3Backend for burn::backend::Cube {}

/// The backward pass of [`Conv3x3Backend::conv3x3`] and [`Conv3x3Backend::up_conv3x3`]: the
/// forward keeps what the backward will need ([`Conv3x3Grads::Saved`]), and the backward
/// computes the gradients with respect to the input and the weight, each only when asked for.
/// On other backends (wgpu) they are the generic formulas (`input_grad`, `weight_grad`);
/// flex runs the kernels of the `kernels` and `upconv` modules and keeps the forward's GEMM
/// operand for the weight gradient rather than building it again.
pub trait Conv3x3Grads: Backend {
    /// What the backward step keeps of the forward.
    type Saved: Clone + Send + std::fmt::Debug + 'static;

    /// The forward (of `up_conv3x3` with `upsample`, else of `conv3x3`) and what its backward
    /// needs; `weight_grad`: whether the weight's gradient will be asked for.
    fn conv3x3_saving(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        upsample: bool,
        weight_grad: bool,
    ) -> (FloatTensor<Self>, Self::Saved);

    /// `(dX, dW)` for the output gradient `grad` of the forward that `saved` comes from (for
    /// `up_conv3x3`, the convolution's gradients at the up-sampled size, the input's taken back
    /// through the up-sampling).
    fn conv3x3_grads(
        saved: Self::Saved,
        grad: FloatTensor<Self>,
        need: Needed,
        upsample: bool,
    ) -> Grads<Self>;
}

/// Which of the input and weight gradients a backward step needs.
#[derive(Debug, Clone, Copy)]
pub struct Needed {
    /// The input's.
    pub input: bool,
    /// The weight's.
    pub weight: bool,
}

/// `(dX, dW)`, each present when asked for.
pub type Grads<B> = (Option<FloatTensor<B>>, Option<FloatTensor<B>>);

/// The gradients by the formulas of the module documentation as backend tensor ops; with
/// `upsample`, of the up-sampled convolution (the input's taken back through the backend's
/// `interpolate_backward`).
fn generic_grads<B: Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    grad: FloatTensor<B>,
    need: Needed,
    upsample: bool,
) -> Grads<B> {
    let [_, _, h, w] = x.shape().dims::<4>();
    let conv_input = if upsample {
        upsample2_backend::<B>(x.clone())
    } else {
        x.clone()
    };
    let dw = need
        .weight
        .then(|| weight_grad::<B>(conv_input, grad.clone()));
    let dx = need.input.then(|| {
        let d = input_grad::<B>(weight, grad);
        if upsample {
            B::interpolate_backward(x, d, [2 * h, 2 * w], upsample_options())
        } else {
            d
        }
    });
    (dx, dw)
}

/// The forward of [`Conv3x3Backend::conv3x3`] (`upsample` false) or
/// [`Conv3x3Backend::up_conv3x3`] on any backend.
fn forward_of<B: Conv3x3Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    upsample: bool,
) -> FloatTensor<B> {
    if upsample {
        B::up_conv3x3(x, weight)
    } else {
        B::conv3x3(x, weight)
    }
}

/// What flex's backward keeps of a convolution's forward.
#[derive(Debug, Clone)]
pub struct FlexSaved {
    weight: FloatTensor<Flex>,
    input: FlexInput,
}

/// The part of [`FlexSaved`] that stands for the input.
#[derive(Debug, Clone)]
enum FlexInput {
    /// The operand the forward's GEMMs read, and the input's `[N, Cin, H, W]`: kept when the
    /// weight's gradient will be asked for.
    Operand(Arc<Operand>, [usize; 4]),
    /// Only the input's `[N, Cin, H, W]` (the input gradient needs no more).
    Shape([usize; 4]),
    /// The input itself, for the generic path (an input the kernels do not take).
    Tensor(FloatTensor<Flex>),
}

impl Conv3x3Grads for Flex {
    type Saved = FlexSaved;

    fn conv3x3_saving(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        upsample: bool,
        weight_grad: bool,
    ) -> (FloatTensor<Self>, FlexSaved) {
        let fast = flex_forward(&x, &weight, upsample).map(|(out, operand, dims)| {
            let input = if weight_grad {
                FlexInput::Operand(Arc::new(operand), dims)
            } else {
                FlexInput::Shape(dims)
            };
            (out, input)
        });
        match fast {
            Some((out, input)) => (out, FlexSaved { weight, input }),
            None => (
                forward_of::<Self>(x.clone(), weight.clone(), upsample),
                FlexSaved {
                    weight,
                    input: FlexInput::Tensor(x),
                },
            ),
        }
    }

    fn conv3x3_grads(
        saved: FlexSaved,
        grad: FloatTensor<Self>,
        need: Needed,
        upsample: bool,
    ) -> Grads<Self> {
        let FlexSaved { weight, input } = saved;
        let (operand, dims @ [n, cin, h, w]) = match input {
            FlexInput::Tensor(x) => return generic_grads::<Flex>(x, weight, grad, need, upsample),
            FlexInput::Operand(operand, dims) => (Some(operand), dims),
            FlexInput::Shape(dims) => (None, dims),
        };
        // The forward took the kernels' path, so the weight and the output (and with it its
        // gradient) are non-empty f32 tensors of these shapes.
        let (Some((ws, [cout, _, _, _])), Some((gs, _))) = (flex4(&weight), flex4(&grad)) else {
            unreachable!("a conv3x3 on flex's kernels has an f32 weight and gradient")
        };
        let saved_operand = || {
            operand.as_deref().unwrap_or_else(|| {
                unreachable!("the forward keeps its operand when the weight is tracked")
            })
        };
        if upsample {
            let x = need.weight.then(|| match saved_operand() {
                Operand::ChannelsLast(x) => x,
                Operand::Padded(_) => unreachable!("an up_conv3x3 keeps its channels-last input"),
            });
            let (dx, dw) = upconv::grads(x, &ws, &gs, dims, need.input);
            return (
                dx.map(|d| flex_tensor(d, &[n, cin, h, w], &weight)),
                dw.map(|d| flex_tensor(d, &[cout, cin, 3, 3], &weight)),
            );
        }
        let g = kernels::Padded::from_nchw(&gs, n, cout, h, w);
        let dx = need.input.then(|| {
            let adjoint = kernels::adjoint(&ws, cout, cin);
            flex_tensor(
                kernels::forward(&g, &adjoint, cin),
                &[n, cin, h, w],
                &weight,
            )
        });
        let dw = need.weight.then(|| {
            let Operand::Padded(padded) = saved_operand() else {
                unreachable!("a conv3x3 keeps its padded input")
            };
            flex_tensor(
                kernels::weight_grad(padded, &g),
                &[cout, cin, 3, 3],
                &weight,
            )
        });
        (dx, dw)
    }
}

#[cfg(feature = "wgpu")]
impl Conv3x3Grads for burn::backend::Cube {
    type Saved = (FloatTensor<Self>, FloatTensor<Self>);

    fn conv3x3_saving(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        upsample: bool,
        _weight_grad: bool,
    ) -> (FloatTensor<Self>, Self::Saved) {
        (
            forward_of::<Self>(x.clone(), weight.clone(), upsample),
            (x, weight),
        )
    }

    fn conv3x3_grads(
        (x, weight): Self::Saved,
        grad: FloatTensor<Self>,
        need: Needed,
        upsample: bool,
    ) -> Grads<Self> {
        generic_grads::<Self>(x, weight, grad, need, upsample)
    }
}

/// [`flex_f32`] for a non-empty rank-4 tensor: its values and `[N, C, H, W]` (`None` sends an
/// empty or other tensor to the backend's generic path).
fn flex4(t: &FloatTensor<Flex>) -> Option<(Cow<'_, [f32]>, [usize; 4])> {
    let (values, dims) = flex_f32(t)?;
    let dims: [usize; 4] = dims.as_slice().try_into().ok()?;
    dims.iter().all(|&d| d > 0).then_some((values, dims))
}

fn same_padding() -> ConvOptions<2> {
    ConvOptions::new([1, 1], [1, 1], [1, 1], 1)
}

/// Bilinear x2 with half-pixel centres (PyTorch `align_corners=False`).
fn upsample_options() -> InterpolateOptions {
    InterpolateOptions::new(InterpolateMode::Bilinear).with_align_corners(false)
}

/// The backend's own bilinear x2 up-sampling of `[N, C, h, w]`.
fn upsample2_backend<B: Backend>(x: FloatTensor<B>) -> FloatTensor<B> {
    let [_, _, h, w] = x.shape().dims::<4>();
    B::interpolate(x, [2 * h, 2 * w], upsample_options())
}

/// The gradient with respect to the input: a forward convolution of the output gradient with
/// the channel-swapped, 180-degree-rotated kernel.
fn input_grad<B: Backend>(weight: FloatTensor<B>, grad: FloatTensor<B>) -> FloatTensor<B> {
    let adjoint = B::float_flip(B::float_swap_dims(weight, 0, 1), &[2, 3]);
    B::conv2d(grad, adjoint, None, same_padding())
}

/// How many slices the weight gradient's reduction axis is cut into (see [`weight_grad`]).
const REDUCTION_SPLIT: usize = 8;

/// The gradient with respect to the weight: one GEMM per kernel tap over the zero-padded,
/// channels-last, flattened input and output gradient (see the module documentation).
///
/// Each tap's GEMM has a small output (`Cin x Cout`, 64x64 to 384x128) and a long reduction
/// (`K` = every padded pixel of the batch, 18,496 to 69,696). Run as one GEMM it kept one of
/// the two cores busy for the smaller layers (85-170 GFLOP/s); cut into [`REDUCTION_SPLIT`]
/// slices of `K`, run as one batched matmul and summed, it ran at 200-280 GFLOP/s (measured
/// on this machine with flex's matmul).
fn weight_grad<B: Backend>(x: FloatTensor<B>, grad: FloatTensor<B>) -> FloatTensor<B> {
    let [n, cin, h, w] = x.shape().dims();
    let cout = grad.shape().dims::<4>()[1];
    let row = w + 2;
    // One zero image more than the batch, so that the reduction windows below can be rounded
    // up to a multiple of the split without leaving the arrays.
    let len = (n + 1) * (h + 2) * row;
    // [N, C, H, W] -> [(N + 1) * (H + 2) * (W + 2), C]: one copy that pads and transposes.
    let flat = |t: FloatTensor<B>, c: usize| {
        let nhwc = B::float_permute(t, &[0, 2, 3, 1]);
        let padded = B::float_pad(
            nhwc,
            &[(0, 1), (1, 1), (1, 1), (0, 0)],
            PadMode::Constant(0.0),
        );
        B::float_reshape(padded, Shape::new([len, c]))
    };
    let xs = flat(x, cin);
    // Every row where the padded gradient can be non-zero lies in
    // [row + 1, n (h + 2) row - row - 1); the window is that range rounded up to a multiple of
    // the split (the extra rows of the gradient are zero), and every tap's offset (at most
    // 2 row + 2) keeps it inside the arrays, which end at least (h + 2) row > 7 rows later.
    let start = row + 1;
    let valid = n * (h + 2) * row - 2 * row - 2;
    let window = valid.div_ceil(REDUCTION_SPLIT) * REDUCTION_SPLIT;
    let chunk = window / REDUCTION_SPLIT;
    let rows = |t: FloatTensor<B>, from: usize, c: usize| {
        let t = B::float_slice(t, &[Slice::from(from..from + window), Slice::from(0..c)]);
        B::float_reshape(t, Shape::new([REDUCTION_SPLIT, chunk, c]))
    };
    let g = rows(flat(grad, cout), start, cout);
    let taps = (0..9)
        .map(|k| {
            // start + (a - 1) * row + (b - 1) for tap (a, b) = (k / 3, k % 3).
            let xk = rows(xs.clone(), (k / 3) * row + k % 3, cin);
            // [S, Cin, K/S] x [S, K/S, Cout], summed over the S slices.
            let tap = B::float_sum_dim(B::float_matmul(B::float_swap_dims(xk, 1, 2), g.clone()), 0);
            B::float_reshape(tap, Shape::new([cin, cout, 1]))
        })
        .collect();
    let taps = B::float_reshape(B::float_cat(taps, 2), Shape::new([cin, cout, 3, 3]));
    B::float_swap_dims(taps, 0, 1)
}

impl<B: Backend + Conv3x3Backend + Conv3x3Grads, C: CheckpointStrategy> Conv3x3Backend
    for Autodiff<B, C>
{
    fn conv3x3(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        tracked_conv::<B, C>(x, weight, false)
    }

    fn up_conv3x3(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        tracked_conv::<B, C>(x, weight, true)
    }
}

/// The backward step of [`conv3x3`] (`upsample: false`) and [`up_conv3x3`] (`true`).
#[derive(Debug)]
struct Conv3x3Backward {
    upsample: bool,
}

impl<B: Backend + Conv3x3Grads> Backward<B, 2> for Conv3x3Backward {
    type State = B::Saved;

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_weight] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let need = Needed {
            input: node_x.is_some(),
            weight: node_weight.is_some(),
        };
        let (dx, dw) = B::conv3x3_grads(ops.state, grad, need, self.upsample);
        if let (Some(node), Some(dx)) = (node_x, dx) {
            grads.register::<B>(node.id, dx);
        }
        if let (Some(node), Some(dw)) = (node_weight, dw) {
            grads.register::<B>(node.id, dw);
        }
    }
}

/// The autodiff forward of both ops: the inner backend's forward, keeping what the backward
/// step needs when either operand is tracked.
fn tracked_conv<B: Backend + Conv3x3Backend + Conv3x3Grads, C: CheckpointStrategy>(
    x: FloatTensor<Autodiff<B, C>>,
    weight: FloatTensor<Autodiff<B, C>>,
    upsample: bool,
) -> FloatTensor<Autodiff<B, C>> {
    // The backward step asks for the weight's gradient exactly when the weight is tracked.
    let weight_grad = weight.is_tracked();
    match (Conv3x3Backward { upsample })
        .prepare::<C>([x.node(), weight.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let (output, saved) = B::conv3x3_saving(
                x.primitive().clone(),
                weight.primitive().clone(),
                upsample,
                weight_grad,
            );
            prep.finish(saved, output)
        }
        OpsKind::UnTracked(prep) => prep.finish(forward_of::<B>(
            x.into_primitive(),
            weight.into_primitive(),
            upsample,
        )),
    }
}

/// Bilinear x2 up-sampling (half-pixel centres, PyTorch `align_corners=False`) of `x`
/// `[N, Cin, h, w]` followed by a 3x3 convolution with `weight` `[Cout, Cin, 3, 3]` ->
/// `[N, Cout, 2h, 2w]`, as one op (on flex computed at the input's resolution, `upconv`: a
/// quarter of the multiply-adds of convolving the up-sampled batch).
pub fn up_conv3x3(x: Tensor<4>, weight: Tensor<4>) -> Tensor<4> {
    Tensor::from_dispatch(<Dispatch as Conv3x3Backend>::up_conv3x3(
        x.into_dispatch(),
        weight.into_dispatch(),
    ))
}

/// A 3x3 convolution (stride 1, zero padding 1, no bias) of `x` `[N, Cin, H, W]` with `weight`
/// `[Cout, Cin, 3, 3]`, with the backward pass of this module.
pub fn conv3x3(x: Tensor<4>, weight: Tensor<4>) -> Tensor<4> {
    Tensor::from_dispatch(<Dispatch as Conv3x3Backend>::conv3x3(
        x.into_dispatch(),
        weight.into_dispatch(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{default_autodiff_device, default_device};
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::{Distribution, Tolerance};

    fn random(shape: [usize; 4], seed_device: &burn::tensor::Device) -> Tensor<4> {
        Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), seed_device)
    }

    /// burn's own convolution with the same weight, the reference.
    fn reference(x: Tensor<4>, weight: Tensor<4>) -> Tensor<4> {
        burn::tensor::module::conv2d(x, weight, None, same_padding())
    }

    /// `op` against `reference` on both devices (to float rounding: on flex the op is this
    /// module's kernel, a different summation order).
    fn check_forward(
        op: fn(Tensor<4>, Tensor<4>) -> Tensor<4>,
        reference: fn(Tensor<4>, Tensor<4>) -> Tensor<4>,
        x_shape: [usize; 4],
        w_shape: [usize; 4],
    ) {
        for device in [default_device(), default_autodiff_device()] {
            let x = random(x_shape, &device);
            let w = random(w_shape, &device);
            op(x.clone(), w.clone())
                .into_data()
                .assert_approx_eq::<f32>(
                    &reference(x, w).into_data(),
                    Tolerance::<f32>::absolute(1e-5),
                );
        }
    }

    #[test]
    fn forward_matches_burn_conv2d_on_both_devices() {
        check_forward(conv3x3, reference, [2, 5, 7, 6], [4, 5, 3, 3]);
    }

    /// A strided (permuted) input goes through the kernels like a contiguous one.
    #[test]
    fn strided_input_is_handled() {
        let device = default_device();
        let x = random([2, 6, 5, 3], &device).permute([0, 3, 1, 2]);
        let w = random([4, 3, 3, 3], &device);
        conv3x3(x.clone(), w.clone())
            .into_data()
            .assert_approx_eq::<f32>(
                &reference(x, w).into_data(),
                Tolerance::<f32>::absolute(1e-5),
            );
    }

    /// Gradients of a non-uniform loss (so every output position weighs differently) with
    /// respect to input and weight, against burn's `conv2d` backward, on a non-square image.
    #[test]
    fn gradients_match_burn_conv2d() {
        let device = default_autodiff_device();
        let x = random([3, 6, 5, 8], &device);
        let w = random([4, 6, 3, 3], &device);
        let probe = random([3, 4, 5, 8], &device);
        let grads_of = |f: fn(Tensor<4>, Tensor<4>) -> Tensor<4>| {
            let (xt, wt) = (x.clone().require_grad(), w.clone().require_grad());
            let grads = (f(xt.clone(), wt.clone()) * probe.clone()).sum().backward();
            (
                xt.grad(&grads).expect("input gradient"),
                wt.grad(&grads).expect("weight gradient"),
            )
        };
        let (dx, dw) = grads_of(conv3x3);
        let (dx_ref, dw_ref) = grads_of(reference);
        let tol = Tolerance::<f32>::absolute(1e-4);
        dx.into_data()
            .assert_approx_eq::<f32>(&dx_ref.into_data(), tol);
        dw.into_data()
            .assert_approx_eq::<f32>(&dw_ref.into_data(), tol);
    }

    /// With only one of input and weight tracked: that one's gradient is the reference's and
    /// the other has none.
    fn check_one_sided(x_shape: [usize; 4], track_input: bool) {
        let device = default_autodiff_device();
        let x = random(x_shape, &device);
        let w = random([2, x_shape[1], 3, 3], &device);
        let (x, w) = if track_input {
            (x.require_grad(), w)
        } else {
            (x, w.require_grad())
        };
        let (tracked, untracked) = if track_input { (&x, &w) } else { (&w, &x) };
        let loss = |f: fn(Tensor<4>, Tensor<4>) -> Tensor<4>| {
            f(x.clone(), w.clone()).powi_scalar(2).sum().backward()
        };
        let grads = loss(conv3x3);
        assert!(untracked.grad(&grads).is_none());
        let ours = tracked
            .grad(&grads)
            .expect("gradient of the tracked tensor");
        let reference_grads = loss(reference);
        ours.into_data().assert_approx_eq::<f32>(
            &tracked
                .grad(&reference_grads)
                .expect("reference gradient")
                .into_data(),
            Tolerance::<f32>::absolute(1e-4),
        );
    }

    /// The decoder's first convolution sees frozen features: only the weight is tracked.
    #[test]
    fn weight_gradient_alone_matches_and_input_has_none() {
        check_one_sided([2, 3, 4, 4], false);
    }

    /// Adaptation stage 2 freezes block 1's convolutions but trains the batch norms before
    /// them: only the input is tracked, and its gradient is still the reference's.
    #[test]
    fn input_gradient_alone_matches_and_weight_has_none() {
        check_one_sided([2, 3, 5, 4], true);
    }

    /// burn's own bilinear x2 up-sampling followed by its `conv2d`, the reference of
    /// [`up_conv3x3`].
    fn up_reference(x: Tensor<4>, weight: Tensor<4>) -> Tensor<4> {
        let [_, _, h, w] = x.dims();
        let up = burn::tensor::module::interpolate(
            x,
            upsample_options().with_output_size([2 * h, 2 * w]),
        );
        reference(up, weight)
    }

    #[test]
    fn up_conv_forward_matches_burn_on_both_devices() {
        check_forward(up_conv3x3, up_reference, [2, 5, 4, 7], [3, 5, 3, 3]);
    }

    /// Both gradients of the fused op against burn's autodiff through `interpolate` and
    /// `conv2d`, together and one at a time.
    #[test]
    fn up_conv_gradients_match_burn() {
        let device = default_autodiff_device();
        let x = random([2, 4, 3, 5], &device);
        let w = random([3, 4, 3, 3], &device);
        let probe = random([2, 3, 6, 10], &device);
        let tol = Tolerance::<f32>::absolute(1e-4);
        for (track_x, track_w) in [(true, true), (true, false), (false, true)] {
            let grads_of = |f: fn(Tensor<4>, Tensor<4>) -> Tensor<4>| {
                let xt = if track_x {
                    x.clone().require_grad()
                } else {
                    x.clone()
                };
                let wt = if track_w {
                    w.clone().require_grad()
                } else {
                    w.clone()
                };
                let grads = (f(xt.clone(), wt.clone()) * probe.clone()).sum().backward();
                (xt.grad(&grads), wt.grad(&grads))
            };
            let (dx, dw) = grads_of(up_conv3x3);
            let (dx_ref, dw_ref) = grads_of(up_reference);
            assert_eq!((dx.is_some(), dw.is_some()), (track_x, track_w));
            if let (Some(a), Some(b)) = (dx, dx_ref) {
                a.into_data().assert_approx_eq::<f32>(&b.into_data(), tol);
            }
            if let (Some(a), Some(b)) = (dw, dw_ref) {
                a.into_data().assert_approx_eq::<f32>(&b.into_data(), tol);
            }
        }
    }

    /// A module's conv weight works unchanged through this op (the decoder keeps burn's
    /// `Conv2d` modules for their parameters).
    #[test]
    fn conv2d_module_weight_gives_the_module_output() {
        let device = default_device();
        let conv = Conv2dConfig::new([3, 2], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .with_bias(false)
            .init(&device);
        let x = random([1, 3, 6, 5], &device);
        conv3x3(x.clone(), conv.weight.val())
            .into_data()
            .assert_approx_eq::<f32>(&conv.forward(x).into_data(), Tolerance::default());
    }
}
