//! Colour helpers: sRGB <-> linear light, mixing.

use crate::domain::Rgb;

/// A linear-light RGB colour (0..1 for reflectances).
pub type Lin = [f32; 3];

/// sRGB component (0..1) to linear light.
pub(crate) fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// Linear light to an sRGB component (0..1).
pub(crate) fn linear_to_srgb(c: f32) -> f32 {
    if c <= 0.003_130_8 {
        12.92 * c
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// A domain colour (sRGB 0..255) in linear light.
pub(crate) fn lin(c: Rgb) -> Lin {
    [
        srgb_to_linear((c[0] / 255.0) as f32),
        srgb_to_linear((c[1] / 255.0) as f32),
        srgb_to_linear((c[2] / 255.0) as f32),
    ]
}

/// `a + (b - a) t`, per channel.
pub(crate) fn mix3(a: Lin, b: Lin, t: f32) -> Lin {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// Per-channel scale.
pub(crate) fn scale3(a: Lin, s: f32) -> Lin {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// Per-channel product.
pub(crate) fn mul3(a: Lin, b: Lin) -> Lin {
    [a[0] * b[0], a[1] * b[1], a[2] * b[2]]
}

/// A lookup table from linear light (0..1 in 4096 steps) to sRGB 0..255 as f32.
pub(crate) struct SrgbLut {
    table: Vec<f32>,
}

impl SrgbLut {
    pub(crate) fn new() -> Self {
        let table = (0..=4096)
            .map(|i| 255.0 * linear_to_srgb(i as f32 / 4096.0))
            .collect();
        Self { table }
    }

    /// sRGB value in 0..255 (not rounded) of linear `x` (clamped to 0..1).
    pub(crate) fn encode(&self, x: f32) -> f32 {
        let t = x.clamp(0.0, 1.0) * 4096.0;
        let i = t as usize;
        if i >= 4096 {
            return self.table[4096];
        }
        let f = t - i as f32;
        self.table[i] + (self.table[i + 1] - self.table[i]) * f
    }
}
