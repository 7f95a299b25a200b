//! Rectification of raw (distorted) camera images on import: a map from each rectified pixel
//! to the raw pixel it sees, built once per camera from its camera_info `K D R P`, then applied
//! to every image by bilinear sampling.
//!
//! For an output pixel `(u, v)` at `P`'s pinhole (`fx fy cx cy` of `P`), the ray is
//! `R^T * P_pinhole^-1 * (u, v, 1)` (`R` turns the raw camera into the rectified one), its
//! normalised point is distorted with `D` ([`adacrop_geometry::Distortion`]) and projected
//! with `K`. Pixel centres are at integer coordinates (OpenCV, ROS). Output pixels whose ray
//! points behind the raw camera, leaves the distortion's one-to-one domain, or lands more than
//! half a pixel outside the raw image are black.

use adacrop_geometry::{Distortion, DistortionError, DistortionModel};
use image::RgbImage;
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use thiserror::Error;

use crate::error::BagError;
use crate::messages::CameraInfo;

/// Why a camera_info cannot be rectified, or an image not be remapped.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RectifyError {
    /// The distortion model or its coefficients.
    #[error(transparent)]
    Distortion(#[from] DistortionError),
    /// `K` is not a camera matrix.
    #[error("K = {k:?} is not a camera matrix (positive finite fx, fy; last row 0 0 1)")]
    Intrinsics {
        /// `K`, row-major.
        k: [f64; 9],
    },
    /// `R` is not a rotation.
    #[error("R = {r:?} is not a rotation (R R^T = I, det R = +1, to 1e-3)")]
    Rotation {
        /// `R`, row-major.
        r: [f64; 9],
    },
    /// `P` has no usable pinhole.
    #[error("P = {p:?} has no positive finite focal length")]
    Projection {
        /// `P`, row-major 3x4.
        p: [f64; 12],
    },
    /// An image is not of the raw size the map was built for.
    #[error("image is {}x{}, the rectification map is for {}x{} raw images", found.0, found.1, expected.0, expected.1)]
    ImageSize {
        /// The image's (width, height).
        found: (u32, u32),
        /// The map's raw (width, height).
        expected: (u32, u32),
    },
}

/// Pinhole intrinsics of the rectified images, pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pinhole {
    /// Focal length along u.
    pub fx: f64,
    /// Focal length along v.
    pub fy: f64,
    /// Principal point u.
    pub cx: f64,
    /// Principal point v.
    pub cy: f64,
}

impl Pinhole {
    /// `fx fy cx cy` of a row-major 3x4 projection `P` (what ROS calls the rectified camera).
    pub fn from_projection(p: &[f64; 12]) -> Result<Self, RectifyError> {
        let pinhole = Self {
            fx: p[0],
            fy: p[5],
            cx: p[2],
            cy: p[6],
        };
        if !(pinhole.fx > 0.0 && pinhole.fy > 0.0 && p.iter().all(|v| v.is_finite())) {
            return Err(RectifyError::Projection { p: *p });
        }
        Ok(pinhole)
    }
}

/// A raw camera: intrinsics `K` (row-major 3x3, skew allowed), distortion `D`, and the
/// rectification rotation `R` (row-major 3x3) from the raw to the rectified camera.
#[derive(Debug, Clone, PartialEq)]
pub struct RawCamera {
    /// `K`.
    pub k: [f64; 9],
    /// `D` with its model.
    pub distortion: Distortion,
    /// `R`.
    pub r: [f64; 9],
    /// Raw image (width, height).
    pub size: (u32, u32),
}

impl RawCamera {
    /// The raw camera of a camera_info (its `distortion_model`, `D`, `K`, `R`, size).
    pub fn from_camera_info(info: &CameraInfo) -> Result<Self, RectifyError> {
        Ok(Self {
            k: info.k,
            distortion: Distortion::from_ros(&info.distortion_model, &info.d)?,
            r: info.r,
            size: (info.width, info.height),
        })
    }
}

/// Where each rectified pixel samples the raw image.
#[derive(Debug, Clone, PartialEq)]
pub struct RectifyMap {
    raw_size: (u32, u32),
    size: (u32, u32),
    model: DistortionModel,
    /// Per output pixel, row-major: the raw pixel `(x, y)` sampled, NaN where none.
    source: Vec<[f32; 2]>,
    /// Output pixels with a raw sample.
    covered: usize,
}

impl RectifyMap {
    /// The map from rectified images of `size` at `rectified`'s pinhole to `raw`'s images,
    /// rows in parallel.
    ///
    /// Errors: `K` is not a camera matrix, `R` is not a rotation.
    pub fn new(
        raw: &RawCamera,
        rectified: Pinhole,
        size: (u32, u32),
    ) -> Result<Self, RectifyError> {
        let k = &raw.k;
        let k_ok = k.iter().all(|v| v.is_finite())
            && k[0] > 0.0
            && k[4] > 0.0
            && k[3] == 0.0
            && k[6] == 0.0
            && k[7] == 0.0
            && k[8] == 1.0;
        if !k_ok {
            return Err(RectifyError::Intrinsics { k: *k });
        }
        let r = Matrix3::from_row_slice(&raw.r);
        let orthonormal = (r * r.transpose() - Matrix3::identity()).abs().max() < 1e-3;
        if !raw.r.iter().all(|v| v.is_finite()) || !orthonormal || !(r.determinant() > 0.0) {
            return Err(RectifyError::Rotation { r: raw.r });
        }
        let finite = [rectified.fx, rectified.fy, rectified.cx, rectified.cy]
            .iter()
            .all(|v| v.is_finite());
        if !(rectified.fx > 0.0 && rectified.fy > 0.0 && finite) {
            return Err(RectifyError::Projection {
                p: [
                    rectified.fx,
                    0.0,
                    rectified.cx,
                    0.0,
                    0.0,
                    rectified.fy,
                    rectified.cy,
                    0.0,
                    0.0,
                    0.0,
                    1.0,
                    0.0,
                ],
            });
        }
        let raw_from_rectified = r.transpose();
        let (w, h) = size;
        let (rw, rh) = (f64::from(raw.size.0), f64::from(raw.size.1));
        let distortion = &raw.distortion;
        let sample = |u: u32, v: u32| -> Option<[f32; 2]> {
            let ray = raw_from_rectified
                * Vector3::new(
                    (f64::from(u) - rectified.cx) / rectified.fx,
                    (f64::from(v) - rectified.cy) / rectified.fy,
                    1.0,
                );
            if !(ray.z > 0.0) {
                return None;
            }
            let [xd, yd] = distortion.distort([ray.x / ray.z, ray.y / ray.z]).ok()?;
            let x = k[0] * xd + k[1] * yd + k[2];
            let y = k[4] * yd + k[5];
            let inside = x >= -0.5 && x <= rw - 0.5 && y >= -0.5 && y <= rh - 0.5;
            inside.then_some([x as f32, y as f32])
        };
        let rows: Vec<Vec<[f32; 2]>> = (0..h)
            .into_par_iter()
            .map(|v| {
                (0..w)
                    .map(|u| sample(u, v).unwrap_or([f32::NAN; 2]))
                    .collect()
            })
            .collect();
        let source: Vec<[f32; 2]> = rows.into_iter().flatten().collect();
        let covered = source.iter().filter(|s| !s[0].is_nan()).count();
        Ok(Self {
            raw_size: raw.size,
            size,
            model: distortion.model(),
            source,
            covered,
        })
    }

    /// The map of a camera_info: rectified images of the camera_info's size at `P`'s pinhole.
    pub fn from_camera_info(info: &CameraInfo) -> Result<Self, RectifyError> {
        let raw = RawCamera::from_camera_info(info)?;
        Self::new(&raw, Pinhole::from_projection(&info.p)?, raw.size)
    }

    /// The rectified images' (width, height).
    pub fn size(&self) -> (u32, u32) {
        self.size
    }

    /// The raw images' (width, height).
    pub fn raw_size(&self) -> (u32, u32) {
        self.raw_size
    }

    /// The distortion model undone.
    pub fn model(&self) -> DistortionModel {
        self.model
    }

    /// The share of rectified pixels that see the raw image (the others are black).
    pub fn coverage(&self) -> f64 {
        self.covered as f64 / self.source.len().max(1) as f64
    }

    /// The raw pixel that rectified pixel `(u, v)` samples; `None` outside the raw image (or the
    /// map).
    pub fn source(&self, u: u32, v: u32) -> Option<[f64; 2]> {
        if u >= self.size.0 || v >= self.size.1 {
            return None;
        }
        let s = self.source[v as usize * self.size.0 as usize + u as usize];
        (!s[0].is_nan()).then(|| [f64::from(s[0]), f64::from(s[1])])
    }

    /// The rectified image of a raw image: each pixel bilinearly sampled at its map position
    /// (positions within half a pixel of the border take the edge pixels), black where the map
    /// has none; rows in parallel.
    ///
    /// Errors: `raw` is not of the map's raw size.
    pub fn apply(&self, raw: &RgbImage) -> Result<RgbImage, RectifyError> {
        if raw.dimensions() != self.raw_size {
            return Err(RectifyError::ImageSize {
                found: raw.dimensions(),
                expected: self.raw_size,
            });
        }
        let (w, h) = (self.size.0 as usize, self.size.1 as usize);
        let (rw, rh) = (self.raw_size.0 as usize, self.raw_size.1 as usize);
        let pixels = raw.as_raw();
        let mut out = vec![0u8; w * h * 3];
        if w > 0 {
            out.par_chunks_mut(w * 3)
                .zip(self.source.par_chunks(w))
                .for_each(|(row, sources)| {
                    for (px, s) in row.chunks_exact_mut(3).zip(sources) {
                        if s[0].is_nan() {
                            continue;
                        }
                        let x = s[0].clamp(0.0, (rw - 1) as f32);
                        let y = s[1].clamp(0.0, (rh - 1) as f32);
                        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
                        let (x1, y1) = ((x0 + 1).min(rw - 1), (y0 + 1).min(rh - 1));
                        let (ax, ay) = (x - x0 as f32, y - y0 as f32);
                        let at = |xx: usize, yy: usize| (yy * rw + xx) * 3;
                        let (i00, i10, i01, i11) = (at(x0, y0), at(x1, y0), at(x0, y1), at(x1, y1));
                        for c in 0..3 {
                            let top = f32::from(pixels[i00 + c]) * (1.0 - ax)
                                + f32::from(pixels[i10 + c]) * ax;
                            let bottom = f32::from(pixels[i01 + c]) * (1.0 - ax)
                                + f32::from(pixels[i11 + c]) * ax;
                            let value = top * (1.0 - ay) + bottom * ay;
                            px[c] = value.round().clamp(0.0, 255.0) as u8;
                        }
                    }
                });
        }
        // The buffer has exactly w * h * 3 bytes.
        RgbImage::from_raw(self.size.0, self.size.1, out).ok_or(RectifyError::ImageSize {
            found: raw.dimensions(),
            expected: self.raw_size,
        })
    }
}

/// The rectification of a stereo pair's raw streams: one map per camera.
#[derive(Debug, Clone, PartialEq)]
pub struct StereoRectification {
    /// The left camera's map.
    pub left: RectifyMap,
    /// The right camera's map.
    pub right: RectifyMap,
}

/// Whether a camera_info describes a raw stream: a non-zero coefficient in `D`.
pub fn is_raw(info: &CameraInfo) -> bool {
    info.d.iter().any(|&d| d != 0.0)
}

/// The maps of a stereo pair when either stream is raw (a side whose `D` is all zero is
/// still warped by its `K` and `R` to `P`), `None` when both are rectified.
///
/// Errors: an unknown distortion model or bad coefficients, a `K` or `R` that is not a camera
/// matrix or a rotation; each names the camera_info topic.
pub fn stereo_rectification(
    left: (&str, &CameraInfo),
    right: (&str, &CameraInfo),
) -> Result<Option<StereoRectification>, BagError> {
    if !is_raw(left.1) && !is_raw(right.1) {
        return Ok(None);
    }
    let map = |(topic, info): (&str, &CameraInfo)| {
        let error = |source| BagError::Rectify {
            topic: topic.to_string(),
            model: info.distortion_model.clone(),
            d: info.d.clone(),
            source: Box::new(source),
        };
        if is_raw(info) {
            RectifyMap::from_camera_info(info).map_err(error)
        } else {
            // No distortion: the model name does not matter.
            let raw = RawCamera {
                k: info.k,
                distortion: Distortion::new(DistortionModel::PlumbBob, &[])
                    .map_err(|e| error(e.into()))?,
                r: info.r,
                size: (info.width, info.height),
            };
            let pinhole = Pinhole::from_projection(&info.p).map_err(error)?;
            RectifyMap::new(&raw, pinhole, raw.size).map_err(error)
        }
    };
    let (l, r) = rayon::join(|| map(left), || map(right));
    Ok(Some(StereoRectification {
        left: l?,
        right: r?,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    const K: [f64; 9] = [100.0, 0.0, 40.0, 0.0, 110.0, 30.0, 0.0, 0.0, 1.0];
    const I: [f64; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

    fn raw(d: &[f64], r: [f64; 9]) -> Result<RawCamera, RectifyError> {
        Ok(RawCamera {
            k: K,
            distortion: Distortion::from_ros("plumb_bob", d)?,
            r,
            size: (80, 60),
        })
    }

    #[test]
    fn an_undistorted_camera_maps_by_its_intrinsics() -> Result<(), RectifyError> {
        // P's focal lengths are 0.8 of K's: (u, v) samples (cx + (u - cx') fx/fx', ...).
        let pinhole = Pinhole {
            fx: 80.0,
            fy: 88.0,
            cx: 39.5,
            cy: 29.5,
        };
        let map = RectifyMap::new(&raw(&[], I)?, pinhole, (80, 60))?;
        for (u, v) in [(39, 29), (20, 15), (60, 45), (50, 10)] {
            let s = map.source(u, v).ok_or(RectifyError::Rotation { r: I })?;
            assert_relative_eq!(s[0], 40.0 + (f64::from(u) - 39.5) * 1.25, epsilon = 1e-4);
            assert_relative_eq!(s[1], 30.0 + (f64::from(v) - 29.5) * 1.25, epsilon = 1e-4);
        }
        // The corners of the wider view fall outside the raw image.
        assert!(map.coverage() < 1.0 && map.coverage() > 0.5);
        Ok(())
    }

    #[test]
    fn the_rectification_rotation_is_undone() -> Result<(), RectifyError> {
        // R rotates the raw camera by 5 deg about y into the rectified one: the rectified axis
        // (0, 0, 1) is the raw ray R^T (0, 0, 1) = (sin 5°, 0, cos 5°) -> u = cx + fx tan 5°.
        let (s, c) = 5f64.to_radians().sin_cos();
        let r = [c, 0.0, -s, 0.0, 1.0, 0.0, s, 0.0, c];
        let pinhole = Pinhole {
            fx: 100.0,
            fy: 110.0,
            cx: 40.0,
            cy: 30.0,
        };
        let map = RectifyMap::new(&raw(&[], r)?, pinhole, (80, 60))?;
        let src = map.source(40, 30).ok_or(RectifyError::Rotation { r })?;
        assert_relative_eq!(
            src[0],
            40.0 + 100.0 * 5f64.to_radians().tan(),
            epsilon = 1e-4
        );
        assert_relative_eq!(src[1], 30.0, epsilon = 1e-4);
        Ok(())
    }

    #[test]
    fn bilinear_sampling_interpolates_and_blacks_out_the_rest() -> Result<(), RectifyError> {
        // A horizontal ramp 0, 2, 4, ... sampled half a pixel right reads odd values.
        let mut img = RgbImage::new(80, 60);
        for (x, _, p) in img.enumerate_pixels_mut() {
            let g = (2 * x) as u8;
            p.0 = [g, g, 255 - g];
        }
        let pinhole = Pinhole {
            fx: 100.0,
            fy: 110.0,
            cx: 39.5,
            cy: 30.0,
        };
        let map = RectifyMap::new(&raw(&[], I)?, pinhole, (80, 60))?;
        let out = map.apply(&img)?;
        assert_eq!(out.get_pixel(10, 5).0, [21, 21, 234]);
        // The last column samples x = 79.5: half a pixel outside, clamped to the edge.
        assert_eq!(out.get_pixel(79, 5).0, [158, 158, 97]);
        assert!(map.apply(&RgbImage::new(8, 6)).is_err());
        // A strong pincushion distortion pushes the corners out of the raw image: black.
        let map = RectifyMap::new(&raw(&[0.6, 0.0, 0.0, 0.0, 0.0], I)?, pinhole, (80, 60))?;
        let white = RgbImage::from_pixel(80, 60, image::Rgb([255, 255, 255]));
        let out = map.apply(&white)?;
        assert_eq!(out.get_pixel(0, 0).0, [0, 0, 0]);
        assert_eq!(out.get_pixel(40, 30).0, [255, 255, 255]);
        Ok(())
    }

    #[test]
    fn bad_camera_matrices_are_refused() -> Result<(), RectifyError> {
        let pinhole = Pinhole {
            fx: 100.0,
            fy: 110.0,
            cx: 40.0,
            cy: 30.0,
        };
        let mut cam = raw(&[0.1], I)?;
        cam.r = [0.0; 9];
        assert!(matches!(
            RectifyMap::new(&cam, pinhole, (80, 60)),
            Err(RectifyError::Rotation { .. })
        ));
        cam.r = I;
        cam.k = [0.0; 9];
        assert!(matches!(
            RectifyMap::new(&cam, pinhole, (80, 60)),
            Err(RectifyError::Intrinsics { .. })
        ));
        Ok(())
    }
}
