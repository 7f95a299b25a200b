//! The bounded ring buffer of recent stereo pairs that the background adaptation trains on,
//! and the published model the predictor reads.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex, OnceLock, PoisonError, RwLock};

use adacrop_data::Dataset;
use adacrop_model::decoder::KeypointDecoder;
use adacrop_train::adapt::{PreparedTarget, TargetPair};
use adacrop_train::features::FeatureTable;
use adacrop_train::model::TrainedModel;
use image::RgbImage;

use crate::error::FollowError;

/// Features of a pair the predictor did not compute: the right image, and both mirrored.
#[derive(Debug)]
pub struct ExtraFeatures {
    /// The right image's token grid (`None`: monocular).
    pub right: Option<Arc<[f32]>>,
    /// The mirrored left image's.
    pub left_flipped: Arc<[f32]>,
    /// The mirrored right image's.
    pub right_flipped: Option<Arc<[f32]>>,
}

/// Computes a pair's [`ExtraFeatures`] from its left and (optional) right image.
pub type EncodeExtra<'a> =
    dyn FnMut(&RgbImage, Option<&RgbImage>) -> Result<ExtraFeatures, FollowError> + 'a;

/// One stereo pair of the drive, as it entered the buffer.
#[derive(Debug)]
pub struct BufferedPair {
    /// Position in the replay.
    pub seq: usize,
    /// Frame index in the dataset.
    pub frame: usize,
    /// IMU roll, degrees (`None`: no IMU sample).
    pub roll_deg: Option<f64>,
    /// The left image's token grid, as the predictor computed it.
    pub left_features: Arc<[f32]>,
    /// The images, until the background worker has encoded the rest ([`ExtraFeatures`]).
    images: Mutex<Option<(RgbImage, Option<RgbImage>)>>,
    extra: OnceLock<ExtraFeatures>,
}

impl BufferedPair {
    /// A pair entering the buffer.
    pub fn new(
        seq: usize,
        frame: usize,
        roll_deg: Option<f64>,
        left_features: Arc<[f32]>,
        left: RgbImage,
        right: Option<RgbImage>,
    ) -> Self {
        Self {
            seq,
            frame,
            roll_deg,
            left_features,
            images: Mutex::new(Some((left, right))),
            extra: OnceLock::new(),
        }
    }

    /// The other features, computed by `encode(left, right)` the first time they are asked
    /// for (the images are released then).
    pub fn extra(&self, encode: &mut EncodeExtra<'_>) -> Result<&ExtraFeatures, FollowError> {
        if let Some(e) = self.extra.get() {
            return Ok(e);
        }
        let mut images = self.images.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(e) = self.extra.get() {
            return Ok(e);
        }
        let Some((left, right)) = images.as_ref() else {
            return Err(FollowError::Thread("buffer"));
        };
        let extra = encode(left, right.as_ref())?;
        *images = None;
        Ok(self.extra.get_or_init(|| extra))
    }

    /// Whether it has a right image.
    pub fn stereo(&self) -> bool {
        match self.extra.get() {
            Some(e) => e.right.is_some(),
            None => self
                .images
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .as_ref()
                .is_some_and(|(_, r)| r.is_some()),
        }
    }
}

/// The last `capacity` pairs that entered, oldest first.
#[derive(Debug)]
pub struct RingBuffer {
    capacity: usize,
    pairs: VecDeque<Arc<BufferedPair>>,
    admitted: usize,
}

impl RingBuffer {
    /// An empty buffer of `capacity` pairs (at least 1).
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity: capacity.max(1),
            pairs: VecDeque::with_capacity(capacity.max(1)),
            admitted: 0,
        }
    }

    /// Add a pair, dropping the oldest when full.
    pub fn push(&mut self, pair: Arc<BufferedPair>) {
        if self.pairs.len() == self.capacity {
            self.pairs.pop_front();
        }
        self.pairs.push_back(pair);
        self.admitted += 1;
    }

    /// Pairs held now.
    pub fn len(&self) -> usize {
        self.pairs.len()
    }

    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.pairs.is_empty()
    }

    /// The most it holds.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Pairs that ever entered.
    pub fn admitted(&self) -> usize {
        self.admitted
    }

    /// The pairs held, oldest first (shared, not copied).
    pub fn snapshot(&self) -> Vec<Arc<BufferedPair>> {
        self.pairs.iter().cloned().collect()
    }
}

/// A snapshot of the buffer as an adaptation target: the pairs' features (plain and
/// mirrored, left then right per pair), their IMU roll (0 when unknown), no labels.
pub fn prepared_target(
    pairs: &[Arc<BufferedPair>],
    dataset: &Dataset,
    dim: usize,
    grid: (usize, usize),
    encode: &mut EncodeExtra<'_>,
) -> Result<PreparedTarget, FollowError> {
    let mut rows = HashMap::with_capacity(4 * pairs.len());
    let mut target_pairs = Vec::with_capacity(pairs.len());
    let mut next = 0usize;
    for p in pairs {
        let extra = p.extra(encode)?;
        let left = next;
        rows.insert((left, false), p.left_features.clone());
        rows.insert((left, true), extra.left_flipped.clone());
        next += 1;
        let right = match (&extra.right, &extra.right_flipped) {
            (Some(plain), Some(flipped)) => {
                rows.insert((next, false), plain.clone());
                rows.insert((next, true), flipped.clone());
                next += 1;
                Some(next - 1)
            }
            _ => None,
        };
        target_pairs.push(TargetPair {
            frame: p.frame,
            left,
            right,
            roll: p.roll_deg.unwrap_or(0.0).to_radians(),
        });
    }
    let stereo = target_pairs.iter().any(|p| p.right.is_some());
    Ok(PreparedTarget {
        dataset: dataset.clone(),
        pairs: target_pairs,
        table: FeatureTable::from_rows(dim, grid, rows)?,
        truth: vec![None; next],
        stereo,
    })
}

/// A model as the predictor uses it.
#[derive(Debug)]
pub struct Published {
    /// 0 for the source model, then 1, 2, ... per swap.
    pub version: usize,
    /// The step of the job that produced it (`source` for the source model).
    pub step: String,
    /// The model (decoder on the training device).
    pub model: TrainedModel,
    /// Its decoder in inference mode.
    pub inference: KeypointDecoder,
}

impl Published {
    /// Publish `model` as `version`.
    pub fn new(version: usize, step: impl Into<String>, model: TrainedModel) -> Self {
        use burn::module::Module;
        let inference = model.decoder.valid();
        Self {
            version,
            step: step.into(),
            model,
            inference,
        }
    }
}

/// The current model: the predictor takes a reference for each frame, the worker replaces it
/// in one pointer swap, so prediction never waits for training.
#[derive(Debug)]
pub struct ModelSlot(RwLock<Arc<Published>>);

impl ModelSlot {
    /// A slot holding `first`.
    pub fn new(first: Published) -> Self {
        Self(RwLock::new(Arc::new(first)))
    }

    /// The current model.
    pub fn current(&self) -> Arc<Published> {
        self.0
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    /// Replace the current model.
    pub fn publish(&self, next: Published) {
        *self.0.write().unwrap_or_else(PoisonError::into_inner) = Arc::new(next);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair(seq: usize) -> Arc<BufferedPair> {
        Arc::new(BufferedPair::new(
            seq,
            seq,
            None,
            Arc::from(vec![seq as f32]),
            RgbImage::new(1, 1),
            None,
        ))
    }

    #[test]
    fn the_buffer_keeps_the_last_pairs_and_counts_every_one() {
        let mut b = RingBuffer::new(3);
        for i in 0..10 {
            b.push(pair(i));
            assert!(b.len() <= 3);
        }
        assert_eq!(b.admitted(), 10);
        let seqs: Vec<usize> = b.snapshot().iter().map(|p| p.seq).collect();
        assert_eq!(seqs, vec![7, 8, 9]);
    }

    #[test]
    fn extra_features_are_computed_once_and_release_the_images() {
        let p = pair(0);
        let mut calls = 0;
        let mut encode = |_: &RgbImage, _: Option<&RgbImage>| {
            calls += 1;
            Ok(ExtraFeatures {
                right: None,
                left_flipped: Arc::from(vec![1.0]),
                right_flipped: None,
            })
        };
        for _ in 0..3 {
            let e = p.extra(&mut encode).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(&e.left_flipped[..], &[1.0]);
        }
        assert_eq!(calls, 1);
        assert!(p.images.lock().map(|i| i.is_none()).unwrap_or(false));
    }
}
