//! The decoder's 3x3 convolution (stride 1, zero padding 1, no bias) as a burn backend
//! extension with a handwritten backward pass.
//!
//! The forward pass is the backend's own `conv2d`. The backward pass is where burn's generic
//! one was slow on flex: it computes the weight gradient as a convolution of the swapped input
//! with the output gradient as a 32x32 or 64x64 "kernel", a GEMM whose one side has nine rows,
//! and the input gradient as a transposed convolution. Measured on this 2-core machine
//! (`cargo xtask bench decoder`), both ran at a third to a half of flex's matmul rate. Here:
//!
//! - **Input gradient**: the adjoint of a stride-1, pad-1 3x3 convolution is another one, with
//!   the kernel's two channel axes swapped and its taps rotated by 180 degrees:
//!   `dX[ci, y, x] = sum_{co, a, b} dY[co, y + 1 - a, x + 1 - b] W[co, ci, a, b]`
//!   `= conv(dY, W')[ci, y, x]` with `W'[ci, co, a, b] = W[co, ci, 2 - a, 2 - b]`. It runs on the
//!   backend's forward convolution, the fast path.
//! - **Weight gradient**: nine GEMMs, one per kernel tap, on zero-padded channels-last copies of
//!   the input and of the output gradient, flattened to `[(N + 1) * (H + 2) * (W + 2), C]` (one
//!   zero image more than the batch, see `weight_grad`). In that flat layout a tap `(a, b)` is
//!   a constant row offset `s = (a - 1)(W + 2) + (b - 1)`, so
//!   `dW[:, :, a, b]^T = X[p + s, :]^T G[p, :]` summed over the flat positions `p` where `G`
//!   (the padded gradient) can be non-zero: a `[Cin, K] x [K, Cout]` GEMM on row windows of the
//!   two arrays, which flex's matmul (the `gemm` crate) reads in place. The padding ring of `G`
//!   is zero, so no product crosses an image border, and the reduction over the batch is inside
//!   the GEMM (cut into slices so that both cores share it, see `weight_grad`).
//!
//! Both formulas are the textbook identities of convolution backpropagation; the parity tests
//! below compare them with burn's own `conv2d` gradients.

use burn::backend::autodiff::{
    Autodiff,
    checkpoint::{base::Checkpointer, strategy::CheckpointStrategy},
    grads::Gradients,
    ops::{Backward, Ops, OpsKind},
};
use burn::backend::{
    Backend, Dispatch, Flex, TensorMetadata, backend_extension, tensor::FloatTensor,
};
use burn::tensor::ops::{ConvOptions, PadMode};
use burn::tensor::{Shape, Slice, Tensor};

/// A 3x3 convolution with stride 1, zero padding 1 and no bias, differentiated by the formulas
/// in the module documentation.
#[backend_extension(Flex, Autodiff, Cube: cfg(feature = "wgpu"))]
pub trait Conv3x3Backend: Backend {
    /// `x` `[N, Cin, H, W]`, `weight` `[Cout, Cin, 3, 3]` -> `[N, Cout, H, W]`.
    fn conv3x3(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::conv2d(x, weight, None, same_padding())
    }
}

impl Conv3x3Backend for Flex {}

#[cfg(feature = "wgpu")]
impl Conv3x3Backend for burn::backend::Cube {}

fn same_padding() -> ConvOptions<2> {
    ConvOptions::new([1, 1], [1, 1], [1, 1], 1)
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

impl<B: Backend + Conv3x3Backend, C: CheckpointStrategy> Conv3x3Backend for Autodiff<B, C> {
    fn conv3x3(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct Conv3x3Backward;

        impl<B: Backend> Backward<B, 2> for Conv3x3Backward {
            type State = (FloatTensor<B>, FloatTensor<B>);

            fn backward(
                self,
                ops: Ops<Self::State, 2>,
                grads: &mut Gradients,
                _checkpointer: &mut Checkpointer,
            ) {
                let [node_x, node_weight] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (x, weight) = ops.state;
                if let Some(node) = node_x {
                    grads.register::<B>(node.id, input_grad::<B>(weight, grad.clone()));
                }
                if let Some(node) = node_weight {
                    grads.register::<B>(node.id, weight_grad::<B>(x, grad));
                }
            }
        }

        match Conv3x3Backward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let xp = x.primitive().clone();
                let wp = weight.primitive().clone();
                let output = B::conv3x3(xp.clone(), wp.clone());
                prep.finish((xp, wp), output)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::conv3x3(x.into_primitive(), weight.into_primitive()))
            }
        }
    }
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

    /// The forward is burn's own `conv2d`, bit for bit (so switching the decoder to this op
    /// changed no prediction of a given model).
    #[test]
    fn forward_is_burn_conv2d_exactly_on_both_devices() {
        for device in [default_device(), default_autodiff_device()] {
            let x = random([2, 5, 7, 6], &device);
            let w = random([4, 5, 3, 3], &device);
            conv3x3(x.clone(), w.clone())
                .into_data()
                .assert_eq(&reference(x, w).into_data(), true);
        }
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
