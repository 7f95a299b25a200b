//! The weight-free built-in encoder: hand-designed, deterministic features at DINOv2-S/14's output
//! shape (D = 384 channels per 14x14 patch token), built for a small convolutional decoder that
//! must find a vanishing point and two crop-row lines.
//!
//! The decoder's receptive field on the token grid is only a few tokens, so besides local colour
//! and texture statistics the features carry coarser context pooled back onto every token and a
//! Hough-style vote of the local line structure for where lines converge (the vanishing point)
//! and where they cross the image bottom (the intercepts).
//!
//! # Pixel maps
//! The input is un-normalised to RGB in `[0, 1]`. Eight colour maps are derived per pixel:
//! `0` intensity `I = (r+g+b)/3`, `1..=3` chromaticities `r/Σ, g/Σ, b/Σ`, `4` excess green
//! `ExG = 2g − r − b`, `5` saturation `(max − min)/max`, `6, 7` the saturation-weighted hue
//! vector `S·cos H, S·sin H` (opponent-colour angle). Each is shifted and scaled by fixed
//! constants ([`COLOUR_OFFSET`], [`COLOUR_SCALE`]) to be roughly zero-mean, unit-scale.
//!
//! Gradients are taken of two *sources*, `I` and `ExG`, at three *scales* `s ∈ {1, 2, 4}`:
//! box blur of radius `s / 2`, then central differences with step `s` (replicated borders).
//! Orientation histograms use 8 soft (linearly interpolated) bins of the **gradient** direction:
//! bin `k` of an unsigned histogram is the gradient angle `k·π/8` (angle measured from +u
//! towards +v, i.e. image x right, y down), so bin 0 responds to a *vertical* edge and bin 4 to a
//! horizontal edge; signed histograms have bins at `k·π/4` over the full circle. Histogram values
//! are magnitude-weighted means over the region, divided by a fixed constant and square-rooted
//! (Hellinger-style compression).
//!
//! # Channel layout (offsets into the 384 channels)
//! | offset | len | group | contents |
//! | --- | --- | --- | --- |
//! | 0 | 8 | `colour_mean` | patch mean of the 8 colour maps |
//! | 8 | 8 | `colour_std` | patch standard deviation of the 8 colour maps (×2) |
//! | 16 | 32 | `colour_sub` | means over the 2x2 sub-patches (7x7 px): index `map·4 + q`, `q` = TL, TR, BL, BR |
//! | 48 | 48 | `hog` | unsigned orientation histograms: index `(source·3 + scale)·8 + bin`, source I, ExG; scales 1, 2, 4 |
//! | 96 | 32 | `hog_sub` | unsigned histograms of I at scale 1 per sub-patch: index `q·8 + bin` |
//! | 128 | 16 | `hog_signed` | signed ExG gradient histograms (plant↔soil polarity): index `scale·8 + bin`, scales 1, 2 |
//! | 144 | 12 | `structure` | structure tensor: index `(source·2 + scale)·3 + {coherence, c·cos 2θ, c·sin 2θ}`, scales 2, 4 |
//! | 156 | 192 | `context` | a 48-channel core (below) pooled over 4 neighbourhoods: index `pool·48 + core`; pools: 3x3 tokens, 7x7 tokens, whole token row, whole token column (in-bounds means) |
//! | 348 | 18 | `votes` | `0, 1` ExG line support `+, −`; `2, 3` the same 3x3-smoothed; `4, 5, 6` ExG intersection density raw, 3x3, 7x7; `7` I intersection density 3x3; `8..18` corridor: for score ∈ {soil, plant}: `8 + score·5 + {row offset, row spread, row mass, band offset, band spread}` |
//! | 366 | 4 | `bottom` | where the token lines cross the image bottom, per column: `{I+, I−, ExG+, ExG−}` |
//! | 370 | 14 | `position` | `u, v` in `(−1, 1)` at the token centre, then for `k = 1, 2, 4`: `sin πku, cos πku, sin πkv, cos πkv` |
//!
//! The context core is: the 8 colour means, the std of I and ExG, the unsigned histograms of I
//! and ExG at scales 1 and 2 (32), and the structure tensors of I and ExG at scale 2 (6).
//!
//! **Votes**: every token whose neighbourhood has a coherent structure (structure tensor of
//! the source at a coarse scale: box blur radius 6 px, gradient step 6 px, integrated over 3x3
//! tokens) defines a line through its centre along the edge direction, with weight
//! `coherence · √energy · |direction_v|`. *Line support* `+` / `−`: each line votes into the
//! tokens on its half-line *upwards* of itself (beyond about one token, Gaussian in the
//! perpendicular distance); `+` collects lines rising to the right (typically the left crop
//! row), `−` lines rising to the left. *Intersection density*: every pair of lines whose
//! intersection lies above both tokens splats `w1 · w2 · |sin angle|` bilinearly at the
//! intersection — it peaks where many structures converge, i.e. at the vanishing point. Both are
//! normalised by the image's total weight (so comparable across images) and square-rooted.
//! *Corridor*: per-pixel soil score `clamp((r − b)/0.15) · clamp((0.05 − ExG)/0.1)` and plant
//! score `clamp((ExG − 0.02)/0.1)` are averaged per token; for each token row (and the 3-row band
//! around it) the score-weighted centroid and spread of the column position `u` give each token
//! its offset from the row's soil corridor / plant mass in units of the spread (±4 clamped), the
//! spread (×2) and the row's mean score (`2m − 1`). The soil corridor narrows to the vanishing
//! point and its edges are the row lines.
//! **Bottom**: the same lines extended downwards to the bottom image edge deposit their weight
//! (Gaussian, one token wide) into the column where they cross; the value is broadcast to every
//! token of that column.
//!
//! # Horizontal flip
//! Features of the mirrored image are the mirrored features up to a fixed channel permutation and
//! sign ([`flip_rules`]): colour statistics and the vertical position channels are invariant;
//! sub-patch quadrants swap left↔right; unsigned histogram bins map `k → −k mod 8`, signed ones
//! `k → 4 − k mod 8`; `c·sin 2θ` changes sign; `+`/`−` vote families swap; corridor offsets,
//! `u` and `sin πku` change sign. Applying [`mirror_features`] to the features of an image gives (to float
//! rounding) the features of the mirrored image.
//!
//! The recipe version is [`BUILTIN_VERSION`]; it is the encoder id's `weights_hash` and must be
//! bumped whenever any of the above changes (it keys the feature cache).

use burn::tensor::{Device, Tensor, TensorData};
use rayon::prelude::*;

use super::{Encoder, EncoderError, EncoderId, IMAGENET_MEAN, IMAGENET_STD, PATCH, check_input};

/// Version of the feature recipe (the id's `weights_hash`); bump on any change.
pub const BUILTIN_VERSION: &str = "recipe-v2";

/// Feature width D.
pub const BUILTIN_DIM: usize = 384;

/// Offsets subtracted from the 8 colour maps (I, r/Σ, g/Σ, b/Σ, ExG, S, S·cos H, S·sin H).
pub const COLOUR_OFFSET: [f32; 8] = [0.45, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0, 0.0, 0.35, 0.0, 0.0];
/// Scales dividing the 8 colour maps after the offset.
pub const COLOUR_SCALE: [f32; 8] = [0.25, 0.08, 0.08, 0.08, 0.25, 0.25, 0.3, 0.3];
/// Typical gradient magnitude of the two sources (I, ExG), used to scale histograms.
pub const GRADIENT_SCALE: [f32; 2] = [0.01, 0.02];

const N_MAPS: usize = 8;
const N_BINS: usize = 8;
const SCALES: [usize; 3] = [1, 2, 4];

/// Offset of the `colour_mean` group.
pub const OFF_COLOUR_MEAN: usize = 0;
/// Offset of the `colour_std` group.
pub const OFF_COLOUR_STD: usize = 8;
/// Offset of the `colour_sub` group.
pub const OFF_COLOUR_SUB: usize = 16;
/// Offset of the `hog` group.
pub const OFF_HOG: usize = 48;
/// Offset of the `hog_sub` group.
pub const OFF_HOG_SUB: usize = 96;
/// Offset of the `hog_signed` group.
pub const OFF_HOG_SIGNED: usize = 128;
/// Offset of the `structure` group.
pub const OFF_STRUCTURE: usize = 144;
/// Offset of the `context` group.
pub const OFF_CONTEXT: usize = 156;
/// Offset of the `votes` group.
pub const OFF_VOTES: usize = 348;
/// Offset of the `bottom` group.
pub const OFF_BOTTOM: usize = 366;
/// Offset of the `position` group.
pub const OFF_POSITION: usize = 370;
const N_BASE: usize = OFF_CONTEXT;
const N_CORE: usize = 48;
const N_VOTES: usize = 18;

/// A named group of channels (see the module docs for what each holds).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelGroup {
    /// Group name.
    pub name: &'static str,
    /// First channel.
    pub offset: usize,
    /// Number of channels.
    pub len: usize,
}

/// The channel groups, in order; they tile `0..384` exactly.
pub const CHANNEL_GROUPS: [ChannelGroup; 11] = [
    ChannelGroup {
        name: "colour_mean",
        offset: OFF_COLOUR_MEAN,
        len: 8,
    },
    ChannelGroup {
        name: "colour_std",
        offset: OFF_COLOUR_STD,
        len: 8,
    },
    ChannelGroup {
        name: "colour_sub",
        offset: OFF_COLOUR_SUB,
        len: 32,
    },
    ChannelGroup {
        name: "hog",
        offset: OFF_HOG,
        len: 48,
    },
    ChannelGroup {
        name: "hog_sub",
        offset: OFF_HOG_SUB,
        len: 32,
    },
    ChannelGroup {
        name: "hog_signed",
        offset: OFF_HOG_SIGNED,
        len: 16,
    },
    ChannelGroup {
        name: "structure",
        offset: OFF_STRUCTURE,
        len: 12,
    },
    ChannelGroup {
        name: "context",
        offset: OFF_CONTEXT,
        len: 192,
    },
    ChannelGroup {
        name: "votes",
        offset: OFF_VOTES,
        len: 18,
    },
    ChannelGroup {
        name: "bottom",
        offset: OFF_BOTTOM,
        len: 4,
    },
    ChannelGroup {
        name: "position",
        offset: OFF_POSITION,
        len: 14,
    },
];

/// The base channels copied into the 48-channel context core, in core order.
fn core_channels() -> [usize; N_CORE] {
    let mut core = [0usize; N_CORE];
    let mut n = 0;
    for m in 0..N_MAPS {
        core[n] = OFF_COLOUR_MEAN + m;
        n += 1;
    }
    core[n] = OFF_COLOUR_STD;
    core[n + 1] = OFF_COLOUR_STD + 4;
    n += 2;
    for (src, scale) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
        for k in 0..N_BINS {
            core[n] = OFF_HOG + (src * 3 + scale) * N_BINS + k;
            n += 1;
        }
    }
    for src in 0..2 {
        for j in 0..3 {
            core[n] = OFF_STRUCTURE + (src * 2) * 3 + j;
            n += 1;
        }
    }
    core
}

/// How one output channel transforms under a horizontal flip of the input image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlipRule {
    /// The channel of the unflipped features it equals.
    pub source: usize,
    /// The sign it is multiplied with (`1` or `-1`).
    pub sign: f32,
}

fn base_flip(c: usize) -> (usize, f32) {
    let unsigned_bin = |k: usize| (N_BINS - k) % N_BINS;
    match c {
        c if c < OFF_COLOUR_SUB => (c, 1.0),
        c if c < OFF_HOG => {
            let i = c - OFF_COLOUR_SUB;
            (OFF_COLOUR_SUB + (i / 4) * 4 + ((i % 4) ^ 1), 1.0)
        }
        c if c < OFF_HOG_SUB => {
            let i = c - OFF_HOG;
            (
                OFF_HOG + (i / N_BINS) * N_BINS + unsigned_bin(i % N_BINS),
                1.0,
            )
        }
        c if c < OFF_HOG_SIGNED => {
            let i = c - OFF_HOG_SUB;
            (
                OFF_HOG_SUB + ((i / N_BINS) ^ 1) * N_BINS + unsigned_bin(i % N_BINS),
                1.0,
            )
        }
        c if c < OFF_STRUCTURE => {
            let i = c - OFF_HOG_SIGNED;
            (
                OFF_HOG_SIGNED + (i / N_BINS) * N_BINS + (N_BINS + 4 - i % N_BINS) % N_BINS,
                1.0,
            )
        }
        c => {
            let i = c - OFF_STRUCTURE;
            (c, if i % 3 == 2 { -1.0 } else { 1.0 })
        }
    }
}

/// The flip rule of every channel: for features `F` of an image and `F'` of its mirror image
/// (token grid width `w`), `F'[c, i, w-1-j] = rule[c].sign * F[rule[c].source, i, j]`.
pub fn flip_rules() -> Vec<FlipRule> {
    let core = core_channels();
    let mut rules = Vec::with_capacity(BUILTIN_DIM);
    for c in 0..N_BASE {
        let (source, sign) = base_flip(c);
        rules.push(FlipRule { source, sign });
    }
    for pool in 0..4 {
        for &base in &core {
            let (src_base, sign) = base_flip(base);
            let k = core.iter().position(|&b| b == src_base).unwrap_or(0);
            rules.push(FlipRule {
                source: OFF_CONTEXT + pool * N_CORE + k,
                sign,
            });
        }
    }
    // votes: ExG± raw, ExG± 3x3 (swap), vp raw/3x3/7x7 and I vp (invariant), corridor.
    for partner in [1usize, 0, 3, 2, 4, 5, 6, 7] {
        rules.push(FlipRule {
            source: OFF_VOTES + partner,
            sign: 1.0,
        });
    }
    for k in 0..10 {
        let offset = k % 5 == 0 || k % 5 == 3;
        rules.push(FlipRule {
            source: OFF_VOTES + 8 + k,
            sign: if offset { -1.0 } else { 1.0 },
        });
    }
    for partner in [1, 0, 3, 2] {
        rules.push(FlipRule {
            source: OFF_BOTTOM + partner,
            sign: 1.0,
        });
    }
    // position: u, v, then per k: sin u, cos u, sin v, cos v.
    rules.push(FlipRule {
        source: OFF_POSITION,
        sign: -1.0,
    });
    rules.push(FlipRule {
        source: OFF_POSITION + 1,
        sign: 1.0,
    });
    for k in 0..3 {
        let b = OFF_POSITION + 2 + k * 4;
        rules.push(FlipRule {
            source: b,
            sign: -1.0,
        });
        rules.push(FlipRule {
            source: b + 1,
            sign: 1.0,
        });
        rules.push(FlipRule {
            source: b + 2,
            sign: 1.0,
        });
        rules.push(FlipRule {
            source: b + 3,
            sign: 1.0,
        });
    }
    rules
}

/// Mirror a feature map `[D, h, w]` (row-major f32) the way a horizontal flip of the input image
/// changes it (see [`flip_rules`]).
pub fn mirror_features(features: &[f32], h: usize, w: usize) -> Vec<f32> {
    let rules = flip_rules();
    let plane = h * w;
    let mut out = vec![0.0f32; features.len()];
    for (c, rule) in rules.iter().enumerate() {
        if (rule.source + 1) * plane > features.len() || (c + 1) * plane > out.len() {
            break;
        }
        for i in 0..h {
            for j in 0..w {
                out[c * plane + i * w + (w - 1 - j)] =
                    rule.sign * features[rule.source * plane + i * w + j];
            }
        }
    }
    out
}

/// The built-in encoder (see the module docs for its features).
#[derive(Debug, Clone)]
pub struct BuiltinEncoder {
    input_size: (usize, usize),
    device: Device,
}

impl BuiltinEncoder {
    /// A built-in encoder for `input_size = (height, width)` (multiples of 14).
    pub fn new(input_size: (usize, usize), device: &Device) -> Self {
        Self {
            input_size,
            device: device.clone(),
        }
    }

    /// Encode planar normalised images without tensors: `images` is `[n, 3, H, W]` row-major,
    /// the result `[n, 384, H/14, W/14]`. Images run in parallel (rayon).
    ///
    /// # Errors
    /// [`EncoderError::BadInputSize`] when a size is not a positive multiple of 14,
    /// [`EncoderError::InputLength`] when `images.len() != n * 3 * H * W`.
    pub fn encode_planar(
        images: &[f32],
        n: usize,
        height: usize,
        width: usize,
    ) -> Result<Vec<f32>, EncoderError> {
        if !(height.is_multiple_of(PATCH) && width.is_multiple_of(PATCH) && height > 0 && width > 0)
        {
            return Err(EncoderError::BadInputSize { height, width });
        }
        let per = 3 * height * width;
        if images.len() != n * per {
            return Err(EncoderError::InputLength {
                len: images.len(),
                n,
                height,
                width,
            });
        }
        let outs: Vec<Vec<f32>> = images
            .par_chunks(per)
            .map(|img| encode_one(img, height, width))
            .collect();
        Ok(outs.concat())
    }
}

impl Encoder for BuiltinEncoder {
    fn id(&self) -> EncoderId {
        EncoderId {
            name: "builtin".into(),
            weights_hash: BUILTIN_VERSION.into(),
            input_height: self.input_size.0,
            input_width: self.input_size.1,
        }
    }
    fn dim(&self) -> usize {
        BUILTIN_DIM
    }
    fn input_size(&self) -> (usize, usize) {
        self.input_size
    }

    fn encode(&self, images: Tensor<4>) -> Result<Tensor<4>, EncoderError> {
        let dims = images.dims();
        check_input(dims, self.input_size)?;
        let [n, _, h, w] = dims;
        let data: Vec<f32> = images.into_data().try_into_vec_as::<f32>()?;
        let out = Self::encode_planar(&data, n, h, w)?;
        Ok(Tensor::from_data(
            TensorData::new(out, [n, BUILTIN_DIM, h / PATCH, w / PATCH]),
            &self.device,
        ))
    }
}

/// A single-channel map with its size.
struct Map {
    w: usize,
    h: usize,
    v: Vec<f32>,
}

impl Map {
    fn at(&self, x: isize, y: isize) -> f32 {
        let x = x.clamp(0, self.w as isize - 1) as usize;
        let y = y.clamp(0, self.h as isize - 1) as usize;
        self.v[y * self.w + x]
    }

    /// Box blur of radius `r` with replicated borders (separable).
    fn box_blur(&self, r: usize) -> Map {
        if r == 0 {
            return Map {
                w: self.w,
                h: self.h,
                v: self.v.clone(),
            };
        }
        let (w, h) = (self.w, self.h);
        let ri = r as isize;
        let norm = 1.0 / (2 * r + 1) as f32;
        let mut tmp = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut s = 0.0;
                for d in -ri..=ri {
                    s += self.at(x as isize + d, y as isize);
                }
                tmp[y * w + x] = s * norm;
            }
        }
        let t = Map { w, h, v: tmp };
        let mut out = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut s = 0.0;
                for d in -ri..=ri {
                    s += t.at(x as isize, y as isize + d);
                }
                out[y * w + x] = s * norm;
            }
        }
        Map { w, h, v: out }
    }

    /// Central-difference gradients with step `s` (replicated borders).
    fn gradient(&self, s: usize) -> (Vec<f32>, Vec<f32>) {
        let (w, h) = (self.w, self.h);
        let si = s as isize;
        let k = 1.0 / (2 * s) as f32;
        let mut gx = vec![0.0f32; w * h];
        let mut gy = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let (xi, yi) = (x as isize, y as isize);
                gx[y * w + x] = (self.at(xi + si, yi) - self.at(xi - si, yi)) * k;
                gy[y * w + x] = (self.at(xi, yi + si) - self.at(xi, yi - si)) * k;
            }
        }
        (gx, gy)
    }
}

/// Soft-bin an angle in `[0, period)` into `N_BINS` bins centred at `k·period/N_BINS`.
fn soft_bin(angle: f32, period: f32) -> (usize, usize, f32) {
    let t = (angle / period * N_BINS as f32).rem_euclid(N_BINS as f32);
    let k0 = (t.floor() as usize) % N_BINS;
    let frac = t - t.floor();
    (k0, (k0 + 1) % N_BINS, frac)
}

/// Per-token accumulation of a gradient field: unsigned histograms per patch and per quadrant,
/// signed histogram per patch, structure tensor per patch.
struct GradStats {
    hog: Vec<[f32; N_BINS]>,
    hog_sub: Vec<[[f32; N_BINS]; 4]>,
    signed: Vec<[f32; N_BINS]>,
    tensor: Vec<[f32; 3]>,
}

fn grad_stats(
    gx: &[f32],
    gy: &[f32],
    width: usize,
    gw: usize,
    gh: usize,
    with_sub: bool,
) -> GradStats {
    let n = gw * gh;
    let mut st = GradStats {
        hog: vec![[0.0; N_BINS]; n],
        hog_sub: if with_sub {
            vec![[[0.0; N_BINS]; 4]; n]
        } else {
            Vec::new()
        },
        signed: vec![[0.0; N_BINS]; n],
        tensor: vec![[0.0; 3]; n],
    };
    let pi = std::f32::consts::PI;
    let half = PATCH / 2;
    for (p, (gxv, gyv)) in gx.iter().zip(gy).enumerate() {
        let (x, y) = (p % width, p / width);
        let t = (y / PATCH) * gw + x / PATCH;
        let (a, b) = (*gxv, *gyv);
        let m = (a * a + b * b).sqrt();
        st.tensor[t][0] += a * a;
        st.tensor[t][1] += a * b;
        st.tensor[t][2] += b * b;
        if m == 0.0 {
            continue;
        }
        let ang = b.atan2(a); // (-π, π]
        let signed_ang = if ang < 0.0 { ang + 2.0 * pi } else { ang };
        let unsigned_ang = if ang < 0.0 { ang + pi } else { ang };
        let (k0, k1, f) = soft_bin(unsigned_ang, pi);
        st.hog[t][k0] += m * (1.0 - f);
        st.hog[t][k1] += m * f;
        if with_sub {
            let q = usize::from((y % PATCH) >= half) * 2 + usize::from((x % PATCH) >= half);
            st.hog_sub[t][q][k0] += m * (1.0 - f);
            st.hog_sub[t][q][k1] += m * f;
        }
        let (s0, s1, sf) = soft_bin(signed_ang, 2.0 * pi);
        st.signed[t][s0] += m * (1.0 - sf);
        st.signed[t][s1] += m * sf;
    }
    st
}

/// Structure-tensor summary `(coherence, cos 2θ, sin 2θ, energy)` from summed `[xx, xy, yy]`
/// over `npix` pixels, with `scale` the typical gradient magnitude of the source.
fn structure(t: [f32; 3], npix: f32, scale: f32) -> (f32, f32, f32, f32) {
    let (xx, xy, yy) = (t[0] / npix, t[1] / npix, t[2] / npix);
    let energy = xx + yy;
    let dx = xx - yy;
    let dy = 2.0 * xy;
    let diff = (dx * dx + dy * dy).sqrt();
    let eps = 0.05 * scale * scale;
    let coherence = diff / (energy + eps);
    let (c2, s2) = if diff > 0.0 {
        (dx / diff, dy / diff)
    } else {
        (0.0, 0.0)
    };
    (coherence, c2, s2, energy)
}

/// Mean over the in-bounds `(2r+1)²` token neighbourhood, per channel of a token-major buffer.
fn pool_square(x: &[f32], ch: usize, gw: usize, gh: usize, r: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; x.len()];
    for i in 0..gh {
        for j in 0..gw {
            let (i0, i1) = (i.saturating_sub(r), (i + r).min(gh - 1));
            let (j0, j1) = (j.saturating_sub(r), (j + r).min(gw - 1));
            let cnt = ((i1 - i0 + 1) * (j1 - j0 + 1)) as f32;
            let o = &mut out[(i * gw + j) * ch..(i * gw + j + 1) * ch];
            for ii in i0..=i1 {
                for jj in j0..=j1 {
                    let s = &x[(ii * gw + jj) * ch..(ii * gw + jj + 1) * ch];
                    for (a, b) in o.iter_mut().zip(s) {
                        *a += b;
                    }
                }
            }
            o.iter_mut().for_each(|a| *a /= cnt);
        }
    }
    out
}

fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Line-convergence votes and bottom crossings of one source (see the module docs).
/// Returns per token `[+, −]` votes and per column `[+, −]` bottom crossings.
fn votes(lines: &[(f32, f32, f32)], gw: usize, gh: usize) -> (Vec<[f32; 2]>, Vec<[f32; 2]>) {
    let n = gw * gh;
    let mut acc = vec![[0.0f32; 2]; n];
    let mut bottom = vec![[0.0f32; 2]; gw];
    let mut total = 0.0f32;
    for (t, &(weight, dx, dy)) in lines.iter().enumerate() {
        if weight <= 0.0 {
            continue;
        }
        total += weight;
        let px = (t % gw) as f32 + 0.5;
        let py = (t / gw) as f32 + 0.5;
        let s = (dx / 0.15).clamp(-1.0, 1.0);
        let wf = [weight * (1.0 + s) * 0.5, weight * (1.0 - s) * 0.5];
        for (q, a) in acc.iter_mut().enumerate() {
            let rx = (q % gw) as f32 + 0.5 - px;
            let ry = (q / gw) as f32 + 0.5 - py;
            let along = rx * dx + ry * dy;
            if along <= 0.5 {
                continue;
            }
            let perp = rx * dy - ry * dx;
            let sigma = 0.5 + 0.1 * along;
            let g = (-(perp * perp) / (2.0 * sigma * sigma)).exp() * smoothstep(0.5, 1.5, along);
            a[0] += wf[0] * g;
            a[1] += wf[1] * g;
        }
        // Downwards to the bottom edge (v = gh in token units): along = (gh - py) / dy < 0.
        let along = (gh as f32 - py) / dy;
        let xb = px + along * dx;
        for (j, b) in bottom.iter_mut().enumerate() {
            let d = xb - (j as f32 + 0.5);
            let g = (-(d * d) / 2.0).exp();
            b[0] += wf[0] * g;
            b[1] += wf[1] * g;
        }
    }
    let norm = gw as f32 / (total + 1e-6);
    for a in acc.iter_mut().chain(bottom.iter_mut()) {
        a[0] = (a[0] * norm).sqrt();
        a[1] = (a[1] * norm).sqrt();
    }
    (acc, bottom)
}

/// Blur radius and gradient step (pixels) of the coarse structure that casts the votes.
const VOTE_BLUR: usize = 6;
/// Gradient step of the vote structure.
const VOTE_STEP: usize = 6;
/// Token radius over which the vote structure tensor is integrated.
const VOTE_POOL: usize = 1;

/// The line each token casts for the votes: `(weight, dx, dy)` with `(dx, dy)` the unit edge
/// direction pointing up (`dy <= 0`), from the coarse-scale structure tensor integrated over the
/// token's in-bounds `(2·VOTE_POOL+1)²` neighbourhood.
fn coarse_lines(map: &Map, gw: usize, gh: usize, gscale: f32) -> Vec<(f32, f32, f32)> {
    let (gx, gy) = map.box_blur(VOTE_BLUR).gradient(VOTE_STEP);
    let width = map.w;
    let mut tensor = vec![0.0f32; gw * gh * 3];
    for (p, (a, b)) in gx.iter().zip(&gy).enumerate() {
        let t = ((p / width) / PATCH) * gw + (p % width) / PATCH;
        tensor[t * 3] += a * a;
        tensor[t * 3 + 1] += a * b;
        tensor[t * 3 + 2] += b * b;
    }
    let pooled = pool_square(&tensor, 3, gw, gh, VOTE_POOL);
    (0..gw * gh)
        .map(|t| {
            let (coh, c2, s2, energy) = structure(
                [pooled[t * 3], pooled[t * 3 + 1], pooled[t * 3 + 2]],
                (PATCH * PATCH) as f32,
                gscale,
            );
            // Edge (line) direction is perpendicular to the dominant gradient angle θ.
            let theta = 0.5 * s2.atan2(c2);
            let (mut dx, mut dy) = (-theta.sin(), theta.cos());
            if dy > 0.0 {
                dx = -dx;
                dy = -dy;
            }
            let weight = coh.min(1.0) * (energy.sqrt() / gscale).min(4.0) * dy.abs();
            (weight, dx, dy)
        })
        .collect()
}

/// Density of pairwise line intersections (see the module docs): every pair of token lines
/// whose intersection lies above both tokens splats `w1 · w2 · |sin angle|` bilinearly onto the
/// token grid; normalised by the total pair weight (× token count) and square-rooted.
fn intersections(lines: &[(f32, f32, f32)], gw: usize, gh: usize) -> Vec<f32> {
    let n = gw * gh;
    let mut acc = vec![0.0f32; n];
    let strong: Vec<(f32, f32, f32, f32, f32)> = lines
        .iter()
        .enumerate()
        .filter(|(_, l)| l.0 > 0.0)
        .map(|(t, &(w, dx, dy))| ((t % gw) as f32 + 0.5, (t / gw) as f32 + 0.5, w, dx, dy))
        .collect();
    let mut total = 0.0f32;
    for (k, &(x1, y1, w1, dx1, dy1)) in strong.iter().enumerate() {
        for &(x2, y2, w2, dx2, dy2) in &strong[k + 1..] {
            let cross = dx1 * dy2 - dy1 * dx2;
            let weight = w1 * w2 * cross.abs();
            total += weight;
            if cross.abs() < 1e-3 {
                continue;
            }
            let (rx, ry) = (x2 - x1, y2 - y1);
            let a = (rx * dy2 - ry * dx2) / cross;
            let b = (rx * dy1 - ry * dx1) / cross;
            let weight = weight * smoothstep(0.5, 1.5, a) * smoothstep(0.5, 1.5, b);
            if weight <= 0.0 {
                continue;
            }
            // Bilinear splat at the intersection (token-centre coordinates).
            let (fx, fy) = (x1 + a * dx1 - 0.5, y1 + a * dy1 - 0.5);
            if !(fx > -1.0 && fy > -1.0 && fx < gw as f32 && fy < gh as f32) {
                continue;
            }
            let (j0, i0) = (fx.floor(), fy.floor());
            let (tx, ty) = (fx - j0, fy - i0);
            for (di, wy) in [(0, 1.0 - ty), (1, ty)] {
                for (dj, wx) in [(0, 1.0 - tx), (1, tx)] {
                    let (i, j) = (i0 as i64 + di, j0 as i64 + dj);
                    if i >= 0 && j >= 0 && (i as usize) < gh && (j as usize) < gw {
                        acc[i as usize * gw + j as usize] += weight * wx * wy;
                    }
                }
            }
        }
    }
    let norm = n as f32 / (total + 1e-6);
    acc.iter().map(|a| (a * norm).sqrt()).collect()
}

/// Corridor statistics of a per-token score map (soil or plant): per token
/// `[offset, spread, mass]` of its token row and `[offset, spread]` of the 3-row band around
/// it. `offset = (u − centroid) / max(spread, 0.1)` (clamped to ±4), with `u ∈ (−1, 1)` the
/// token column and centroid/spread the score-weighted mean/std of `u` over the row (band);
/// `spread` is reported ×2, `mass` is `2 · mean score − 1`.
fn corridor_stats(score: &[f32], gw: usize, gh: usize) -> Vec<[f32; 5]> {
    let u = |j: usize| 2.0 * (j as f32 + 0.5) / gw as f32 - 1.0;
    // Per row: Σs, Σs·u, Σs·u².
    let mut sums = vec![[0.0f32; 3]; gh];
    for i in 0..gh {
        for j in 0..gw {
            let sv = score[i * gw + j];
            sums[i][0] += sv;
            sums[i][1] += sv * u(j);
            sums[i][2] += sv * u(j) * u(j);
        }
    }
    let stats = |m: f32, mu: f32, m2: f32| {
        let c = mu / (m + 1e-3);
        let var = (m2 / (m + 1e-3) - c * c).max(0.0);
        (c, var.sqrt())
    };
    let mut out = vec![[0.0f32; 5]; gw * gh];
    for i in 0..gh {
        let (c, sd) = stats(sums[i][0], sums[i][1], sums[i][2]);
        let (i0, i1) = (i.saturating_sub(1), (i + 1).min(gh - 1));
        let band = (i0..=i1).fold([0.0f32; 3], |a, k| {
            [a[0] + sums[k][0], a[1] + sums[k][1], a[2] + sums[k][2]]
        });
        let (cb, sdb) = stats(band[0], band[1], band[2]);
        for j in 0..gw {
            out[i * gw + j] = [
                ((u(j) - c) / sd.max(0.1)).clamp(-4.0, 4.0),
                2.0 * sd,
                2.0 * sums[i][0] / gw as f32 - 1.0,
                ((u(j) - cb) / sdb.max(0.1)).clamp(-4.0, 4.0),
                2.0 * sdb,
            ];
        }
    }
    out
}

/// Encode one normalised planar image `[3, H, W]` into `[384, H/14, W/14]`.
fn encode_one(img: &[f32], height: usize, width: usize) -> Vec<f32> {
    let (gw, gh) = (width / PATCH, height / PATCH);
    let ntok = gw * gh;
    let plane = height * width;

    // Colour maps (normalised) and the raw gradient sources I and ExG.
    let mut maps = vec![vec![0.0f32; plane]; N_MAPS];
    let mut src_i = vec![0.0f32; plane];
    let mut src_g = vec![0.0f32; plane];
    // Per-token soil and plant scores (corridor features).
    let mut soil_tok = vec![0.0f32; ntok];
    let mut plant_tok = vec![0.0f32; ntok];
    let sqrt3_2 = 3f32.sqrt() * 0.5;
    for p in 0..plane {
        let r = img[p] * IMAGENET_STD[0] + IMAGENET_MEAN[0];
        let g = img[plane + p] * IMAGENET_STD[1] + IMAGENET_MEAN[1];
        let b = img[2 * plane + p] * IMAGENET_STD[2] + IMAGENET_MEAN[2];
        let i = (r + g + b) / 3.0;
        let sum = r + g + b + 0.03;
        let exg = 2.0 * g - r - b;
        let mx = r.max(g).max(b);
        let mn = r.min(g).min(b);
        let sat = if mx > 1e-3 { (mx - mn) / mx } else { 0.0 };
        let oa = r - 0.5 * (g + b);
        let ob = sqrt3_2 * (g - b);
        let chroma = (oa * oa + ob * ob).sqrt();
        let (hc, hs) = if chroma > 1e-4 {
            (sat * oa / chroma, sat * ob / chroma)
        } else {
            (0.0, 0.0)
        };
        let raw = [i, r / sum, g / sum, b / sum, exg, sat, hc, hs];
        for m in 0..N_MAPS {
            maps[m][p] = (raw[m] - COLOUR_OFFSET[m]) / COLOUR_SCALE[m];
        }
        src_i[p] = i;
        src_g[p] = exg;
        let t = ((p / width) / PATCH) * gw + (p % width) / PATCH;
        soil_tok[t] += ((r - b) / 0.15).clamp(0.0, 1.0) * ((0.05 - exg) / 0.1).clamp(0.0, 1.0);
        plant_tok[t] += ((exg - 0.02) / 0.1).clamp(0.0, 1.0);
    }

    let mut base = vec![0.0f32; ntok * N_BASE];
    let npatch = (PATCH * PATCH) as f32;
    let nsub = npatch / 4.0;
    let half = PATCH / 2;

    // Colour statistics.
    for (m, map) in maps.iter().enumerate() {
        let mut sum = vec![0.0f32; ntok];
        let mut sq = vec![0.0f32; ntok];
        let mut sub = vec![[0.0f32; 4]; ntok];
        for y in 0..height {
            for x in 0..width {
                let v = map[y * width + x];
                let t = (y / PATCH) * gw + x / PATCH;
                sum[t] += v;
                sq[t] += v * v;
                let q = usize::from((y % PATCH) >= half) * 2 + usize::from((x % PATCH) >= half);
                sub[t][q] += v;
            }
        }
        for t in 0..ntok {
            let f = &mut base[t * N_BASE..(t + 1) * N_BASE];
            let mean = sum[t] / npatch;
            f[OFF_COLOUR_MEAN + m] = mean;
            f[OFF_COLOUR_STD + m] = 2.0 * (sq[t] / npatch - mean * mean).max(0.0).sqrt();
            for q in 0..4 {
                f[OFF_COLOUR_SUB + m * 4 + q] = sub[t][q] / nsub;
            }
        }
    }

    // Gradient statistics of both sources at three scales; keep line directions for the votes.
    let mut lines = [
        vec![(0.0f32, 0.0f32, 0.0f32); ntok],
        vec![(0.0f32, 0.0f32, 0.0f32); ntok],
    ];
    for (src, raw) in [src_i, src_g].into_iter().enumerate() {
        let map = Map {
            w: width,
            h: height,
            v: raw,
        };
        let gscale = GRADIENT_SCALE[src];
        for (si, &s) in SCALES.iter().enumerate() {
            let blurred = map.box_blur(s / 2);
            let (gx, gy) = blurred.gradient(s);
            let st = grad_stats(&gx, &gy, width, gw, gh, src == 0 && si == 0);
            for t in 0..ntok {
                let f = &mut base[t * N_BASE..(t + 1) * N_BASE];
                for k in 0..N_BINS {
                    f[OFF_HOG + (src * 3 + si) * N_BINS + k] =
                        (st.hog[t][k] / npatch / gscale).sqrt();
                }
                if src == 0 && si == 0 {
                    for q in 0..4 {
                        for k in 0..N_BINS {
                            f[OFF_HOG_SUB + q * N_BINS + k] =
                                (st.hog_sub[t][q][k] / nsub / gscale).sqrt();
                        }
                    }
                }
                if src == 1 && si < 2 {
                    for k in 0..N_BINS {
                        f[OFF_HOG_SIGNED + si * N_BINS + k] =
                            (st.signed[t][k] / npatch / gscale).sqrt();
                    }
                }
                if si >= 1 {
                    let (coh, c2, s2, _) = structure(st.tensor[t], npatch, gscale);
                    let o = OFF_STRUCTURE + (src * 2 + si - 1) * 3;
                    f[o] = 2.0 * coh - 0.6;
                    f[o + 1] = 2.0 * coh * c2;
                    f[o + 2] = 2.0 * coh * s2;
                }
            }
        }
        lines[src] = coarse_lines(&map, gw, gh, gscale);
    }

    // Context pools of the core.
    let core = core_channels();
    let mut core_buf = vec![0.0f32; ntok * N_CORE];
    for t in 0..ntok {
        for (k, &c) in core.iter().enumerate() {
            core_buf[t * N_CORE + k] = base[t * N_BASE + c];
        }
    }
    let p3 = pool_square(&core_buf, N_CORE, gw, gh, 1);
    let p7 = pool_square(&core_buf, N_CORE, gw, gh, 3);
    let mut row_mean = vec![0.0f32; gh * N_CORE];
    let mut col_mean = vec![0.0f32; gw * N_CORE];
    for i in 0..gh {
        for j in 0..gw {
            for k in 0..N_CORE {
                let v = core_buf[(i * gw + j) * N_CORE + k];
                row_mean[i * N_CORE + k] += v / gw as f32;
                col_mean[j * N_CORE + k] += v / gh as f32;
            }
        }
    }

    // Votes.
    let (_, bot_i) = votes(&lines[0], gw, gh);
    let (acc_g, bot_g) = votes(&lines[1], gw, gh);
    let vp_i = intersections(&lines[0], gw, gh);
    let vp_g = intersections(&lines[1], gw, gh);
    let mut pair = vec![0.0f32; ntok * 6];
    for t in 0..ntok {
        pair[t * 6..(t + 1) * 6].copy_from_slice(&[
            acc_g[t][0],
            acc_g[t][1],
            vp_g[t],
            vp_i[t],
            0.0,
            0.0,
        ]);
    }
    let p3v = pool_square(&pair, 6, gw, gh, 1);
    let p7v = pool_square(&pair, 6, gw, gh, 3);
    let npatch_f = (PATCH * PATCH) as f32;
    let soil: Vec<f32> = soil_tok.iter().map(|v| v / npatch_f).collect();
    let plant: Vec<f32> = plant_tok.iter().map(|v| v / npatch_f).collect();
    let corridor = [
        corridor_stats(&soil, gw, gh),
        corridor_stats(&plant, gw, gh),
    ];
    let mut vote_buf = vec![0.0f32; ntok * N_VOTES];
    for t in 0..ntok {
        let v = &mut vote_buf[t * N_VOTES..(t + 1) * N_VOTES];
        v[0] = pair[t * 6];
        v[1] = pair[t * 6 + 1];
        v[2] = p3v[t * 6];
        v[3] = p3v[t * 6 + 1];
        v[4] = pair[t * 6 + 2];
        v[5] = p3v[t * 6 + 2];
        v[6] = p7v[t * 6 + 2];
        v[7] = p3v[t * 6 + 3];
        for (m, c) in corridor.iter().enumerate() {
            v[8 + m * 5..8 + (m + 1) * 5].copy_from_slice(&c[t]);
        }
    }

    // Assemble channel-major output.
    let mut out = vec![0.0f32; BUILTIN_DIM * ntok];
    let pi = std::f32::consts::PI;
    for i in 0..gh {
        for j in 0..gw {
            let t = i * gw + j;
            let mut f = [0.0f32; BUILTIN_DIM];
            f[..N_BASE].copy_from_slice(&base[t * N_BASE..(t + 1) * N_BASE]);
            for k in 0..N_CORE {
                f[OFF_CONTEXT + k] = p3[t * N_CORE + k];
                f[OFF_CONTEXT + N_CORE + k] = p7[t * N_CORE + k];
                f[OFF_CONTEXT + 2 * N_CORE + k] = row_mean[i * N_CORE + k];
                f[OFF_CONTEXT + 3 * N_CORE + k] = col_mean[j * N_CORE + k];
            }
            f[OFF_VOTES..OFF_VOTES + N_VOTES]
                .copy_from_slice(&vote_buf[t * N_VOTES..(t + 1) * N_VOTES]);
            f[OFF_BOTTOM..OFF_BOTTOM + 4].copy_from_slice(&[
                bot_i[j][0],
                bot_i[j][1],
                bot_g[j][0],
                bot_g[j][1],
            ]);
            let u = 2.0 * (j as f32 + 0.5) / gw as f32 - 1.0;
            let v = 2.0 * (i as f32 + 0.5) / gh as f32 - 1.0;
            f[OFF_POSITION] = u;
            f[OFF_POSITION + 1] = v;
            for (n, k) in [1.0f32, 2.0, 4.0].into_iter().enumerate() {
                let b = OFF_POSITION + 2 + n * 4;
                f[b] = (pi * k * u).sin();
                f[b + 1] = (pi * k * u).cos();
                f[b + 2] = (pi * k * v).sin();
                f[b + 3] = (pi * k * v).cos();
            }
            for (c, val) in f.iter().enumerate() {
                out[c * ntok + t] = *val;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn groups_tile_all_channels_and_flip_rules_are_a_signed_involution() {
        let mut next = 0;
        for g in CHANNEL_GROUPS {
            assert_eq!(
                g.offset, next,
                "group {} starts at the wrong offset",
                g.name
            );
            next += g.len;
        }
        assert_eq!(next, BUILTIN_DIM);
        let rules = flip_rules();
        assert_eq!(rules.len(), BUILTIN_DIM);
        for (c, r) in rules.iter().enumerate() {
            let back = rules[r.source];
            assert_eq!(back.source, c, "flip of channel {c} is not an involution");
            assert_eq!(back.sign * r.sign, 1.0);
        }
    }

    /// A batch the encoder cannot take is an error, not a panic or an empty output.
    #[test]
    fn bad_input_is_an_error() {
        let device = crate::backend::default_device();
        let enc = BuiltinEncoder::new((28, 42), &device);
        let encode = |shape: [usize; 4]| enc.encode(Tensor::<4>::zeros(shape, &device));
        assert!(matches!(
            encode([1, 1, 28, 42]),
            Err(EncoderError::Channels { channels: 1 })
        ));
        assert!(matches!(
            encode([0, 3, 28, 42]),
            Err(EncoderError::EmptyBatch)
        ));
        assert!(matches!(
            encode([1, 3, 30, 42]),
            Err(EncoderError::InputSize {
                height: 30,
                width: 42,
                expected_height: 28,
                expected_width: 42
            })
        ));
        assert!(matches!(
            encode([2, 3, 28, 42]).map(|t| t.dims()),
            Ok([2, BUILTIN_DIM, 2, 3])
        ));
        assert!(matches!(
            BuiltinEncoder::encode_planar(&[0.0; 3 * 30 * 42], 1, 30, 42),
            Err(EncoderError::BadInputSize {
                height: 30,
                width: 42
            })
        ));
        assert!(matches!(
            BuiltinEncoder::encode_planar(&[0.0; 10], 1, 28, 42),
            Err(EncoderError::InputLength { len: 10, .. })
        ));
    }
}
