//! The optimisation loop shared by source training and adaptation: AdamW over whichever
//! parameters of a module require gradients, a per-step learning-rate schedule, NaN guarding,
//! and saving / restoring the module and optimiser state for `--resume`.
//!
//! The caller decides *what* trains (freeze the rest of the module before handing it over, e.g.
//! with the decoder's per-phase freezing), *which loss* (a closure from the module to a scalar
//! tensor), and *where targets come from* (the closure captures them).

use std::sync::Mutex;

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer, OptimizerRecord};
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device, Tensor};

use crate::config::{OptimizerConfig, ScheduleConfig};
use crate::error::TrainError;

/// Serialises seeded initialisation: burn's device seed is process-global, so two models built
/// concurrently from seeds would interleave their random draws.
static SEED_LOCK: Mutex<()> = Mutex::new(());

/// Build something random (a model's initial weights) reproducibly: seed `device`, then run
/// `init` while holding a process-wide lock, so concurrent seeded builds cannot interleave.
pub fn seeded<T>(device: &Device, seed: u64, init: impl FnOnce() -> T) -> T {
    let _guard = SEED_LOCK
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    device.seed(seed);
    init()
}

/// AdamW with a learning-rate schedule over a module.
pub struct Trainer<M: Module> {
    model: M,
    optimizer: ModuleOptimizer,
    base_lr: f64,
    schedule: ScheduleConfig,
    total_steps: usize,
    step: usize,
}

impl<M: Module> Trainer<M> {
    /// Train `model` (on an autodiff device; parameters that do not require gradients stay
    /// fixed) for `total_steps` optimiser steps with `optimizer` and `schedule`.
    pub fn new(
        model: M,
        optimizer: &OptimizerConfig,
        schedule: ScheduleConfig,
        total_steps: usize,
    ) -> Self {
        let adamw = AdamWConfig::new()
            .with_beta_1(optimizer.beta1 as f32)
            .with_beta_2(optimizer.beta2 as f32)
            .with_epsilon(optimizer.epsilon as f32)
            .with_weight_decay(optimizer.weight_decay as f32)
            .init();
        Self {
            model,
            optimizer: adamw,
            base_lr: optimizer.lr,
            schedule,
            total_steps: total_steps.max(1),
            step: 0,
        }
    }

    /// The module as trained so far.
    pub fn model(&self) -> &M {
        &self.model
    }

    /// Take the module out.
    pub fn into_model(self) -> M {
        self.model
    }

    /// Optimiser steps taken so far.
    pub fn steps_done(&self) -> usize {
        self.step
    }

    /// The learning rate the next step will use.
    pub fn current_lr(&self) -> f64 {
        self.schedule
            .lr_at(self.base_lr, self.step, self.total_steps)
    }

    /// One optimiser step: `loss_fn` runs the forward pass and returns a scalar loss `[1]`;
    /// its gradient updates every parameter that requires gradients. Returns the loss value.
    ///
    /// A non-finite loss leaves the module and optimiser state unchanged and is an error.
    pub fn step(&mut self, loss_fn: impl FnOnce(&M) -> Tensor<1>) -> Result<f64, TrainError> {
        let loss = loss_fn(&self.model);
        let value = f64::from(loss.clone().into_scalar::<f32>());
        if !value.is_finite() {
            return Err(TrainError::NonFiniteLoss {
                step: self.step,
                value,
            });
        }
        if !loss.is_tracked() {
            return Err(TrainError::NothingToTrain);
        }
        let lr = self.current_lr();
        let grads = GradientsParams::from_grads(loss.backward(), &self.model);
        self.model = self.optimizer.step(lr, self.model.clone(), grads);
        self.step += 1;
        Ok(value)
    }

    /// Serialise the module (burnpack, parameter ids kept) and the optimiser moments.
    pub fn state_bytes(&self) -> Result<(Vec<u8>, Vec<u8>), TrainError> {
        let model = module_bytes(&self.model)?;
        let optim = self.optimizer.to_record().into_bytes()?;
        Ok((model, optim.to_vec()))
    }

    /// Restore the module, optimiser moments and step counter saved by
    /// [`Trainer::state_bytes`]. The module keeps the parameter ids it was saved with, so the
    /// optimiser moments attach to the right parameters.
    pub fn restore(
        &mut self,
        model: &[u8],
        optim: &[u8],
        steps_done: usize,
    ) -> Result<(), TrainError> {
        let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(model.to_vec()))?;
        self.model = self.model.clone().try_load_record(record)?;
        let record = OptimizerRecord::from_bytes(Bytes::from_bytes_vec(optim.to_vec()))?;
        self.optimizer = self.optimizer.clone().load_record(record);
        self.step = steps_done;
        Ok(())
    }
}

/// A module's parameters as burnpack bytes (parameter ids included).
pub fn module_bytes<M: Module>(model: &M) -> Result<Vec<u8>, TrainError> {
    let bytes = model.clone().into_record().into_bytes()?;
    Ok(bytes.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::TensorData;

    /// A tiny stand-in module: y = W x + b.
    #[derive(Module, Debug)]
    struct Tiny {
        linear: Linear,
    }

    /// The tiny model's linear weight as a flat vector (empty if it cannot be read).
    fn linear_weight(model: &Tiny) -> Vec<f32> {
        model
            .linear
            .weight
            .val()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap_or_default()
    }

    fn tiny(device: &Device, seed: u64) -> Tiny {
        seeded(device, seed, || Tiny {
            linear: LinearConfig::new(4, 2).init(device),
        })
    }

    fn data(device: &Device) -> (Tensor<2>, Tensor<2>) {
        let x: Vec<f32> = (0..32)
            .map(|i| ((i * 7 % 11) as f32) / 11.0 - 0.5)
            .collect();
        let x = Tensor::<2>::from_data(TensorData::new(x, [8, 4]), device);
        // Targets from a fixed linear map.
        let w = Tensor::<2>::from_data(
            TensorData::new(vec![1.0f32, -2.0, 0.5, 0.0, 0.3, 1.0, -1.0, 2.0], [4, 2]),
            device,
        );
        let y = x.clone().matmul(w);
        (x, y)
    }

    fn mse(model: &Tiny, x: &Tensor<2>, y: &Tensor<2>) -> Tensor<1> {
        (model.linear.forward(x.clone()) - y.clone())
            .square()
            .mean()
    }

    fn run(steps: usize, seed: u64) -> Result<(Trainer<Tiny>, Vec<f64>), TrainError> {
        let device = adacrop_model::backend::default_autodiff_device();
        let (x, y) = data(&device);
        let mut t = Trainer::new(
            tiny(&device, seed),
            &OptimizerConfig {
                lr: 0.05,
                ..OptimizerConfig::default()
            },
            ScheduleConfig::default(),
            steps,
        );
        let mut losses = Vec::new();
        for _ in 0..steps {
            losses.push(t.step(|m| mse(m, &x, &y))?);
        }
        Ok((t, losses))
    }

    #[test]
    fn adamw_reduces_the_loss() -> Result<(), TrainError> {
        let (_, losses) = run(60, 3)?;
        let first = losses[0];
        let last = losses[losses.len() - 1];
        assert!(last < 0.1 * first, "loss {first} -> {last}");
        Ok(())
    }

    #[test]
    fn same_seed_same_weights_and_different_seed_differs() -> Result<(), TrainError> {
        let (a, _) = run(10, 5)?;
        let (b, _) = run(10, 5)?;
        let (c, _) = run(10, 6)?;
        let wa = linear_weight(a.model());
        let wb = linear_weight(b.model());
        let wc = linear_weight(c.model());
        assert_eq!(wa.len(), 8);
        assert_eq!(wa, wb);
        assert_ne!(wa, wc);
        Ok(())
    }

    #[test]
    fn restore_continues_exactly_like_an_uninterrupted_run() -> Result<(), TrainError> {
        let device = adacrop_model::backend::default_autodiff_device();
        let (x, y) = data(&device);
        let cfg = OptimizerConfig {
            lr: 0.05,
            ..OptimizerConfig::default()
        };
        let (full, _) = run(12, 9)?;
        // Interrupted after 6 steps, state saved, restored into a fresh trainer (new param ids).
        let (half, _) = run(6, 9)?;
        let _ = half;
        let mut first = Trainer::new(tiny(&device, 9), &cfg, ScheduleConfig::default(), 12);
        for _ in 0..6 {
            first.step(|m| mse(m, &x, &y))?;
        }
        let (model_bytes, optim_bytes) = first.state_bytes()?;
        let mut resumed = Trainer::new(tiny(&device, 77), &cfg, ScheduleConfig::default(), 12);
        resumed.restore(&model_bytes, &optim_bytes, first.steps_done())?;
        for _ in 0..6 {
            resumed.step(|m| mse(m, &x, &y))?;
        }
        let wf = linear_weight(full.model());
        let wr = linear_weight(resumed.model());
        assert_eq!(wf, wr);
        Ok(())
    }

    #[test]
    fn nan_loss_is_an_error_and_keeps_the_weights() -> Result<(), TrainError> {
        let device = adacrop_model::backend::default_autodiff_device();
        let mut t = Trainer::new(
            tiny(&device, 1),
            &OptimizerConfig::default(),
            ScheduleConfig::default(),
            4,
        );
        let before = module_bytes(t.model())?;
        let r = t.step(|m| m.linear.weight.val().sum().reshape([1]) * f32::NAN);
        assert!(matches!(r, Err(TrainError::NonFiniteLoss { step: 0, .. })));
        assert_eq!(module_bytes(t.model())?, before);
        Ok(())
    }

    #[test]
    fn frozen_parameters_stay_fixed() -> Result<(), TrainError> {
        let device = adacrop_model::backend::default_autodiff_device();
        let (x, y) = data(&device);
        let mut model = tiny(&device, 2);
        model.linear.weight = model.linear.weight.set_require_grad(false);
        let w0 = linear_weight(&model);
        let b0 = model
            .linear
            .bias
            .as_ref()
            .map(|b| b.val().into_data().try_to_vec::<f32>().unwrap_or_default());
        let mut t = Trainer::new(
            model,
            &OptimizerConfig::default(),
            ScheduleConfig::default(),
            3,
        );
        for _ in 0..3 {
            t.step(|m| mse(m, &x, &y))?;
        }
        let w1 = linear_weight(t.model());
        let b1 = t
            .model()
            .linear
            .bias
            .as_ref()
            .map(|b| b.val().into_data().try_to_vec::<f32>().unwrap_or_default());
        assert_eq!(w0, w1);
        assert_ne!(b0, b1);
        Ok(())
    }
}
