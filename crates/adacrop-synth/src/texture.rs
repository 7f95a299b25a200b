//! Deterministic hash noise and the procedural, tileable, mip-mapped ground texture.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::color::{Lin, lin, mix3};
use crate::domain::Ground;
use crate::math::ifloor;

/// A 32-bit integer hash of a lattice point and a seed.
pub(crate) fn hash3(x: i32, y: i32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x27d4_eb2d)
        ^ (y as u32).wrapping_mul(0x1656_67b1)
        ^ seed.wrapping_mul(0x9e37_79b9);
    h ^= h >> 15;
    h = h.wrapping_mul(0x85eb_ca6b);
    h ^= h >> 13;
    h = h.wrapping_mul(0xc2b2_ae35);
    h ^= h >> 16;
    h
}

fn lattice(x: i32, y: i32, period: i32, seed: u32) -> f32 {
    let (x, y) = if period > 0 {
        (x.rem_euclid(period), y.rem_euclid(period))
    } else {
        (x, y)
    };
    hash3(x, y, seed) as f32 / u32::MAX as f32
}

/// Smooth value noise in [0, 1]; with `period > 0` it tiles every `period` lattice cells.
pub(crate) fn value_noise(x: f32, y: f32, period: i32, seed: u32) -> f32 {
    let ix = ifloor(x);
    let iy = ifloor(y);
    let fx = x - ix as f32;
    let fy = y - iy as f32;
    let sx = fx * fx * (3.0 - 2.0 * fx);
    let sy = fy * fy * (3.0 - 2.0 * fy);
    let a = lattice(ix, iy, period, seed);
    let b = lattice(ix + 1, iy, period, seed);
    let c = lattice(ix, iy + 1, period, seed);
    let d = lattice(ix + 1, iy + 1, period, seed);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

/// Fractal sum of `octaves` value-noise layers in [0, 1] (tileable when `period > 0`).
pub(crate) fn fbm(x: f32, y: f32, octaves: u32, period: i32, seed: u32) -> f32 {
    let mut sum = 0.0;
    let mut amp = 0.5;
    let mut norm = 0.0;
    let (mut fx, mut fy, mut p) = (x, y, period);
    for o in 0..octaves {
        sum += amp * value_noise(fx, fy, p, seed.wrapping_add(o * 101));
        norm += amp;
        amp *= 0.5;
        fx *= 2.0;
        fy *= 2.0;
        p *= 2;
    }
    sum / norm
}

/// A square, tileable RGB texture (linear light) with its mip pyramid, covering `size_m` metres.
#[derive(Debug, Clone)]
pub struct GroundTexture {
    levels: Vec<Level>,
    /// Metres per texel at level 0.
    texel_m: f32,
    /// Low-frequency brightness multiplier (a second, coarser tile) breaking the repetition.
    macro_tex: Level,
    macro_texel_m: f32,
}

#[derive(Debug, Clone)]
struct Level {
    size: usize,
    data: Vec<Lin>,
}

impl Level {
    fn fetch(&self, x: i32, y: i32) -> Lin {
        let m = self.size as i32 - 1;
        self.data[(y & m) as usize * self.size + (x & m) as usize]
    }

    fn bilinear(&self, u: f32, v: f32) -> Lin {
        let x = u - 0.5;
        let y = v - 0.5;
        let ix = ifloor(x);
        let iy = ifloor(y);
        let fx = x - ix as f32;
        let fy = y - iy as f32;
        let a = self.fetch(ix, iy);
        let b = self.fetch(ix + 1, iy);
        let c = self.fetch(ix, iy + 1);
        let d = self.fetch(ix + 1, iy + 1);
        let mut out = [0.0; 3];
        for k in 0..3 {
            let top = a[k] + (b[k] - a[k]) * fx;
            let bottom = c[k] + (d[k] - c[k]) * fx;
            out[k] = top + (bottom - top) * fy;
        }
        out
    }

    fn downsample(&self) -> Level {
        let n = self.size / 2;
        let mut data = vec![[0.0; 3]; n * n];
        for y in 0..n {
            for x in 0..n {
                let mut s = [0.0; 3];
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let p = self.data[(2 * y + dy) * self.size + 2 * x + dx];
                    for k in 0..3 {
                        s[k] += 0.25 * p[k];
                    }
                }
                data[y * n + x] = s;
            }
        }
        Level { size: n, data }
    }
}

/// Texture tile size in texels (a power of two).
const TILE: usize = 512;

impl GroundTexture {
    /// Paint the ground texture of a domain (deterministic: depends on the parameters only).
    pub fn new(g: &Ground) -> Self {
        let texel_m = 0.006_f32;
        let n = TILE;
        let size_m = texel_m * n as f32;
        let soil = lin(g.soil_color);
        let dark = lin(g.soil_dark_color);
        let grass = lin(g.grass_color);
        let residue = lin(g.residue_color);
        // Clod lattice cells per tile, rounded to a power of two so the noise tiles.
        let clod_cells = ((size_m / g.clod_size_m.max(0.005) as f32).round() as i32).clamp(2, 256);
        let clod_period = (clod_cells as u32).next_power_of_two() as i32;
        let contrast = g.contrast as f32;
        let mut data = vec![[0.0_f32; 3]; n * n];
        for y in 0..n {
            for x in 0..n {
                let fx = x as f32 / n as f32 * clod_period as f32;
                let fy = y as f32 / n as f32 * clod_period as f32;
                let clod = fbm(fx, fy, 4, clod_period, 11);
                let t = (0.5 + (clod - 0.5) * 2.5 * contrast).clamp(0.0, 1.0);
                let mut c = mix3(dark, soil, t);
                // Fine grit.
                let grit = lattice(x as i32, y as i32, 0, 7) - 0.5;
                for ch in c.iter_mut() {
                    *ch *= 1.0 + 0.25 * contrast * grit;
                }
                // Grass patches: noise threshold set so that about `grass_cover` of the area is grass.
                if g.grass_cover > 0.0 {
                    let m = fbm(fx * 0.25, fy * 0.25, 3, (clod_period / 4).max(1), 23);
                    let thr = 1.0 - g.grass_cover as f32;
                    let w = ((m - thr + 0.08) / 0.16).clamp(0.0, 1.0)
                        * (g.grass_cover as f32).sqrt().min(1.0);
                    let blade = 0.75 + 0.5 * lattice(x as i32 / 2, y as i32, 0, 31);
                    let gcol = [grass[0] * blade, grass[1] * blade, grass[2] * blade];
                    c = mix3(c, gcol, w.clamp(0.0, 1.0));
                }
                data[y * n + x] = c;
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(0x5eed_9a11);
        // Grass blades as short strokes (for texture at close range).
        if g.grass_cover > 0.0 {
            let count = (g.grass_cover * f64::from(size_m * size_m) / 0.0004) as usize;
            for _ in 0..count.min(400_000) {
                let shade = rng.random_range(0.6..1.35_f32);
                let col = [grass[0] * shade, grass[1] * shade, grass[2] * shade];
                stroke(&mut data, n, &mut rng, texel_m, 0.015..0.04, 0.5, col);
            }
        }
        // Residue straws.
        if g.residue_cover > 0.0 {
            let count = (g.residue_cover * f64::from(size_m * size_m) / 0.0005) as usize;
            for _ in 0..count.min(400_000) {
                let shade = rng.random_range(0.7..1.25_f32);
                let col = [residue[0] * shade, residue[1] * shade, residue[2] * shade];
                stroke(&mut data, n, &mut rng, texel_m, 0.03..0.1, 0.55, col);
            }
        }
        // Pebbles.
        for _ in 0..(f64::from(size_m * size_m) * 40.0 * g.contrast) as usize {
            let cx = rng.random_range(0..n) as i32;
            let cy = rng.random_range(0..n) as i32;
            let r = rng.random_range(1..4_i32);
            let shade = rng.random_range(0.6..1.5_f32);
            for dy in -r..=r {
                for dx in -r..=r {
                    if dx * dx + dy * dy <= r * r {
                        let i = ((cy + dy).rem_euclid(n as i32) as usize) * n
                            + (cx + dx).rem_euclid(n as i32) as usize;
                        let p = data[i];
                        data[i] = [p[0] * shade, p[1] * shade, p[2] * shade];
                    }
                }
            }
        }
        let mut levels = vec![Level { size: n, data }];
        while levels.last().is_some_and(|l| l.size > 1) {
            let next = levels[levels.len() - 1].downsample();
            levels.push(next);
        }
        // Macro brightness: 64 x 64 cells of 0.4 m (a 25.6 m tile), moist patches darker.
        let mn = 64;
        let mut mdata = vec![[1.0_f32; 3]; mn * mn];
        let patch = g.patchiness as f32;
        for y in 0..mn {
            for x in 0..mn {
                let m = fbm(x as f32 / 8.0, y as f32 / 8.0, 3, 8, 57);
                let b = 1.0 + patch * 1.2 * (m - 0.5);
                mdata[y * mn + x] = [
                    b,
                    b * (1.0 + 0.03 * patch),
                    b * (1.0 + 0.06 * patch * (m - 0.5)),
                ];
            }
        }
        Self {
            levels,
            texel_m,
            macro_tex: Level {
                size: mn,
                data: mdata,
            },
            macro_texel_m: 0.4,
        }
    }

    /// Lookup at ground point `(x, y)` metres with a footprint of `footprint_m`. Between two mip
    /// levels one is chosen by comparing the fractional level with `dither` in [0, 1) (an ordered
    /// dither over the supersamples of a pixel, which the box filter turns into a trilinear blend).
    pub fn sample(&self, x: f32, y: f32, footprint_m: f32, dither: f32) -> Lin {
        let ratio = (footprint_m / self.texel_m).max(1.0);
        // Fast log2 from the float's exponent and a linear mantissa (enough for level choice).
        let bits = ratio.to_bits();
        let lod = ((bits >> 23) as i32 - 127) as f32
            + (f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000) - 1.0);
        let max = (self.levels.len() - 1) as f32;
        let lod = lod.min(max);
        let l0 = lod as usize;
        let f = lod - l0 as f32;
        let level = if f > dither {
            (l0 + 1).min(self.levels.len() - 1)
        } else {
            l0
        };
        let s = 1.0 / (self.texel_m * (1u32 << level) as f32);
        let c = self.levels[level].bilinear(x * s, y * s);
        let m = self
            .macro_tex
            .bilinear(x / self.macro_texel_m + 0.37, y / self.macro_texel_m + 0.71);
        [c[0] * m[0], c[1] * m[1], c[2] * m[2]]
    }
}

/// Paint an anti-aliased-enough short stroke (straw or blade) into a wrapping texture.
fn stroke(
    data: &mut [Lin],
    n: usize,
    rng: &mut ChaCha8Rng,
    texel_m: f32,
    length_m: std::ops::Range<f32>,
    width_px: f32,
    col: Lin,
) {
    let x0 = rng.random_range(0.0..n as f32);
    let y0 = rng.random_range(0.0..n as f32);
    let ang = rng.random_range(0.0..std::f32::consts::TAU);
    let len = rng.random_range(length_m) / texel_m;
    let (s, c) = ang.sin_cos();
    let steps = (len * 1.5).ceil().max(1.0) as i32;
    let w = width_px.max(0.5);
    for i in 0..=steps {
        let t = i as f32 / steps as f32 * len;
        let px = x0 + c * t;
        let py = y0 + s * t;
        let r = w.ceil() as i32;
        for dy in -r..=r {
            for dx in -r..=r {
                let qx = px.floor() as i32 + dx;
                let qy = py.floor() as i32 + dy;
                let d = ((qx as f32 + 0.5 - px).powi(2) + (qy as f32 + 0.5 - py).powi(2)).sqrt();
                let a = (w - d + 0.5).clamp(0.0, 1.0) * 0.85;
                if a > 0.0 {
                    let idx =
                        qy.rem_euclid(n as i32) as usize * n + qx.rem_euclid(n as i32) as usize;
                    data[idx] = mix3(data[idx], col, a);
                }
            }
        }
    }
}
