//! Batch normalisation followed by ReLU as one op, with a handwritten backward pass.
//!
//! `y = relu(gamma (x - mean) / sqrt(var + eps) + beta)`, per channel (axis 1 of
//! `[N, C, H, W]`). The statistics are inputs: the batch's own (training with batch
//! statistics, [`NormReluBackend::channel_statistics`]) or the running ones. With
//! `v = gamma (x - mean) / sqrt(var + eps) + beta`, `g = dy [v > 0]` (the ReLU's gradient,
//! `[y > 0]` read from the output),
//! `x^ = (x - mean) / sqrt(var + eps)` and `M = N H W` values per channel:
//!
//! - `dbeta = sum g`, `dgamma = sum g x^` (sums per channel over batch and space);
//! - running statistics (constants): `dx = gamma / sqrt(var + eps) g`;
//! - batch statistics (functions of `x`, biased variance; Ioffe & Szegedy 2015, eq. in sec.
//!   3): `dx = gamma / sqrt(var + eps) (g - sum(g) / M - x^ sum(g x^) / M)`.
//!
//! burn's `batch_norm_train` backward on flex is composed of about a dozen full-size tensor
//! ops; the flex kernels here make one pass for the statistics, one for the output, and two for
//! the gradient (per-channel sums, then `dx`), with `f64` accumulators. Other backends (wgpu)
//! run the same formulas as backend tensor ops. Tests compare both with burn's `BatchNorm`
//! module and ReLU, values and gradients, in both modes.

use burn::backend::autodiff::{
    Autodiff,
    checkpoint::{base::Checkpointer, strategy::CheckpointStrategy},
    grads::Gradients,
    ops::{Backward, Ops, OpsKind},
};
use burn::backend::ops::{ActivationOps, ModuleOps};
use burn::backend::{
    Backend, Dispatch, Flex, TensorMetadata, backend_extension, tensor::FloatTensor,
};
use burn::tensor::{Scalar, Shape, Tensor};

use crate::flex_raw::{flex_f32, flex_tensor};
use rayon::prelude::*;

/// Batch norm + ReLU and the per-channel batch statistics, as backend ops.
#[backend_extension(Flex, Autodiff, Cube: cfg(feature = "wgpu"))]
pub trait NormReluBackend: Backend {
    /// `relu(gamma (x - mean) / sqrt(var + eps) + beta)` for `x` `[N, C, H, W]` and `[C]`
    /// parameters and statistics. `batch_statistics` says whether `mean` and `var` are `x`'s
    /// own (their gradient then flows back into `x`).
    fn norm_relu(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        epsilon: f64,
        batch_statistics: bool,
    ) -> FloatTensor<Self> {
        let _ = batch_statistics;
        Self::relu(Self::batch_norm(x, gamma, beta, mean, var, epsilon))
    }

    /// The per-channel mean and biased variance of `x` `[N, C, H, W]` over batch and space,
    /// as one `[2, C]` tensor (row 0 the mean, row 1 the variance). Not differentiated.
    fn channel_statistics(x: FloatTensor<Self>) -> FloatTensor<Self> {
        generic_channel_statistics::<Self>(x)
    }
}

/// Mean over axes 0, 2 and 3, kept as `[1, C, 1, 1]`.
fn mean_nhw<B: Backend>(t: FloatTensor<B>) -> FloatTensor<B> {
    let [n, _, h, w] = t.shape().dims::<4>();
    B::float_div_scalar(sum_nhw::<B>(t), Scalar::Float((n * h * w) as f64))
}

/// Sum over axes 0, 2 and 3, kept as `[1, C, 1, 1]`.
fn sum_nhw<B: Backend>(t: FloatTensor<B>) -> FloatTensor<B> {
    B::float_sum_dim(B::float_sum_dim(B::float_sum_dim(t, 0), 2), 3)
}

/// The gradients `(dx, dgamma, dbeta)` of [`NormReluBackend::norm_relu`] for the output
/// gradient `grad`; `output` is the op's output. The default is the formulas of the module
/// documentation as backend tensor ops; flex runs its own kernels.
pub trait NormReluGrads: Backend {
    /// See the trait documentation.
    #[allow(clippy::too_many_arguments)]
    fn norm_relu_grads(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        output: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        epsilon: f64,
        batch_statistics: bool,
    ) -> [FloatTensor<Self>; 3] {
        generic_grads::<Self>(x, gamma, mean, var, output, grad, epsilon, batch_statistics)
    }
}

impl NormReluBackend for Flex {
    fn norm_relu(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        epsilon: f64,
        _batch_statistics: bool,
    ) -> FloatTensor<Self> {
        let (Some((xs, dims)), Some((gs, _)), Some((bs, _)), Some((ms, _)), Some((vs, _))) = (
            flex_f32(&x),
            flex_f32(&gamma),
            flex_f32(&beta),
            flex_f32(&mean),
            flex_f32(&var),
        ) else {
            return Self::relu(Self::batch_norm(x, gamma, beta, mean, var, epsilon));
        };
        let Some([_, c, h, w]) = dims4(&dims) else {
            return Self::relu(Self::batch_norm(x, gamma, beta, mean, var, epsilon));
        };
        let (scale, shift): (Vec<f32>, Vec<f32>) = (0..c)
            .map(|k| {
                let a = f64::from(gs[k]) / (f64::from(vs[k]) + epsilon).sqrt();
                (a as f32, (f64::from(bs[k]) - f64::from(ms[k]) * a) as f32)
            })
            .unzip();
        let mut out = vec![0.0f32; xs.len()];
        out.par_chunks_mut(h * w)
            .zip(xs.par_chunks(h * w))
            .enumerate()
            .for_each(|(plane, (o, xp))| {
                let (a, b) = (scale[plane % c], shift[plane % c]);
                for (o, &v) in o.iter_mut().zip(xp) {
                    *o = (a * v + b).max(0.0);
                }
            });
        flex_tensor(out, &dims, &x)
    }

    fn channel_statistics(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let Some((xs, Some([n, c, h, w]))) = flex_f32(&x).map(|(v, d)| (v, dims4(&d))) else {
            return generic_channel_statistics::<Self>(x);
        };
        let count = (n * h * w) as f64;
        let stats: Vec<(f64, f64)> = (0..c)
            .into_par_iter()
            .map(|k| {
                let (mut s, mut s2) = (0.0f64, 0.0f64);
                for ni in 0..n {
                    for &v in &xs[(ni * c + k) * h * w..(ni * c + k + 1) * h * w] {
                        let v = f64::from(v);
                        s += v;
                        s2 += v * v;
                    }
                }
                let mean = s / count;
                (mean, (s2 / count - mean * mean).max(0.0))
            })
            .collect();
        let mut out: Vec<f32> = stats.iter().map(|s| s.0 as f32).collect();
        out.extend(stats.iter().map(|s| s.1 as f32));
        flex_tensor(out, &[2, c], &x)
    }
}

/// The mean and biased variance as backend tensor ops (any backend), `[2, C]`.
fn generic_channel_statistics<B: Backend>(x: FloatTensor<B>) -> FloatTensor<B> {
    let [_, c, _, _] = x.shape().dims::<4>();
    let mean = mean_nhw::<B>(x.clone());
    let centred = B::float_sub(x, mean.clone());
    let var = mean_nhw::<B>(B::float_mul(centred.clone(), centred));
    let rows = [mean, var].map(|t| B::float_reshape(t, Shape::new([1, c])));
    B::float_cat(rows.to_vec(), 0)
}

impl NormReluGrads for Flex {
    fn norm_relu_grads(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        output: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        epsilon: f64,
        batch_statistics: bool,
    ) -> [FloatTensor<Self>; 3] {
        let raw = (
            flex_f32(&x),
            flex_f32(&gamma),
            flex_f32(&mean),
            flex_f32(&var),
            flex_f32(&output),
            flex_f32(&grad),
        );
        let (
            Some((xs, dims)),
            Some((gam, _)),
            Some((ms, _)),
            Some((vs, _)),
            Some((ys, _)),
            Some((dys, _)),
        ) = raw
        else {
            return generic_grads::<Self>(
                x,
                gamma,
                mean,
                var,
                output,
                grad,
                epsilon,
                batch_statistics,
            );
        };
        let Some([n, c, h, w]) = dims4(&dims) else {
            return generic_grads::<Self>(
                x,
                gamma,
                mean,
                var,
                output,
                grad,
                epsilon,
                batch_statistics,
            );
        };
        let hw = h * w;
        let inv: Vec<f64> = (0..c)
            .map(|k| 1.0 / (f64::from(vs[k]) + epsilon).sqrt())
            .collect();
        // Pass 1: per channel, sum g and sum g x^.
        let sums: Vec<(f64, f64)> = (0..c)
            .into_par_iter()
            .map(|k| {
                let (m, i) = (f64::from(ms[k]), inv[k]);
                let (mut sg, mut sgx) = (0.0f64, 0.0f64);
                for ni in 0..n {
                    let r = (ni * c + k) * hw..(ni * c + k + 1) * hw;
                    for ((&xv, &yv), &dy) in xs[r.clone()].iter().zip(&ys[r.clone()]).zip(&dys[r]) {
                        if yv > 0.0 {
                            let g = f64::from(dy);
                            sg += g;
                            sgx += g * (f64::from(xv) - m) * i;
                        }
                    }
                }
                (sg, sgx)
            })
            .collect();
        // Pass 2: dx.
        let count = (n * hw) as f64;
        let mut dx = vec![0.0f32; xs.len()];
        dx.par_chunks_mut(hw).enumerate().for_each(|(plane, d)| {
            let k = plane % c;
            let r = plane * hw..(plane + 1) * hw;
            let a = (f64::from(gam[k]) * inv[k]) as f32;
            let (m, i) = (ms[k], inv[k] as f32);
            let (mg, mgx) = if batch_statistics {
                ((sums[k].0 / count) as f32, (sums[k].1 / count) as f32)
            } else {
                (0.0, 0.0)
            };
            for (((d, &xv), &yv), &dy) in d
                .iter_mut()
                .zip(&xs[r.clone()])
                .zip(&ys[r.clone()])
                .zip(&dys[r])
            {
                let g = if yv > 0.0 { dy } else { 0.0 };
                *d = if batch_statistics {
                    a * (g - mg - (xv - m) * i * mgx)
                } else {
                    a * g
                };
            }
        });
        let dgamma: Vec<f32> = sums.iter().map(|s| s.1 as f32).collect();
        let dbeta: Vec<f32> = sums.iter().map(|s| s.0 as f32).collect();
        [
            flex_tensor(dx, &dims, &x),
            flex_tensor(dgamma, &[c], &x),
            flex_tensor(dbeta, &[c], &x),
        ]
    }
}

/// The formulas of the module documentation as backend tensor ops (any backend).
#[allow(clippy::too_many_arguments)]
fn generic_grads<B: Backend>(
    x: FloatTensor<B>,
    gamma: FloatTensor<B>,
    mean: FloatTensor<B>,
    var: FloatTensor<B>,
    output: FloatTensor<B>,
    grad: FloatTensor<B>,
    epsilon: f64,
    batch_statistics: bool,
) -> [FloatTensor<B>; 3] {
    let [n, c, h, w] = x.shape().dims::<4>();
    let per_channel = Shape::new([1, c, 1, 1]);
    let inv_std = B::float_reshape(
        B::float_recip(B::float_sqrt(B::float_add_scalar(
            var,
            Scalar::Float(epsilon),
        ))),
        per_channel.clone(),
    );
    let xhat = B::float_mul(
        B::float_sub(x, B::float_reshape(mean, per_channel.clone())),
        inv_std.clone(),
    );
    let g = B::relu_backward(output, grad);
    let sum_g = sum_nhw::<B>(g.clone());
    let sum_gx = sum_nhw::<B>(B::float_mul(g.clone(), xhat.clone()));
    let scale = B::float_mul(B::float_reshape(gamma, per_channel), inv_std);
    let dx = if batch_statistics {
        let count = Scalar::Float((n * h * w) as f64);
        let centred = B::float_sub(g, B::float_div_scalar(sum_g.clone(), count));
        let projected = B::float_mul(xhat, B::float_div_scalar(sum_gx.clone(), count));
        B::float_mul(scale, B::float_sub(centred, projected))
    } else {
        B::float_mul(scale, g)
    };
    [
        dx,
        B::float_reshape(sum_gx, Shape::new([c])),
        B::float_reshape(sum_g, Shape::new([c])),
    ]
}

#[cfg(feature = "wgpu")]
impl NormReluBackend for burn::backend::Cube {}

#[cfg(feature = "wgpu")]
impl NormReluGrads for burn::backend::Cube {}

impl<B: Backend + NormReluBackend + NormReluGrads, C: CheckpointStrategy> NormReluBackend
    for Autodiff<B, C>
{
    fn norm_relu(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        epsilon: f64,
        batch_statistics: bool,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct NormReluBackward {
            epsilon: f64,
            batch_statistics: bool,
        }

        impl<B: Backend + NormReluGrads> Backward<B, 3> for NormReluBackward {
            /// `(x, gamma, mean, var, output)`.
            type State = (
                FloatTensor<B>,
                FloatTensor<B>,
                FloatTensor<B>,
                FloatTensor<B>,
                FloatTensor<B>,
            );

            fn backward(
                self,
                ops: Ops<Self::State, 3>,
                grads: &mut Gradients,
                _checkpointer: &mut Checkpointer,
            ) {
                let [node_x, node_gamma, node_beta] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (x, gamma, mean, var, output) = ops.state;
                let [dx, dgamma, dbeta] = B::norm_relu_grads(
                    x,
                    gamma,
                    mean,
                    var,
                    output,
                    grad,
                    self.epsilon,
                    self.batch_statistics,
                );
                for (node, g) in [(node_x, dx), (node_gamma, dgamma), (node_beta, dbeta)] {
                    if let Some(node) = node {
                        grads.register::<B>(node.id, g);
                    }
                }
            }
        }

        // The statistics are inputs but not differentiated through: with batch statistics
        // their dependence on `x` is inside the formula for dx.
        let (mean_p, var_p) = (mean.into_primitive(), var.into_primitive());
        match (NormReluBackward {
            epsilon,
            batch_statistics,
        })
        .prepare::<C>([x.node(), gamma.node(), beta.node()])
        .compute_bound()
        .stateful()
        {
            OpsKind::Tracked(prep) => {
                let xp = x.primitive().clone();
                let gp = gamma.primitive().clone();
                let output = B::norm_relu(
                    xp.clone(),
                    gp.clone(),
                    beta.into_primitive(),
                    mean_p.clone(),
                    var_p.clone(),
                    epsilon,
                    batch_statistics,
                );
                prep.finish((xp, gp, mean_p, var_p, output.clone()), output)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::norm_relu(
                x.into_primitive(),
                gamma.into_primitive(),
                beta.into_primitive(),
                mean_p,
                var_p,
                epsilon,
                batch_statistics,
            )),
        }
    }
}

/// `[N, C, H, W]`, or `None` for another rank or an empty tensor (the generic path).
fn dims4(dims: &[usize]) -> Option<[usize; 4]> {
    let dims: [usize; 4] = dims.try_into().ok()?;
    dims.iter().all(|&d| d > 0).then_some(dims)
}

/// `relu(batch_norm(x))` with `bn`'s parameters, exactly as burn's `BatchNorm::forward`
/// followed by ReLU chooses its mode: batch statistics (and a momentum update of the running
/// statistics, with the biased batch variance, as burn does) when `x` is on an autodiff device
/// and the layer's `training` flag is set; the running statistics otherwise.
pub fn batch_norm_relu(bn: &burn::nn::BatchNorm, x: Tensor<4>) -> Tensor<4> {
    let device = x.device();
    let training = device.is_autodiff() && bn.training.is_enabled();
    let (mean, var) = if training {
        let inner = x.clone().detach().inner();
        let stats: Tensor<2> = Tensor::from_dispatch(
            <Dispatch as NormReluBackend>::channel_statistics(inner.into_dispatch()),
        );
        let stats = Tensor::from_inner(stats);
        let [_, c] = stats.dims();
        let mean: Tensor<1> = stats.clone().narrow(0, 0, 1).reshape([c]);
        let var: Tensor<1> = stats.narrow(0, 1, 1).reshape([c]);
        let m = bn.momentum;
        let running_mean = bn.running_mean.value_sync().to_device(&device);
        let running_var = bn.running_var.value_sync().to_device(&device);
        bn.running_mean.update(
            running_mean
                .mul_scalar(1.0 - m)
                .add(mean.clone().mul_scalar(m))
                .detach(),
        );
        bn.running_var.update(
            running_var
                .mul_scalar(1.0 - m)
                .add(var.clone().mul_scalar(m))
                .detach(),
        );
        (mean, var)
    } else {
        (
            bn.running_mean.value().to_device(&device),
            bn.running_var.value().to_device(&device),
        )
    };
    Tensor::from_dispatch(<Dispatch as NormReluBackend>::norm_relu(
        x.into_dispatch(),
        bn.gamma.val().into_dispatch(),
        bn.beta.val().into_dispatch(),
        mean.into_dispatch(),
        var.into_dispatch(),
        bn.epsilon,
        training,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{default_autodiff_device, default_device};
    use burn::nn::BatchNormConfig;
    use burn::tensor::activation::relu;
    use burn::tensor::{Distribution, TensorData, Tolerance};

    fn random<const D: usize>(shape: [usize; D], device: &burn::tensor::Device) -> Tensor<D> {
        Tensor::<D>::random(shape, Distribution::Normal(0.3, 1.0), device)
    }

    /// A batch norm with non-trivial parameters and running statistics (fresh storage per
    /// call: clones of a module share their running state).
    fn layer(c: usize, device: &burn::tensor::Device) -> burn::nn::BatchNorm {
        let ramp = |a: f32, b: f32| {
            Tensor::<1>::from_floats(
                (0..c)
                    .map(|k| a + b * k as f32)
                    .collect::<Vec<_>>()
                    .as_slice(),
                device,
            )
        };
        let mut bn = BatchNormConfig::new(c).with_momentum(0.2).init(device);
        bn.gamma = burn::module::Param::from_tensor(ramp(0.8, 0.1));
        bn.beta = burn::module::Param::from_tensor(ramp(-0.1, 0.05));
        bn.running_mean = burn::module::RunningState::new(ramp(0.05, 0.02));
        bn.running_var = burn::module::RunningState::new(ramp(0.5, 0.1));
        bn
    }

    /// Inference: the running statistics, the same values as burn's module + ReLU.
    #[test]
    fn inference_matches_burn() {
        let device = default_device();
        let bn = layer(5, &device);
        let x = random([3, 5, 4, 6], &device);
        batch_norm_relu(&bn, x.clone())
            .into_data()
            .assert_approx_eq::<f32>(
                &relu(bn.forward(x)).into_data(),
                Tolerance::<f32>::absolute(1e-5),
            );
    }

    /// Training with batch statistics and with running statistics: output, running-statistic
    /// update and the gradients of x, gamma and beta against burn's module + ReLU.
    #[test]
    fn training_matches_burn_in_both_modes() {
        let device = default_autodiff_device();
        let probe = random([3, 5, 4, 6], &device);
        let tol = Tolerance::<f32>::absolute(2e-4);
        for batch_statistics in [true, false] {
            let mut reference = layer(5, &device);
            let mut ours = layer(5, &device);
            reference.training = burn::module::Param::from_bool(batch_statistics);
            ours.training = burn::module::Param::from_bool(batch_statistics);
            let x = random([3, 5, 4, 6], &device);
            let run =
                |bn: &burn::nn::BatchNorm,
                 f: &dyn Fn(&burn::nn::BatchNorm, Tensor<4>) -> Tensor<4>| {
                    let xt = x.clone().require_grad();
                    let y = f(bn, xt.clone());
                    let grads = (y.clone() * probe.clone()).sum().backward();
                    (
                        y,
                        xt.grad(&grads).expect("dx"),
                        bn.gamma.val().grad(&grads).expect("dgamma"),
                        bn.beta.val().grad(&grads).expect("dbeta"),
                    )
                };
            let a = run(&ours, &|bn, x| batch_norm_relu(bn, x));
            let b = run(&reference, &|bn, x| relu(bn.forward(x)));
            a.0.into_data()
                .assert_approx_eq::<f32>(&b.0.into_data(), tol);
            a.1.into_data()
                .assert_approx_eq::<f32>(&b.1.into_data(), tol);
            a.2.into_data()
                .assert_approx_eq::<f32>(&b.2.into_data(), tol);
            a.3.into_data()
                .assert_approx_eq::<f32>(&b.3.into_data(), tol);
            ours.running_mean
                .value()
                .into_data()
                .assert_approx_eq::<f32>(&reference.running_mean.value().into_data(), tol);
            ours.running_var
                .value()
                .into_data()
                .assert_approx_eq::<f32>(&reference.running_var.value().into_data(), tol);
        }
    }

    /// A flex primitive of deterministic values in [-1, 1).
    fn primitive(shape: &[usize], seed: u32) -> FloatTensor<Flex> {
        let len: usize = shape.iter().product();
        let values = (0..len)
            .map(|i| ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) >> 8) as f32)
            .map(|v| v / (1u32 << 24) as f32 * 2.0 - 1.0)
            .collect::<Vec<_>>();
        FloatTensor::<Flex>::from_data(TensorData::new(values, shape.to_vec()))
    }

    /// The backend-generic formulas (wgpu's path) and the flex kernels give the same
    /// gradients and statistics, in both modes.
    #[test]
    fn generic_formulas_agree_with_the_flex_kernels() {
        let shape = [3, 4, 5, 6];
        let (x, grad) = (primitive(&shape, 1), primitive(&shape, 2));
        let gamma = primitive(&[4], 3);
        let stats = <Flex as NormReluBackend>::channel_statistics(x.clone());
        stats.clone().into_data().assert_approx_eq::<f32>(
            &generic_channel_statistics::<Flex>(x.clone()).into_data(),
            Tolerance::<f32>::absolute(1e-5),
        );
        let row = |r: usize| {
            let data = stats.clone().into_data();
            let values = data.as_slice::<f32>().expect("f32 statistics");
            FloatTensor::<Flex>::from_data(TensorData::new(
                values[r * 4..(r + 1) * 4].to_vec(),
                vec![4],
            ))
        };
        let (mean, var) = (row(0), row(1));
        let output = <Flex as NormReluBackend>::norm_relu(
            x.clone(),
            gamma.clone(),
            primitive(&[4], 4),
            mean.clone(),
            var.clone(),
            1e-5,
            true,
        );
        for batch_statistics in [true, false] {
            let args = || {
                (
                    x.clone(),
                    gamma.clone(),
                    mean.clone(),
                    var.clone(),
                    output.clone(),
                    grad.clone(),
                )
            };
            let (a, b, c, d, e, f) = args();
            let ours =
                <Flex as NormReluGrads>::norm_relu_grads(a, b, c, d, e, f, 1e-5, batch_statistics);
            let (a, b, c, d, e, f) = args();
            let generic = generic_grads::<Flex>(a, b, c, d, e, f, 1e-5, batch_statistics);
            for (o, g) in ours.into_iter().zip(generic) {
                o.into_data()
                    .assert_approx_eq::<f32>(&g.into_data(), Tolerance::<f32>::absolute(1e-4));
            }
        }
    }

    /// The flex statistics kernel against the generic formula.
    #[test]
    fn channel_statistics_are_mean_and_biased_variance() {
        let device = default_device();
        let x = random([4, 3, 5, 2], &device);
        let stats: Tensor<2> = Tensor::from_dispatch(
            <Dispatch as NormReluBackend>::channel_statistics(x.clone().into_dispatch()),
        );
        let mean = x
            .clone()
            .mean_dim(0)
            .mean_dim(2)
            .mean_dim(3)
            .reshape([1, 3]);
        let var = (x.clone() - mean.clone().reshape([1, 3, 1, 1]))
            .powi_scalar(2)
            .mean_dim(0)
            .mean_dim(2)
            .mean_dim(3)
            .reshape([1, 3]);
        stats.into_data().assert_approx_eq::<f32>(
            &Tensor::cat(vec![mean, var], 0).into_data(),
            Tolerance::<f32>::absolute(1e-5),
        );
    }
}
