//! Keypoint-aware image transforms: resizing between the dataset's and the model's pixel grids,
//! and horizontal flip augmentation (monocular, and stereo with the cameras swapped).
//!
//! All keypoint maps follow the pixel-centre convention of `docs/geometry.md` (pixel centres at
//! integer coordinates, `(0, 0)` is the centre of the top-left pixel): a resize by `s = to / from`
//! maps `u' = (u + 0.5) * s - 0.5`, and a flip maps `u' = W - 1 - u`. These are affine maps of the
//! plane, so a point on an image line stays on the mapped line.

use adacrop_geometry::{GeometryError, Keypoint, KeypointTriple, Rig};
use image::RgbImage;
use image::imageops::{self, FilterType};
use thiserror::Error;

use crate::format::{FrameKeypoints, PoseRecord};

/// Why a transform could not be applied.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum TransformError {
    /// A size with a zero side.
    #[error("cannot resize {from:?} -> {to:?}: sizes must be non-zero")]
    ZeroSize {
        /// Source size `(w, h)`.
        from: (u32, u32),
        /// Target size `(w, h)`.
        to: (u32, u32),
    },
    /// The image is not the size the transform was built for.
    #[error("image is {found:?} but the transform expects {expected:?} (w, h)")]
    ImageSize {
        /// Size the transform expects `(w, h)`.
        expected: (u32, u32),
        /// Size found `(w, h)`.
        found: (u32, u32),
    },
    /// The two images of a stereo sample have different sizes.
    #[error("left image is {left:?} but right image is {right:?} (w, h)")]
    StereoSizeMismatch {
        /// Left size.
        left: (u32, u32),
        /// Right size.
        right: (u32, u32),
    },
    /// A stereo flip of a sample with a right image and left labels but no right labels: the new
    /// left image is the old right one, whose labels are unknown.
    #[error(
        "stereo flip needs right-camera labels when the left camera is labelled (flip monocularly instead)"
    )]
    FlipNeedsRightLabels,
}

/// The images, labels and IMU roll of one frame: what the transforms act on.
#[derive(Debug, Clone, PartialEq)]
pub struct StereoSample {
    /// The left (reference) camera's image.
    pub left: RgbImage,
    /// The right camera's image, for stereo.
    pub right: Option<RgbImage>,
    /// Labels in this sample's pixel coordinates.
    pub keypoints: Option<FrameKeypoints>,
    /// IMU roll, degrees, + = right side down.
    pub imu_roll_deg: Option<f64>,
}

impl StereoSample {
    /// `(width, height)` of the images; errors if left and right differ.
    pub fn size(&self) -> Result<(u32, u32), TransformError> {
        let left = self.left.dimensions();
        match &self.right {
            Some(r) if r.dimensions() != left => Err(TransformError::StereoSizeMismatch {
                left,
                right: r.dimensions(),
            }),
            _ => Ok(left),
        }
    }

    /// Mirror the left image and its labels; the right image and its labels are dropped. The IMU
    /// roll changes sign. This is the source-training augmentation of the paper (monocular).
    pub fn flipped_monocular(&self) -> StereoSample {
        let width = self.left.width();
        StereoSample {
            left: flip_image_horizontal(&self.left),
            right: None,
            keypoints: self.keypoints.map(|k| FrameKeypoints {
                left: flip_triple_horizontal(&k.left, width),
                right: None,
            }),
            imu_roll_deg: self.imu_roll_deg.map(|r| -r),
        }
    }

    /// Mirror a stereo pair: the mirrored right image becomes the new left image and the
    /// mirrored left image the new right one (so disparity stays positive), with the labels
    /// swapped and mirrored the same way; the IMU roll changes sign. Without a right image this
    /// is [`StereoSample::flipped_monocular`]. Applying it twice gives the sample back.
    ///
    /// Errors when the sample has a right image and left labels but no right labels.
    pub fn flipped_stereo(&self) -> Result<StereoSample, TransformError> {
        let Some(right) = &self.right else {
            return Ok(self.flipped_monocular());
        };
        let width = self.size()?.0;
        let keypoints = match self.keypoints {
            None => None,
            Some(FrameKeypoints { right: None, .. }) => {
                return Err(TransformError::FlipNeedsRightLabels);
            }
            Some(FrameKeypoints {
                left,
                right: Some(right_kp),
            }) => Some(FrameKeypoints {
                left: flip_triple_horizontal(&right_kp, width),
                right: Some(flip_triple_horizontal(&left, width)),
            }),
        };
        Ok(StereoSample {
            left: flip_image_horizontal(right),
            right: Some(flip_image_horizontal(&self.left)),
            keypoints,
            imu_roll_deg: self.imu_roll_deg.map(|r| -r),
        })
    }
}

/// Mirror a pixel position horizontally in an image `width` pixels wide: `u' = W - 1 - u`.
pub fn flip_point_horizontal(p: Keypoint, width: u32) -> Keypoint {
    [f64::from(width) - 1.0 - p[0], p[1]]
}

/// Mirror a keypoint triple horizontally: the vanishing point is mirrored, and the left and right
/// intercepts swap roles (the mirrored right intercept is the new left intercept).
pub fn flip_triple_horizontal(t: &KeypointTriple, width: u32) -> KeypointTriple {
    KeypointTriple {
        vanishing_point: flip_point_horizontal(t.vanishing_point, width),
        left_intercept: flip_point_horizontal(t.right_intercept, width),
        right_intercept: flip_point_horizontal(t.left_intercept, width),
    }
}

/// Mirror an image horizontally (pixel `u` goes to `W - 1 - u`).
pub fn flip_image_horizontal(image: &RgbImage) -> RgbImage {
    imageops::flip_horizontal(image)
}

/// The rig whose images are the mirrored images of `rig`: the principal point is mirrored,
/// `cx' = W - 1 - cx` (everything else is unchanged). With it, a monocularly flipped frame is
/// exactly the view of [`flip_pose_monocular`]'s pose.
pub fn flip_rig_horizontal(rig: &Rig) -> Rig {
    let mut out = *rig;
    out.camera.cx = f64::from(rig.camera.width) - 1.0 - rig.camera.cx;
    out
}

/// The pose seen in a monocularly mirrored left image: offset, heading and roll change sign,
/// pitch is kept. (A stereo flip makes the right camera the reference, whose centre is not at
/// the mount height when rolled, so it has no exact pose in this model.)
pub fn flip_pose_monocular(pose: &PoseRecord) -> PoseRecord {
    PoseRecord {
        lateral_offset_m: -pose.lateral_offset_m,
        heading_deg: -pose.heading_deg,
        pitch_deg: pose.pitch_deg,
        roll_deg: -pose.roll_deg,
    }
}

/// A resize between two pixel grids, e.g. from the dataset's `(W, H)` to the model input size.
/// Keypoints map with the pixel-centre-correct affine map `u' = (u + 0.5) * to.w / from.w - 0.5`
/// (and the same in v), matching the image resampling of [`Resize::resize_image`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Resize {
    /// Dataset (source) size `(w, h)`.
    pub from: (u32, u32),
    /// Model (target) size `(w, h)`.
    pub to: (u32, u32),
}

impl Resize {
    /// A resize between non-zero sizes.
    pub fn new(from: (u32, u32), to: (u32, u32)) -> Result<Self, TransformError> {
        if from.0 == 0 || from.1 == 0 || to.0 == 0 || to.1 == 0 {
            return Err(TransformError::ZeroSize { from, to });
        }
        Ok(Self { from, to })
    }

    /// The opposite resize, model to dataset.
    pub fn inverse(&self) -> Resize {
        Resize {
            from: self.to,
            to: self.from,
        }
    }

    /// `(sx, sy) = to / from`.
    pub fn scale(&self) -> (f64, f64) {
        (
            f64::from(self.to.0) / f64::from(self.from.0),
            f64::from(self.to.1) / f64::from(self.from.1),
        )
    }

    /// A dataset pixel position in model pixels.
    pub fn model_from_dataset(&self, p: Keypoint) -> Keypoint {
        let (sx, sy) = self.scale();
        [(p[0] + 0.5) * sx - 0.5, (p[1] + 0.5) * sy - 0.5]
    }

    /// A model pixel position in dataset pixels.
    pub fn dataset_from_model(&self, p: Keypoint) -> Keypoint {
        let (sx, sy) = self.scale();
        [(p[0] + 0.5) / sx - 0.5, (p[1] + 0.5) / sy - 0.5]
    }

    /// Every point of a triple, dataset to model. The intercepts stay on their row lines but,
    /// unless `sy = 1`, no longer on the bottom row: see [`slide_intercepts_to_row`].
    pub fn model_from_dataset_triple(&self, t: &KeypointTriple) -> KeypointTriple {
        KeypointTriple::from_array(t.to_array().map(|p| self.model_from_dataset(p)))
    }

    /// Every point of a triple, model to dataset.
    pub fn dataset_from_model_triple(&self, t: &KeypointTriple) -> KeypointTriple {
        KeypointTriple::from_array(t.to_array().map(|p| self.dataset_from_model(p)))
    }

    /// Both cameras' labels, dataset to model.
    pub fn model_from_dataset_keypoints(&self, k: &FrameKeypoints) -> FrameKeypoints {
        FrameKeypoints {
            left: self.model_from_dataset_triple(&k.left),
            right: k.right.map(|r| self.model_from_dataset_triple(&r)),
        }
    }

    /// Resample an image of size `from` to size `to`: bilinear (triangle filter), with the filter
    /// widened when shrinking so it is antialiased, sampled at pixel centres (consistent with
    /// [`Resize::model_from_dataset`]).
    pub fn resize_image(&self, image: &RgbImage) -> Result<RgbImage, TransformError> {
        Self::new(self.from, self.to)?;
        if image.dimensions() != self.from {
            return Err(TransformError::ImageSize {
                expected: self.from,
                found: image.dimensions(),
            });
        }
        if self.from == self.to {
            return Ok(image.clone());
        }
        Ok(imageops::resize(
            image,
            self.to.0,
            self.to.1,
            FilterType::Triangle,
        ))
    }

    /// Resize both images and map the labels (exact point map, see
    /// [`Resize::model_from_dataset_triple`]).
    pub fn apply(&self, sample: &StereoSample) -> Result<StereoSample, TransformError> {
        Ok(StereoSample {
            left: self.resize_image(&sample.left)?,
            right: sample
                .right
                .as_ref()
                .map(|r| self.resize_image(r))
                .transpose()?,
            keypoints: sample
                .keypoints
                .map(|k| self.model_from_dataset_keypoints(&k)),
            imu_roll_deg: sample.imu_roll_deg,
        })
    }

    /// The rig whose images are the resized images: size `to`, `fx' = fx * sx`, `fy' = fy * sy`,
    /// `cx' = (cx + 0.5) * sx - 0.5`, `cy' = (cy + 0.5) * sy - 0.5`; mount and field unchanged.
    pub fn rig(&self, rig: &Rig) -> Rig {
        let (sx, sy) = self.scale();
        let [cx, cy] = self.model_from_dataset([rig.camera.cx, rig.camera.cy]);
        let mut out = *rig;
        out.camera.width = self.to.0;
        out.camera.height = self.to.1;
        out.camera.fx = rig.camera.fx * sx;
        out.camera.fy = rig.camera.fy * sy;
        out.camera.cx = cx;
        out.camera.cy = cy;
        out
    }
}

/// Slide both intercepts along their row lines (vanishing point to intercept) to image row `v`,
/// e.g. the bottom row `H' - 1` of a resized image, where the geometry crate defines them.
pub fn slide_intercepts_to_row(
    t: &KeypointTriple,
    v: f64,
) -> Result<KeypointTriple, GeometryError> {
    use adacrop_geometry::projection::line_through_at_row;
    let left = line_through_at_row(t.vanishing_point, t.left_intercept, v, "left crop row")?;
    let right = line_through_at_row(t.vanishing_point, t.right_intercept, v, "right crop row")?;
    Ok(KeypointTriple {
        vanishing_point: t.vanishing_point,
        left_intercept: [left, v],
        right_intercept: [right, v],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use adacrop_geometry::Pose;
    use adacrop_geometry::projection::stereo_keypoints;
    use approx::assert_relative_eq;
    use image::Rgb;

    type TestResult = Result<(), Box<dyn std::error::Error>>;

    fn assert_triple_eq(a: &KeypointTriple, b: &KeypointTriple, eps: f64) {
        for (p, q) in a.to_array().iter().zip(b.to_array()) {
            assert_relative_eq!(p[0], q[0], epsilon = eps);
            assert_relative_eq!(p[1], q[1], epsilon = eps);
        }
    }

    fn poses() -> Vec<Pose> {
        let mut out = Vec::new();
        for &o in &[-0.2, 0.0, 0.13] {
            for &h in &[-12.0, 0.0, 7.0] {
                for &(p, r) in &[(0.0, 0.0), (2.5, -5.0), (-3.0, 4.0)] {
                    out.push(Pose::from_degrees(o, h, p, r));
                }
            }
        }
        out
    }

    /// A deterministic pseudo-random image (no two columns alike).
    fn noise_image(w: u32, h: u32, seed: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let k = (x.wrapping_mul(73_856_093)
                ^ y.wrapping_mul(19_349_663)
                ^ seed.wrapping_mul(83_492_791))
            .wrapping_mul(2_654_435_761);
            Rgb([(k >> 24) as u8, (k >> 16) as u8, (k >> 8) as u8])
        })
    }

    fn stereo_sample(rig: &Rig, pose: &Pose) -> Result<StereoSample, GeometryError> {
        let k = stereo_keypoints(rig, pose)?;
        let (w, h) = (rig.camera.width, rig.camera.height);
        Ok(StereoSample {
            left: noise_image(w, h, 1),
            right: Some(noise_image(w, h, 2)),
            keypoints: Some(FrameKeypoints {
                left: k.left,
                right: k.right,
            }),
            imu_roll_deg: Some(pose.roll.to_degrees()),
        })
    }

    #[test]
    fn resize_there_and_back_is_identity_on_keypoints() {
        for (from, to) in [
            ((320, 224), (224, 224)),
            ((320, 224), (640, 448)),
            ((16, 12), (7, 5)),
        ] {
            let r = Resize { from, to };
            for p in [[0.0, 0.0], [-91.7, 223.0], [415.2, -60.5], [159.5, 111.5]] {
                let back = r.dataset_from_model(r.model_from_dataset(p));
                assert_relative_eq!(back[0], p[0], epsilon = 1e-9);
                assert_relative_eq!(back[1], p[1], epsilon = 1e-9);
                let via_inverse = r.inverse().model_from_dataset(r.model_from_dataset(p));
                assert_relative_eq!(via_inverse[0], p[0], epsilon = 1e-9);
            }
        }
    }

    #[test]
    fn resize_maps_image_edges_to_image_edges() {
        // The outer pixel edges (-0.5 and W - 0.5) map to the outer edges of the new grid.
        let r = Resize {
            from: (320, 224),
            to: (80, 56),
        };
        assert_relative_eq!(r.model_from_dataset([-0.5, -0.5])[0], -0.5, epsilon = 1e-12);
        let far = r.model_from_dataset([319.5, 223.5]);
        assert_relative_eq!(far[0], 79.5, epsilon = 1e-12);
        assert_relative_eq!(far[1], 55.5, epsilon = 1e-12);
    }

    /// Mapping the labels with the resize and sliding the intercepts to the new bottom row gives
    /// exactly the geometry crate's labels for the resized rig.
    #[test]
    fn resized_labels_match_geometry_of_resized_rig() -> TestResult {
        let rig = Rig::default_rig();
        let r = Resize::new((320, 224), (224, 160))?;
        let small = r.rig(&rig);
        small.validate("resized rig")?;
        for pose in poses() {
            let big = stereo_keypoints(&rig, &pose)?;
            let expected = stereo_keypoints(&small, &pose)?;
            let mapped = slide_intercepts_to_row(&r.model_from_dataset_triple(&big.left), 159.0)?;
            assert_triple_eq(&mapped, &expected.left, 1e-6);
        }
        Ok(())
    }

    #[test]
    fn image_resize_samples_at_pixel_centres() -> TestResult {
        // A horizontal ramp I(u) = 10 + 20 u, upsampled 2x: the value at new pixel u' must be the
        // ramp at the mapped position u = dataset_from_model(u').
        let src = RgbImage::from_fn(8, 3, |x, _| Rgb([(10 + 20 * x) as u8; 3]));
        let r = Resize::new((8, 3), (16, 6))?;
        let big = r.resize_image(&src)?;
        assert_eq!(big.dimensions(), (16, 6));
        for u2 in 2..14u32 {
            let u = r.dataset_from_model([f64::from(u2), 0.0])[0];
            let expected = 10.0 + 20.0 * u;
            let got = f64::from(big.get_pixel(u2, 2)[0]);
            assert!(
                (got - expected).abs() <= 1.0,
                "u'={u2}: got {got}, expected {expected}"
            );
        }
        Ok(())
    }

    #[test]
    fn image_resize_there_and_back_keeps_smooth_images() -> TestResult {
        // A smooth image survives 2x up and back down within rounding.
        let src = RgbImage::from_fn(24, 16, |x, y| {
            let (fx, fy) = (f64::from(x) / 24.0, f64::from(y) / 16.0);
            let g = 128.0 + 60.0 * (3.0 * fx).sin() * (2.0 * fy).cos();
            Rgb([
                g as u8,
                (40.0 + 150.0 * fx) as u8,
                (200.0 - 120.0 * fy) as u8,
            ])
        });
        let up = Resize::new((24, 16), (48, 32))?;
        let back = up.inverse().resize_image(&up.resize_image(&src)?)?;
        // Compare away from the border, where the filters see clamped edge pixels.
        for y in 2..14 {
            for x in 2..22 {
                for c in 0..3 {
                    let d = i32::from(back.get_pixel(x, y)[c]) - i32::from(src.get_pixel(x, y)[c]);
                    assert!(d.abs() <= 3, "pixel ({x}, {y}) channel {c} changed by {d}");
                }
            }
        }
        Ok(())
    }

    #[test]
    fn image_shrink_is_antialiased() -> TestResult {
        // A one-pixel checkerboard shrunk 4x must average to mid grey, not alias to black/white.
        let src = RgbImage::from_fn(64, 32, |x, y| {
            Rgb([if (x + y) % 2 == 0 { 0 } else { 255 }; 3])
        });
        let small = Resize::new((64, 32), (16, 8))?.resize_image(&src)?;
        for p in small.pixels() {
            assert!(
                (i32::from(p[0]) - 128).abs() <= 12,
                "aliased value {}",
                p[0]
            );
        }
        let err = Resize::new((64, 32), (16, 8))?.resize_image(&RgbImage::new(3, 3));
        assert!(matches!(err, Err(TransformError::ImageSize { .. })));
        assert!(Resize::new((0, 3), (1, 1)).is_err());
        Ok(())
    }

    #[test]
    fn flip_twice_is_identity() -> TestResult {
        let rig = Rig::default_rig();
        for pose in poses() {
            let s = stereo_sample(&rig, &pose)?;
            let mono = s.flipped_monocular();
            assert!(mono.left != s.left && mono.right.is_none());
            let mono2 = mono.flipped_monocular();
            assert!(mono2.left == s.left, "image differs after two flips");
            let (k, k2) = (
                s.keypoints.ok_or("labels")?,
                mono2.keypoints.ok_or("labels")?,
            );
            assert_triple_eq(&k2.left, &k.left, 1e-12);
            assert_eq!(mono2.imu_roll_deg, s.imu_roll_deg);
            let twice = s.flipped_stereo()?.flipped_stereo()?;
            assert!(
                twice.left == s.left && twice.right == s.right,
                "images differ after two flips"
            );
            let k2 = twice.keypoints.ok_or("labels")?;
            assert_triple_eq(&k2.left, &k.left, 1e-12);
            assert_triple_eq(&k2.right.ok_or("right")?, &k.right.ok_or("right")?, 1e-12);
            assert_eq!(twice.imu_roll_deg, s.imu_roll_deg);
        }
        Ok(())
    }

    #[test]
    fn flipped_image_and_points_agree() -> TestResult {
        let image = noise_image(9, 4, 7);
        let flipped = flip_image_horizontal(&image);
        for (u, v) in [(0u32, 0u32), (3, 2), (8, 3)] {
            let p = flip_point_horizontal([f64::from(u), f64::from(v)], 9);
            assert_eq!(
                flipped.get_pixel(p[0] as u32, p[1] as u32),
                image.get_pixel(u, v)
            );
        }
        Ok(())
    }

    /// A monocular flip of the labels is exactly the geometry of the mirrored pose seen by the
    /// mirrored rig (left and right intercepts swap roles).
    #[test]
    fn monocular_flip_matches_mirrored_geometry() -> TestResult {
        let rig = Rig::default_rig();
        let mirrored_rig = flip_rig_horizontal(&rig);
        for pose in poses() {
            let k = stereo_keypoints(&rig, &pose)?;
            let flipped = flip_triple_horizontal(&k.left, rig.camera.width);
            let mirrored_pose = flip_pose_monocular(&PoseRecord::from_pose(&pose)).to_pose();
            let expected = stereo_keypoints(&mirrored_rig, &mirrored_pose)?;
            assert_triple_eq(&flipped, &expected.left, 1e-6);
        }
        Ok(())
    }

    /// After a stereo flip the new pair is still a rectified pair: identical vanishing points and
    /// positive disparity of each intercept on the same row.
    #[test]
    fn stereo_flip_keeps_pair_consistent() -> TestResult {
        let rig = Rig::default_rig();
        for pose in poses() {
            let s = stereo_sample(&rig, &pose)?;
            let f = s.flipped_stereo()?;
            assert!(f.left == flip_image_horizontal(s.right.as_ref().ok_or("right")?));
            let k = f.keypoints.ok_or("labels")?;
            let right = k.right.ok_or("right labels")?;
            assert_relative_eq!(
                k.left.vanishing_point[0],
                right.vanishing_point[0],
                epsilon = 1e-6
            );
            assert_relative_eq!(
                k.left.vanishing_point[1],
                right.vanishing_point[1],
                epsilon = 1e-6
            );
            for (l, r) in [
                (k.left.left_intercept, right.left_intercept),
                (k.left.right_intercept, right.right_intercept),
            ] {
                assert_relative_eq!(l[1], r[1], epsilon = 1e-9);
                assert!(l[0] - r[0] > 0.0, "disparity {} not positive", l[0] - r[0]);
            }
            assert_eq!(f.imu_roll_deg, s.imu_roll_deg.map(|r| -r));
        }
        Ok(())
    }

    #[test]
    fn stereo_flip_refuses_to_invent_right_labels() -> TestResult {
        let rig = Rig::default_rig();
        let mut s = stereo_sample(&rig, &Pose::default())?;
        if let Some(k) = s.keypoints.as_mut() {
            k.right = None;
        }
        assert!(matches!(
            s.flipped_stereo(),
            Err(TransformError::FlipNeedsRightLabels)
        ));
        s.keypoints = None;
        assert!(s.flipped_stereo()?.keypoints.is_none());
        Ok(())
    }
}
