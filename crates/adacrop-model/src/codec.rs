//! The keypoint <-> heatmap codec, kept apart from the network (as in mmpose): Gaussian targets
//! for training, argmax decoding with sub-pixel refinement and a confidence per keypoint, and a
//! differentiable soft-argmax on burn tensors for the stereo vanishing-point loss.
//!
//! # Coordinates
//! Keypoints are in the dataset's pixels (`u` right, `v` down, pixel centres at integers, e.g.
//! 320x224). Heatmaps are `[3, Hh, Wh]` (channels VP, left, right). Heatmap cell `(x, y)` has its
//! centre at image `u = (x + 0.5) * W / Wh - 0.5`, `v = (y + 0.5) * H / Hh - 0.5` (the
//! half-pixel convention of a resize), see [`HeatmapCodec::image_from_heatmap`].
//!
//! # Off-image intercepts
//! An intercept is where a crop row's image line meets the bottom row `v = H - 1`; it is often
//! outside the image (up to half an image width beyond a border and more). The network never
//! predicts it directly. Instead each intercept channel targets the **border point**: walking
//! along the row line from the intercept towards the vanishing point, the first point inside the
//! image rectangle `[0, W - 1] x [0, H - 1]`. For an intercept inside the image that is the
//! intercept itself; otherwise it is where the row line leaves the image through the left
//! (`u = 0`) or right (`u = W - 1`) border. Border points lie up to half a heatmap cell
//! outside the outermost cell centres; the sub-pixel refinement extrapolates there exactly. Decoding extends the line from
//! the decoded vanishing point through the decoded border point to `v = H - 1`
//! (`adacrop_geometry::projection::line_through_at_row`), so the representation is exact for any
//! intercept whose row line crosses the image below the vanishing point.
//!
//! # Defaults
//! `sigma = 2.0` heatmap cells (mmpose's default for 64x48 maps; about 7 image pixels at
//! 320x224 -> 88x64). `soft_argmax_beta = 20`: the soft-argmax is a softmax of
//! `beta * heatmap` over the whole map, which for maps scaled like the targets (peak ~ 1)
//! concentrates the weight within about half a cell of the peak.

use adacrop_geometry::projection::line_through_at_row;
use adacrop_geometry::{Keypoint, KeypointTriple};
use burn::tensor::activation::log_softmax;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::decoder::{COMPOSED_CHANNELS, NUM_KEYPOINTS};

/// Default Gaussian sigma of the targets, in heatmap cells.
pub const DEFAULT_SIGMA: f64 = 2.0;
/// Default inverse temperature of the soft-argmax.
pub const DEFAULT_SOFT_ARGMAX_BETA: f64 = 20.0;
/// A decoded border point must lie at least this many pixels below the decoded vanishing point
/// for the row line to be extended (else the intercept falls back to straight down).
pub const MIN_LINE_DROP_PX: f64 = 1.0;
/// Default cap on the extension factor `t = (H - 1 - VP_v) / (B_v - VP_v)` by which decoding
/// continues the line from the VP through a border point `B` to the bottom row.
///
/// Labelled row lines need far less: on the synthetic domains the largest factor is 2.9 on the
/// corn fields and 8.8 on the orchard (5 m rows seen from 1 m, tilted 15 deg) in rendered sets;
/// a sweep of 40,000 orchard poses of the default ranges found up to 11.9 (19 labels above 10,
/// which even a perfect border point decodes 41 px off at the median). A predicted border point
/// almost level with the VP would otherwise multiply its error by up to `H`.
pub const DEFAULT_MAX_LINE_EXTENSION: f64 = 10.0;

/// Codec errors.
#[derive(Debug, Error, PartialEq)]
pub enum CodecError {
    /// A configuration value is out of range.
    #[error("codec config `{field}` {reason}")]
    InvalidConfig {
        /// Field name.
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A keypoint or heatmap value is NaN or infinite.
    #[error("non-finite {what}")]
    NonFinite {
        /// What was non-finite.
        what: &'static str,
    },
    /// The vanishing point is on or below the bottom row, so no row line reaches the bottom row
    /// below it.
    #[error("vanishing point v = {v:.2} is not above the bottom row v = {bottom_row}")]
    VanishingPointBelowBottomRow {
        /// The vanishing point's v.
        v: f64,
        /// The bottom row (H - 1).
        bottom_row: f64,
    },
    /// A row line between its intercept and the vanishing point never crosses the image.
    #[error(
        "the {which} row line (intercept u = {u:.1}) never crosses the image above the bottom row"
    )]
    RowLineMissesImage {
        /// `left` or `right`.
        which: &'static str,
        /// The intercept's u.
        u: f64,
    },
    /// Heatmaps of the wrong shape.
    #[error("heatmaps have shape {got:?}, expected {expected:?}")]
    HeatmapShape {
        /// Expected shape (`[N, 3, Hh, Wh]` or `[3, Hh, Wh]`).
        expected: Vec<usize>,
        /// Actual shape.
        got: Vec<usize>,
    },
}

/// Codec configuration (stored in checkpoints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeatmapCodecConfig {
    /// Dataset image width W in pixels (e.g. 320).
    pub image_width: u32,
    /// Dataset image height H in pixels (e.g. 224).
    pub image_height: u32,
    /// Heatmap width Wh (4x the token-grid width, e.g. 88).
    pub heatmap_width: usize,
    /// Heatmap height Hh (4x the token-grid height, e.g. 64).
    pub heatmap_height: usize,
    /// Gaussian sigma of the targets in heatmap cells. Larger is easier to learn but blurrier;
    /// change it together with the loss weighting.
    #[serde(default = "default_sigma")]
    pub sigma: f64,
    /// Inverse temperature of [`HeatmapCodec::soft_argmax`]. Lower it if heatmaps are scaled
    /// with a peak well above 1.
    #[serde(default = "default_beta")]
    pub soft_argmax_beta: f64,
    /// Cap on the factor by which decoding extends the line VP -> border point to the bottom
    /// row (see [`DEFAULT_MAX_LINE_EXTENSION`]); raise it for a rig whose labelled lines need
    /// more (e.g. very wide rows seen from a low camera).
    #[serde(default = "default_max_line_extension")]
    pub max_line_extension: f64,
}

fn default_max_line_extension() -> f64 {
    DEFAULT_MAX_LINE_EXTENSION
}

fn default_sigma() -> f64 {
    DEFAULT_SIGMA
}

fn default_beta() -> f64 {
    DEFAULT_SOFT_ARGMAX_BETA
}

impl HeatmapCodecConfig {
    /// A config with the default sigma and beta for images `(width, height)` and heatmaps
    /// `(height, width)` (e.g. `(320, 224)` and `(64, 88)`).
    pub fn new(image_size_wh: (u32, u32), heatmap_size_hw: (usize, usize)) -> Self {
        Self {
            image_width: image_size_wh.0,
            image_height: image_size_wh.1,
            heatmap_width: heatmap_size_hw.1,
            heatmap_height: heatmap_size_hw.0,
            sigma: DEFAULT_SIGMA,
            soft_argmax_beta: DEFAULT_SOFT_ARGMAX_BETA,
            max_line_extension: DEFAULT_MAX_LINE_EXTENSION,
        }
    }
}

/// Training targets of one image.
#[derive(Debug, Clone, PartialEq)]
pub struct HeatmapTarget {
    /// `[3, Hh, Wh]` row-major Gaussian heatmaps (peak 1 at the target point).
    pub heatmaps: Vec<f32>,
    /// Per keypoint: 1 when its target point lies inside the image, else 0 (use as loss weight).
    pub weights: [f32; NUM_KEYPOINTS],
    /// The targeted points in image pixels: the VP and the two border points.
    pub points: [Keypoint; NUM_KEYPOINTS],
}

/// Keypoints decoded from one image's heatmaps.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedKeypoints {
    /// Vanishing point and bottom-row intercepts in image pixels.
    pub keypoints: KeypointTriple,
    /// Per keypoint (VP, left, right): the heatmap's peak value (targets peak at 1).
    pub confidence: [f32; NUM_KEYPOINTS],
    /// The refined heatmap peaks in image pixels (VP and the two border points).
    pub heatmap_points: [Keypoint; NUM_KEYPOINTS],
    /// For (left, right): the border point was not at least [`MIN_LINE_DROP_PX`] below the VP,
    /// so the intercept is the border point moved straight down to the bottom row.
    pub degenerate_lines: [bool; 2],
    /// For (left, right): the line's extension factor was capped at
    /// [`HeatmapCodecConfig::max_line_extension`] (the intercept is `VP + t_max * (B - VP)`
    /// in `u`, on the bottom row).
    pub capped_lines: [bool; 2],
}

/// The codec (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct HeatmapCodec {
    config: HeatmapCodecConfig,
}

impl HeatmapCodec {
    /// Validate `config` and build the codec.
    pub fn new(config: HeatmapCodecConfig) -> Result<Self, CodecError> {
        let invalid =
            |field: &'static str, reason: String| Err(CodecError::InvalidConfig { field, reason });
        if config.image_width < 2 || config.image_height < 2 {
            return invalid(
                "image_width/image_height",
                format!(
                    "must be >= 2, got {}x{}",
                    config.image_width, config.image_height
                ),
            );
        }
        if config.heatmap_width < 3 || config.heatmap_height < 3 {
            return invalid(
                "heatmap_width/heatmap_height",
                format!(
                    "must be >= 3, got {}x{}",
                    config.heatmap_width, config.heatmap_height
                ),
            );
        }
        if !(config.sigma.is_finite() && config.sigma > 0.0) {
            return invalid(
                "sigma",
                format!("must be finite and > 0, got {}", config.sigma),
            );
        }
        if !(config.soft_argmax_beta.is_finite() && config.soft_argmax_beta > 0.0) {
            return invalid(
                "soft_argmax_beta",
                format!("must be finite and > 0, got {}", config.soft_argmax_beta),
            );
        }
        if !(config.max_line_extension.is_finite() && config.max_line_extension >= 1.0) {
            return invalid(
                "max_line_extension",
                format!("must be finite and >= 1, got {}", config.max_line_extension),
            );
        }
        Ok(Self { config })
    }

    /// The configuration.
    pub fn config(&self) -> &HeatmapCodecConfig {
        &self.config
    }

    /// Heatmap shape `[3, Hh, Wh]`.
    pub fn heatmap_shape(&self) -> [usize; 3] {
        [
            NUM_KEYPOINTS,
            self.config.heatmap_height,
            self.config.heatmap_width,
        ]
    }

    fn scale(&self) -> (f64, f64) {
        (
            f64::from(self.config.image_width) / self.config.heatmap_width as f64,
            f64::from(self.config.image_height) / self.config.heatmap_height as f64,
        )
    }

    /// Image pixel `[u, v]` of heatmap position `[x, y]` (cell centres at integers).
    pub fn image_from_heatmap(&self, p: [f64; 2]) -> Keypoint {
        let (sx, sy) = self.scale();
        [(p[0] + 0.5) * sx - 0.5, (p[1] + 0.5) * sy - 0.5]
    }

    /// Heatmap position `[x, y]` of image pixel `[u, v]`.
    pub fn heatmap_from_image(&self, p: Keypoint) -> [f64; 2] {
        let (sx, sy) = self.scale();
        [(p[0] + 0.5) / sx - 0.5, (p[1] + 0.5) / sy - 0.5]
    }

    /// The image rectangle `[u_min, v_min, u_max, v_max] = [0, 0, W - 1, H - 1]` (pixel
    /// centres) that border points lie in.
    pub fn image_rect(&self) -> [f64; 4] {
        [
            0.0,
            0.0,
            f64::from(self.config.image_width) - 1.0,
            f64::from(self.config.image_height) - 1.0,
        ]
    }

    /// The bottom image row `H - 1` on which intercepts are defined.
    pub fn bottom_row(&self) -> f64 {
        f64::from(self.config.image_height) - 1.0
    }

    /// The point each channel targets: the VP itself and the two border points.
    pub fn target_points(
        &self,
        keypoints: &KeypointTriple,
    ) -> Result<[Keypoint; NUM_KEYPOINTS], CodecError> {
        if !keypoints.is_finite() {
            return Err(CodecError::NonFinite { what: "keypoint" });
        }
        let vp = keypoints.vanishing_point;
        let bottom_row = self.bottom_row();
        if vp[1] >= bottom_row {
            return Err(CodecError::VanishingPointBelowBottomRow {
                v: vp[1],
                bottom_row,
            });
        }
        let left = self.border_point(keypoints.left_intercept, vp, "left")?;
        let right = self.border_point(keypoints.right_intercept, vp, "right")?;
        Ok([vp, left, right])
    }

    /// First point of the segment `intercept -> vp` inside the image rectangle (Liang-Barsky).
    fn border_point(
        &self,
        intercept: Keypoint,
        vp: Keypoint,
        which: &'static str,
    ) -> Result<Keypoint, CodecError> {
        let [u_min, v_min, u_max, v_max] = self.image_rect();
        let (du, dv) = (vp[0] - intercept[0], vp[1] - intercept[1]);
        let mut t_enter: f64 = 0.0;
        let mut t_exit: f64 = 1.0;
        let miss = CodecError::RowLineMissesImage {
            which,
            u: intercept[0],
        };
        for (p, q) in [
            (-du, intercept[0] - u_min),
            (du, u_max - intercept[0]),
            (-dv, intercept[1] - v_min),
            (dv, v_max - intercept[1]),
        ] {
            if p == 0.0 {
                if q < 0.0 {
                    return Err(miss);
                }
            } else if p < 0.0 {
                t_enter = t_enter.max(q / p);
            } else {
                t_exit = t_exit.min(q / p);
            }
        }
        if t_enter > t_exit {
            return Err(miss);
        }
        Ok([intercept[0] + t_enter * du, intercept[1] + t_enter * dv])
    }

    /// Gaussian target heatmaps of one image.
    pub fn encode(&self, keypoints: &KeypointTriple) -> Result<HeatmapTarget, CodecError> {
        let points = self.target_points(keypoints)?;
        let (hh, wh) = (self.config.heatmap_height, self.config.heatmap_width);
        let mut heatmaps = vec![0.0f32; NUM_KEYPOINTS * hh * wh];
        let inv_two_sigma2 = 1.0 / (2.0 * self.config.sigma * self.config.sigma);
        let (w, h) = (
            f64::from(self.config.image_width),
            f64::from(self.config.image_height),
        );
        let mut weights = [0.0f32; NUM_KEYPOINTS];
        for (k, point) in points.iter().enumerate() {
            let inside =
                point[0] >= -0.5 && point[0] <= w - 0.5 && point[1] >= -0.5 && point[1] <= h - 0.5;
            weights[k] = if inside { 1.0 } else { 0.0 };
            let [cx, cy] = self.heatmap_from_image(*point);
            let gx: Vec<f64> = (0..wh)
                .map(|x| (-(x as f64 - cx).powi(2) * inv_two_sigma2).exp())
                .collect();
            let channel = &mut heatmaps[k * hh * wh..(k + 1) * hh * wh];
            for y in 0..hh {
                let gy = (-(y as f64 - cy).powi(2) * inv_two_sigma2).exp();
                for (x, g) in gx.iter().enumerate() {
                    channel[y * wh + x] = (gy * g) as f32;
                }
            }
        }
        Ok(HeatmapTarget {
            heatmaps,
            weights,
            points,
        })
    }

    /// Targets of a batch as tensors: heatmaps `[N, 3, Hh, Wh]` and weights `[N, 3]`.
    pub fn encode_batch(
        &self,
        keypoints: &[KeypointTriple],
        device: &Device,
    ) -> Result<(Tensor<4>, Tensor<2>), CodecError> {
        let [k, hh, wh] = self.heatmap_shape();
        let n = keypoints.len();
        let mut maps = Vec::with_capacity(n * k * hh * wh);
        let mut weights = Vec::with_capacity(n * k);
        for kp in keypoints {
            let target = self.encode(kp)?;
            maps.extend_from_slice(&target.heatmaps);
            weights.extend_from_slice(&target.weights);
        }
        Ok((
            Tensor::from_data(TensorData::new(maps, [n, k, hh, wh]), device),
            Tensor::from_data(TensorData::new(weights, [n, k]), device),
        ))
    }

    /// Decode one image's heatmaps (`[3, Hh, Wh]` row-major): per channel the argmax refined to
    /// sub-cell precision by a quadratic fit of the log-heatmap on three cells per axis (exact for
    /// a Gaussian; falls back to a quadratic on raw values where they are not positive), then the
    /// intercepts by extending VP -> border point to the bottom row. A composed decoder's
    /// `[5, Hh, Wh]` (see [`crate::decoder`]) gives the VP from channel 0 and extends the left
    /// intercept's row line through the VP of channel 3 and the right's through that of channel
    /// 4, each intercept trunk's own.
    pub fn decode(&self, heatmaps: &[f32]) -> Result<DecodedKeypoints, CodecError> {
        let shape = self.heatmap_shape();
        let [_, hh, wh] = shape;
        let per = hh * wh;
        let composed = heatmaps.len() == COMPOSED_CHANNELS * per;
        if heatmaps.len() != NUM_KEYPOINTS * per && !composed {
            return Err(CodecError::HeatmapShape {
                expected: shape.to_vec(),
                got: vec![heatmaps.len()],
            });
        }
        if heatmaps.iter().any(|v| !v.is_finite()) {
            return Err(CodecError::NonFinite {
                what: "heatmap value",
            });
        }
        let peak = |k: usize| {
            let channel = &heatmaps[k * per..(k + 1) * per];
            let (mut best, mut best_value) = (0usize, f32::NEG_INFINITY);
            for (i, &v) in channel.iter().enumerate() {
                if v > best_value {
                    best = i;
                    best_value = v;
                }
            }
            let (iy, ix) = (best / wh, best % wh);
            let x = refine(|x| channel[iy * wh + x], ix, wh);
            let y = refine(|y| channel[y * wh + ix], iy, hh);
            (self.image_from_heatmap([x, y]), best_value)
        };
        let mut points = [[0.0; 2]; NUM_KEYPOINTS];
        let mut confidence = [0.0f32; NUM_KEYPOINTS];
        for k in 0..NUM_KEYPOINTS {
            (points[k], confidence[k]) = peak(k);
        }
        // Each row line runs through the VP of its intercept's own trunk: channels 3 and 4 of
        // a composed decoder's heatmaps, else the VP itself.
        let line_vps = if composed {
            [peak(NUM_KEYPOINTS).0, peak(NUM_KEYPOINTS + 1).0]
        } else {
            [points[0], points[0]]
        };
        let bottom_row = self.bottom_row();
        let mut degenerate_lines = [false; 2];
        let mut capped_lines = [false; 2];
        let mut intercepts = [[0.0; 2]; 2];
        let max_t = self.config.max_line_extension;
        for side in 0..2 {
            let vp = line_vps[side];
            let border = points[side + 1];
            let drop = border[1] - vp[1];
            let u = if drop < MIN_LINE_DROP_PX {
                None
            } else if (bottom_row - vp[1]) > max_t * drop {
                capped_lines[side] = true;
                Some(vp[0] + max_t * (border[0] - vp[0]))
            } else {
                line_through_at_row(vp, border, bottom_row, "decoded row").ok()
            };
            intercepts[side] = match u {
                Some(u) if u.is_finite() => [u, bottom_row],
                _ => {
                    degenerate_lines[side] = true;
                    [border[0], bottom_row]
                }
            };
        }
        Ok(DecodedKeypoints {
            keypoints: KeypointTriple {
                vanishing_point: points[0],
                left_intercept: intercepts[0],
                right_intercept: intercepts[1],
            },
            confidence,
            heatmap_points: points,
            degenerate_lines,
            capped_lines,
        })
    }

    /// Decode a batch of heatmaps `[N, 3, Hh, Wh]` (`[N, 5, Hh, Wh]` from a composed decoder).
    pub fn decode_batch(&self, heatmaps: Tensor<4>) -> Result<Vec<DecodedKeypoints>, CodecError> {
        let dims = heatmaps.dims();
        let shape = self.heatmap_shape();
        let channels_ok = dims[1] == shape[0] || dims[1] == COMPOSED_CHANNELS;
        if !channels_ok || dims[2..] != shape[1..] {
            return Err(CodecError::HeatmapShape {
                expected: vec![dims[0], shape[0], shape[1], shape[2]],
                got: dims.to_vec(),
            });
        }
        let values = heatmaps
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|_| CodecError::NonFinite {
                what: "heatmap tensor (unreadable)",
            })?;
        let per = dims[1] * shape[1] * shape[2];
        values.chunks(per).map(|chunk| self.decode(chunk)).collect()
    }

    /// Differentiable soft-argmax: per channel, a softmax of `beta * heatmap` over the whole
    /// map, and the expected cell centre in image pixels. For intercept channels this is the
    /// border point (see the module docs), not the intercept. Being a weighted mean of cell
    /// centres, it cannot reach the outermost ~half cell next to the image border (about 1.3 px
    /// at 320x224 -> 88x64); use [`decode`](Self::decode) for evaluation.
    ///
    /// # Shapes
    /// - `heatmaps`: `[N, 3, Hh, Wh]` (raw decoder output)
    /// - returns: `[N, 3, 2]`, `(u, v)` in image pixels
    pub fn soft_argmax(&self, heatmaps: Tensor<4>) -> Tensor<3> {
        self.soft_argmax_entropy(heatmaps).0
    }

    /// [`soft_argmax`](Self::soft_argmax) plus the entropy (nats) of each keypoint's softmax
    /// distribution `p = softmax(beta * heatmap)`: `H = -Σ p ln p`, between about 0 for a single
    /// sharp peak and `ln(Hh * Wh)` for a flat map. Differentiable; the stage-1 adaptation uses
    /// it to keep the VP heatmap from flattening (a flat map puts every soft-argmax at the map
    /// centre, which trivially agrees between the two images of a pair).
    ///
    /// # Shapes
    /// - `heatmaps`: `[N, 3, Hh, Wh]` (raw decoder output)
    /// - returns: points `[N, 3, 2]` (`(u, v)` in image pixels) and entropies `[N, 3]`
    pub fn soft_argmax_entropy(&self, heatmaps: Tensor<4>) -> (Tensor<3>, Tensor<2>) {
        let [n, k, hh, wh] = heatmaps.dims();
        let device = heatmaps.device();
        let log_probs = log_softmax(
            heatmaps
                .reshape([n, k, hh * wh])
                .mul_scalar(self.config.soft_argmax_beta),
            2,
        );
        let probs = log_probs.clone().exp();
        let entropy = (probs.clone() * log_probs).sum_dim(2).neg().reshape([n, k]);
        let mut us = Vec::with_capacity(hh * wh);
        let mut vs = Vec::with_capacity(hh * wh);
        for y in 0..hh {
            for x in 0..wh {
                let [u, v] = self.image_from_heatmap([x as f64, y as f64]);
                us.push(u as f32);
                vs.push(v as f32);
            }
        }
        let grid_u: Tensor<3> = Tensor::from_data(TensorData::new(us, [1, 1, hh * wh]), &device);
        let grid_v: Tensor<3> = Tensor::from_data(TensorData::new(vs, [1, 1, hh * wh]), &device);
        let u = (probs.clone() * grid_u).sum_dim(2);
        let v = (probs * grid_v).sum_dim(2);
        (Tensor::cat(vec![u, v], 2), entropy)
    }
}

/// Sub-cell peak position along one axis around the argmax `i` of a line of `len` samples read
/// through `f`: the vertex of the parabola through three consecutive samples (the window shifts
/// inwards at the map's edges), fitted to the logarithm when all three are positive. The result
/// stays within one cell of `i`.
fn refine(f: impl Fn(usize) -> f32, i: usize, len: usize) -> f64 {
    let c = i.clamp(1, len - 2);
    let (a, b, d) = (f64::from(f(c - 1)), f64::from(f(c)), f64::from(f(c + 1)));
    let (a, b, d) = if a > 0.0 && b > 0.0 && d > 0.0 {
        (a.ln(), b.ln(), d.ln())
    } else {
        (a, b, d)
    };
    let curvature = a - 2.0 * b + d;
    if curvature >= 0.0 || !curvature.is_finite() {
        return i as f64;
    }
    let vertex = c as f64 + 0.5 * (a - d) / curvature;
    vertex.clamp(i as f64 - 1.0, i as f64 + 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::default_device;

    fn codec() -> Result<HeatmapCodec, CodecError> {
        HeatmapCodec::new(HeatmapCodecConfig::new((320, 224), (64, 88)))
    }

    fn triple(vp: Keypoint, left_u: f64, right_u: f64) -> KeypointTriple {
        KeypointTriple {
            vanishing_point: vp,
            left_intercept: [left_u, 223.0],
            right_intercept: [right_u, 223.0],
        }
    }

    /// The targets of the triangle VP (160, 60), intercepts 40 / 280, with the left channel
    /// replaced by a peak at `peak` (the VP channel of a triangle with its VP there).
    fn with_left_peak_at(c: &HeatmapCodec, peak: Keypoint) -> Result<Vec<f32>, CodecError> {
        let hw = 64 * 88;
        let mut maps = c.encode(&triple([160.0, 60.0], 40.0, 280.0))?.heatmaps;
        let donor = c.encode(&triple(peak, 10.0, 280.0))?.heatmaps;
        maps[hw..2 * hw].copy_from_slice(&donor[..hw]);
        Ok(maps)
    }

    fn max_err(a: &KeypointTriple, b: &KeypointTriple) -> f64 {
        a.to_array()
            .iter()
            .zip(b.to_array())
            .flat_map(|(p, q)| [(p[0] - q[0]).abs(), (p[1] - q[1]).abs()])
            .fold(0.0, f64::max)
    }

    #[test]
    fn pixel_centre_mapping_round_trips() -> Result<(), CodecError> {
        let c = codec()?;
        // 320 / 88 px per cell: cell 0's centre is at u = 0.5 * 320 / 88 - 0.5.
        let p = c.image_from_heatmap([0.0, 0.0]);
        assert!((p[0] - (0.5 * 320.0 / 88.0 - 0.5)).abs() < 1e-12);
        assert!((p[1] - (0.5 * 3.5 - 0.5)).abs() < 1e-12);
        let q = c.heatmap_from_image([123.4, 56.7]);
        let r = c.image_from_heatmap(q);
        assert!((r[0] - 123.4).abs() < 1e-9 && (r[1] - 56.7).abs() < 1e-9);
        // The image's outer edges (-0.5 and W - 0.5) map to the heatmap's outer edges.
        let e = c.heatmap_from_image([319.5, 223.5]);
        assert!((e[0] - 87.5).abs() < 1e-9 && (e[1] - 63.5).abs() < 1e-9);
        Ok(())
    }

    #[test]
    fn round_trip_in_image() -> Result<(), CodecError> {
        let c = codec()?;
        for (vp, l, r) in [
            ([160.3, 70.7], 40.2, 290.6),
            ([101.9, 5.2], 3.0, 316.4),
            ([250.0, 150.25], 180.5, 318.9),
            ([1.0, 1.0], 0.0, 319.0),
        ] {
            let kp = triple(vp, l, r);
            let target = c.encode(&kp)?;
            assert_eq!(target.weights, [1.0; 3]);
            let decoded = c.decode(&target.heatmaps)?;
            let err = max_err(&kp, &decoded.keypoints);
            assert!(err < 0.5, "{kp:?} -> {:?}: {err}", decoded.keypoints);
            assert_eq!(decoded.degenerate_lines, [false, false]);
            assert_eq!(decoded.capped_lines, [false, false]);
            for conf in decoded.confidence {
                assert!(conf > 0.8 && conf <= 1.0, "{conf}");
            }
        }
        Ok(())
    }

    #[test]
    fn round_trip_off_image_intercepts_up_to_half_a_width() -> Result<(), CodecError> {
        let c = codec()?;
        for vp in [[160.0, 60.0], [120.7, 30.3], [205.2, 95.9]] {
            for (l, r) in [
                (-160.0, 479.0),
                (-100.3, 400.7),
                (-0.6, 319.6),
                (-159.9, 200.0),
                (50.0, 478.8),
            ] {
                let kp = triple(vp, l, r);
                let target = c.encode(&kp)?;
                // Off-image intercepts target a point on the left/right image border.
                let [u_min, _, u_max, _] = c.image_rect();
                if l < 0.0 {
                    assert!((target.points[1][0] - u_min).abs() < 1e-9);
                }
                if r > 319.0 {
                    assert!((target.points[2][0] - u_max).abs() < 1e-9);
                }
                let decoded = c.decode(&target.heatmaps)?;
                let err = max_err(&kp, &decoded.keypoints);
                assert!(err < 0.5, "{kp:?} -> {:?}: {err}", decoded.keypoints);
            }
        }
        Ok(())
    }

    /// A composed decoder's five channels: the VP comes from channel 0, each intercept is
    /// extended through the VP of its own trunk (channels 3 and 4), as that trunk alone would
    /// decode it.
    #[test]
    fn each_row_line_runs_through_its_trunks_vp() -> Result<(), CodecError> {
        let c = codec()?;
        let [_, hh, wh] = c.heatmap_shape();
        let per = hh * wh;
        // Off-image intercepts, so that their decoding depends on the VP.
        let of_vp = triple([190.0, 85.0], -40.0, 380.0);
        let of_left = triple([150.0, 60.0], -120.0, 430.0);
        let of_right = triple([120.0, 70.0], -90.0, 460.0);
        let maps = |t: &KeypointTriple| c.encode(t).map(|e| e.heatmaps);
        let (mv, ml, mr) = (maps(&of_vp)?, maps(&of_left)?, maps(&of_right)?);
        let mut five = mv[..per].to_vec();
        five.extend_from_slice(&ml[per..2 * per]);
        five.extend_from_slice(&mr[2 * per..]);
        five.extend_from_slice(&ml[..per]);
        five.extend_from_slice(&mr[..per]);
        let composed = c.decode(&five)?;
        assert!(
            max_err(
                &triple(composed.keypoints.vanishing_point, 0.0, 0.0),
                &triple(of_vp.vanishing_point, 0.0, 0.0)
            ) < 0.5
        );
        let (alone_left, alone_right) = (c.decode(&ml)?, c.decode(&mr)?);
        assert_eq!(
            composed.keypoints.left_intercept,
            alone_left.keypoints.left_intercept
        );
        assert_eq!(
            composed.keypoints.right_intercept,
            alone_right.keypoints.right_intercept
        );
        // Without channels 3 and 4 the same border points are extended through the VP of
        // channel 0, to other intercepts.
        let three = c.decode(&five[..3 * per])?;
        assert_eq!(
            three.keypoints.vanishing_point,
            composed.keypoints.vanishing_point
        );
        for (a, b) in [
            (
                three.keypoints.left_intercept,
                alone_left.keypoints.left_intercept,
            ),
            (
                three.keypoints.right_intercept,
                alone_right.keypoints.right_intercept,
            ),
        ] {
            assert!((a[0] - b[0]).abs() > 5.0);
        }
        // The batch decoder takes 3 or 5 channels, nothing else.
        let device = default_device();
        let batch = Tensor::<4>::from_data(TensorData::new(five.clone(), [1, 5, hh, wh]), &device);
        assert_eq!(c.decode_batch(batch)?[0].keypoints, composed.keypoints);
        for n in [4, 6] {
            let mut maps = five.clone();
            maps.resize(n * per, 0.0);
            let batch = Tensor::<4>::from_data(TensorData::new(maps, [1, n, hh, wh]), &device);
            assert!(matches!(
                c.decode_batch(batch),
                Err(CodecError::HeatmapShape { .. })
            ));
        }
        Ok(())
    }

    #[test]
    fn error_cases_are_typed() -> Result<(), CodecError> {
        let c = codec()?;
        assert!(matches!(
            c.encode(&triple([160.0, 223.0], 0.0, 300.0)),
            Err(CodecError::VanishingPointBelowBottomRow { .. })
        ));
        assert!(matches!(
            c.encode(&triple([f64::NAN, 50.0], 0.0, 300.0)),
            Err(CodecError::NonFinite { .. })
        ));
        // VP far to the left outside the image and the intercept further left: the line never
        // enters the image.
        assert!(matches!(
            c.encode(&triple([-50.0, 100.0], -400.0, 300.0)),
            Err(CodecError::RowLineMissesImage { which: "left", .. })
        ));
        assert!(matches!(
            c.decode(&[0.0; 10]),
            Err(CodecError::HeatmapShape { .. })
        ));
        let mut config = HeatmapCodecConfig::new((320, 224), (64, 88));
        config.sigma = 0.0;
        assert!(matches!(
            HeatmapCodec::new(config),
            Err(CodecError::InvalidConfig { field: "sigma", .. })
        ));
        Ok(())
    }

    #[test]
    fn degenerate_decoded_line_falls_back_and_is_flagged() -> Result<(), CodecError> {
        let c = codec()?;
        // Replace the left channel by a peak level with the VP.
        let maps = with_left_peak_at(&c, [30.0, 60.5])?;
        let decoded = c.decode(&maps)?;
        assert_eq!(decoded.degenerate_lines, [true, false]);
        assert!((decoded.keypoints.left_intercept[0] - 30.0).abs() < 0.5);
        Ok(())
    }

    #[test]
    fn codec_configs_without_the_extension_cap_read_the_default() -> Result<(), serde_json::Error> {
        // Checkpoints written before `max_line_extension` existed.
        let old = r#"{"image_width": 320, "image_height": 224, "heatmap_width": 88,
                      "heatmap_height": 64, "sigma": 1.5, "soft_argmax_beta": 20.0}"#;
        let config: HeatmapCodecConfig = serde_json::from_str(old)?;
        assert_eq!(config.max_line_extension, DEFAULT_MAX_LINE_EXTENSION);
        Ok(())
    }

    #[test]
    fn long_line_extensions_are_capped_and_flagged() -> Result<(), CodecError> {
        let c = codec()?;
        // VP at v = 60; the left row line leaves the image through u = 0 at v = 70 (t = 16.3 >
        // 10: capped), the right one at the bottom row (t = 1: not capped).
        let maps = with_left_peak_at(&c, [0.0, 70.0])?;
        let decoded = c.decode(&maps)?;
        assert_eq!(decoded.capped_lines, [true, false]);
        assert_eq!(decoded.degenerate_lines, [false, false]);
        let [bu, _] = decoded.heatmap_points[1];
        let [vu, _] = decoded.keypoints.vanishing_point;
        let want = vu + DEFAULT_MAX_LINE_EXTENSION * (bu - vu);
        assert!((decoded.keypoints.left_intercept[0] - want).abs() < 1e-9);
        // An uncapped codec extends the same line all the way (u ~ 160 - 16.3 * 160).
        let loose = HeatmapCodec::new(HeatmapCodecConfig {
            max_line_extension: 100.0,
            ..c.config().clone()
        })?;
        let far = loose.decode(&maps)?;
        assert_eq!(far.capped_lines, [false, false]);
        assert!(far.keypoints.left_intercept[0] < want - 500.0);
        // The cap is validated.
        assert!(matches!(
            HeatmapCodec::new(HeatmapCodecConfig {
                max_line_extension: 0.5,
                ..c.config().clone()
            }),
            Err(CodecError::InvalidConfig {
                field: "max_line_extension",
                ..
            })
        ));
        Ok(())
    }

    #[test]
    fn soft_argmax_matches_argmax_on_sharp_maps() -> Result<(), CodecError> {
        let c = codec()?;
        let kps = [
            triple([160.3, 70.7], 40.2, 290.6),
            triple([120.7, 30.3], -100.0, 400.0),
        ];
        let (maps, _) = c.encode_batch(&kps, &default_device())?;
        let hard = c.decode_batch(maps.clone())?;
        let soft = c.soft_argmax(maps);
        assert_eq!(soft.dims(), [2, 3, 2]);
        let soft = soft
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap_or_default();
        assert_eq!(soft.len(), 12);
        // The soft-argmax is a convex combination of cell centres: exact (< 0.5 px) inside
        // their hull, within the ~1.3 px margin to the image border outside it.
        let lo = c.image_from_heatmap([0.0, 0.0]);
        let hi = c.image_from_heatmap([87.0, 63.0]);
        let mut checked_inside = 0;
        for (n, h) in hard.iter().enumerate() {
            for k in 0..3 {
                for d in 0..2 {
                    let s = f64::from(soft[n * 6 + k * 2 + d]);
                    let p = h.heatmap_points[k][d];
                    let inside = p >= lo[d] + 1.0 && p <= hi[d] - 1.0;
                    let tolerance = if inside { 0.5 } else { 1.5 };
                    checked_inside += usize::from(inside);
                    let diff = (s - p).abs();
                    assert!(
                        diff < tolerance,
                        "sample {n} kp {k} dim {d}: soft {s} hard {p}"
                    );
                }
            }
        }
        assert!(checked_inside >= 8);
        Ok(())
    }

    #[test]
    fn soft_argmax_is_differentiable() {
        let device = crate::backend::default_autodiff_device();
        let Ok(c) = codec() else { panic!("codec") };
        let maps = Tensor::<4>::random(
            [1, 3, 64, 88],
            burn::tensor::Distribution::Normal(0.0, 0.1),
            &device,
        )
        .require_grad();
        let loss = c.soft_argmax(maps.clone()).sum();
        let grads = loss.backward();
        let g = maps
            .grad(&grads)
            .map(|g| g.abs().sum().into_scalar::<f32>());
        assert!(matches!(g, Some(v) if v > 0.0), "{g:?}");
    }

    #[test]
    fn entropy_is_log_cells_on_flat_maps_and_small_on_sharp_ones() -> Result<(), CodecError> {
        let c = codec()?;
        let device = default_device();
        let flat = Tensor::<4>::zeros([1, 3, 64, 88], &device);
        let (_, h) = c.soft_argmax_entropy(flat);
        let h = h
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .unwrap_or_default();
        let ln_cells = (64.0f32 * 88.0).ln();
        assert_eq!(h.len(), 3);
        for v in &h {
            assert!(
                (v - ln_cells).abs() < 1e-3,
                "flat map entropy {v} vs {ln_cells}"
            );
        }
        let (maps, _) = c.encode_batch(&[triple([160.3, 70.7], 40.2, 290.6)], &device)?;
        let (_, h) = c.soft_argmax_entropy(maps.clone());
        let h = h
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .unwrap_or_default();
        // A sigma-2 Gaussian target at beta 20 spreads over a few cells: well under half of a
        // flat map's entropy.
        for v in &h {
            assert!(*v > 0.0 && *v < 0.5 * ln_cells, "sharp map entropy {v}");
        }
        // Flattening (scaling the logits down) raises the entropy.
        let (_, h_half) = c.soft_argmax_entropy(maps.mul_scalar(0.5));
        let h_half = h_half
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .unwrap_or_default();
        assert!(
            h_half.iter().zip(&h).all(|(a, b)| a > b),
            "{h_half:?} vs {h:?}"
        );
        Ok(())
    }
}
