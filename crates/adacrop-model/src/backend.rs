//! The one place that names a compute backend: burn's `flex` CPU backend by default, optionally
//! a GPU backend (cargo feature `wgpu`).

pub use burn::tensor::Device;

/// Which compute backend to run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Backend {
    /// burn's pure-Rust CPU backend (`flex`), the default.
    #[default]
    Flex,
    /// burn's wgpu GPU backend (needs the `wgpu` cargo feature).
    #[cfg(feature = "wgpu")]
    Wgpu,
}

impl Backend {
    /// The inference device of this backend.
    pub fn device(self) -> Device {
        match self {
            Backend::Flex => Device::flex(),
            #[cfg(feature = "wgpu")]
            Backend::Wgpu => Device::wgpu(burn::tensor::DeviceKind::DefaultDevice),
        }
    }

    /// The same device with automatic differentiation, for training.
    pub fn autodiff_device(self) -> Device {
        self.device().autodiff()
    }
}

/// The default inference device (flex CPU).
pub fn default_device() -> Device {
    Backend::default().device()
}

/// The default training device (flex CPU with autodiff).
pub fn default_autodiff_device() -> Device {
    Backend::default().autodiff_device()
}
