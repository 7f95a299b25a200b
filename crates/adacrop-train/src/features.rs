//! Frozen-encoder features of the images a run trains or evaluates on: which images of a split
//! are samples ([`ImageRef`]), and a [`FeatureTable`] that holds each image's token grid, plain
//! and horizontally flipped, so epochs never re-run the encoder.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use adacrop_data::{Dataset, Frame, Progress, Side, Split};
use adacrop_geometry::KeypointTriple;
use adacrop_model::cache::{FeatureCache, FeatureKey, ensure_dataset_features};
use adacrop_model::encoder::{Encoder, PATCH};
use adacrop_model::preprocess::preprocess_items;
use burn::tensor::{Device, Tensor, TensorData};
use image::RgbImage;

use crate::config::ImageSelection;
use crate::error::TrainError;

/// One image of a dataset used as a monocular sample.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageRef {
    /// Frame index in `dataset.frames`.
    pub frame: usize,
    /// Left or right image.
    pub side: Side,
    /// Its path relative to the dataset folder.
    pub path: String,
    /// Its labels in dataset pixels (`None` when unlabelled).
    pub keypoints: Option<KeypointTriple>,
}

/// The images of `split`: left images, plus right images when `selection` asks for them and the
/// frame has one. With `labelled_only`, images without labels are skipped.
pub fn split_images(
    dataset: &Dataset,
    split: Split,
    selection: ImageSelection,
    labelled_only: bool,
) -> Vec<ImageRef> {
    let mut out = Vec::new();
    for (index, frame) in dataset.split_frames(split) {
        let left_kp = frame.keypoints.map(|k| k.left);
        if !labelled_only || left_kp.is_some() {
            out.push(ImageRef {
                frame: index,
                side: Side::Left,
                path: frame.left.clone(),
                keypoints: left_kp,
            });
        }
        if selection == ImageSelection::LeftAndRight
            && let Some(right) = &frame.right
        {
            let right_kp = frame.keypoints.and_then(|k| k.right);
            if !labelled_only || right_kp.is_some() {
                out.push(ImageRef {
                    frame: index,
                    side: Side::Right,
                    path: right.clone(),
                    keypoints: right_kp,
                });
            }
        }
    }
    out
}

/// Token grids of a list of images, plain and (optionally) flipped: kept in memory
/// ([`FeatureTable::encode`], for loose images) or streamed from the dataset's feature cache
/// ([`FeatureTable::from_cache`]), filling missing entries first.
pub struct FeatureTable {
    dim: usize,
    grid: (usize, usize),
    store: Store,
}

enum Store {
    /// Shared rows: a table built from features held elsewhere copies none.
    Memory(HashMap<(usize, bool), Arc<[f32]>>),
    Cache {
        /// Boxed: a cache handle is far larger than the in-memory variant.
        cache: Box<FeatureCache>,
        /// Per image: its content hash.
        hashes: Vec<String>,
    },
}

impl FeatureTable {
    /// Feature width D.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Token grid `(h, w)`.
    pub fn grid(&self) -> (usize, usize) {
        self.grid
    }

    /// Encode `images` (plain, and flipped too when `with_flips`) with `encoder`, `batch` images
    /// per encoder call. Image `i` of the list is addressed as `i` in [`FeatureTable::batch`].
    pub fn encode(
        encoder: &dyn Encoder,
        images: &[&RgbImage],
        with_flips: bool,
        batch: usize,
        device: &Device,
        progress: &dyn Progress,
    ) -> Result<Self, TrainError> {
        let (ih, iw) = encoder.input_size();
        let grid = (ih / PATCH, iw / PATCH);
        let dim = encoder.dim();
        let per = dim * grid.0 * grid.1;
        let mut items: Vec<(usize, bool)> = (0..images.len()).map(|i| (i, false)).collect();
        if with_flips {
            items.extend((0..images.len()).map(|i| (i, true)));
        }
        progress.start(items.len() as u64, "encoding");
        let mut rows = HashMap::with_capacity(items.len());
        for chunk in items.chunks(batch.max(1)) {
            let inputs: Vec<(&RgbImage, bool)> =
                chunk.iter().map(|&(i, f)| (images[i], f)).collect();
            let x = preprocess_items(&inputs, (ih, iw), device)?;
            let values = encoder.encode(x)?.into_data().try_into_vec_as::<f32>()?;
            if values.len() != per * chunk.len() {
                return Err(TrainError::EncoderOutput {
                    got: values.len(),
                    images: chunk.len(),
                    per_image: per,
                });
            }
            for (item, row) in chunk.iter().zip(values.chunks(per)) {
                rows.insert(*item, Arc::from(row));
            }
            progress.inc(chunk.len() as u64);
        }
        progress.finish();
        Ok(Self {
            dim,
            grid,
            store: Store::Memory(rows),
        })
    }

    /// A table of features already computed: `rows[(i, flipped)]` is image `i`'s token grid
    /// (`dim * grid.0 * grid.1` values, channel-major as the encoders write them).
    ///
    /// # Errors
    /// [`TrainError::EncoderOutput`] when a row has another length.
    pub fn from_rows(
        dim: usize,
        grid: (usize, usize),
        rows: HashMap<(usize, bool), Arc<[f32]>>,
    ) -> Result<Self, TrainError> {
        let per = dim * grid.0 * grid.1;
        if let Some(bad) = rows.values().find(|r| r.len() != per) {
            return Err(TrainError::EncoderOutput {
                got: bad.len(),
                images: 1,
                per_image: per,
            });
        }
        Ok(Self {
            dim,
            grid,
            store: Store::Memory(rows),
        })
    }

    /// Features of the dataset images `refs` from the dataset's feature cache
    /// (`<data>/.adacrop-cache`), computing the missing ones (and their mirror images when
    /// `with_flips`) first. Image `i` of `refs` is addressed as `i` in [`FeatureTable::batch`].
    pub fn from_cache(
        data_dir: &Path,
        dataset: &Dataset,
        refs: &[ImageRef],
        encoder: &dyn Encoder,
        with_flips: bool,
        progress: &dyn Progress,
    ) -> Result<Self, TrainError> {
        let (ih, iw) = encoder.input_size();
        let grid = (ih / PATCH, iw / PATCH);
        // Only the images `refs` names: a frame whose right image is not used is passed without it.
        let mut frames: Vec<Frame> = Vec::new();
        let mut position: HashMap<usize, usize> = HashMap::new();
        for r in refs {
            let slot = *position.entry(r.frame).or_insert_with(|| {
                let mut f = dataset.frames[r.frame].clone();
                f.right = None;
                frames.push(f);
                frames.len() - 1
            });
            if r.side == Side::Right {
                frames[slot].right = dataset.frames[r.frame].right.clone();
            }
        }
        let features = ensure_dataset_features(data_dir, &frames, encoder, with_flips, progress)?;
        let hashes = refs
            .iter()
            .map(|r| {
                let id = &dataset.frames[r.frame].id;
                features
                    .key(id, r.side == Side::Right, false)
                    .map(|k| k.content_hash)
                    .ok_or_else(|| TrainError::UnhashedImage {
                        frame: id.clone(),
                        side: r.side,
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            dim: encoder.dim(),
            grid,
            store: Store::Cache {
                cache: Box::new(features.cache),
                hashes,
            },
        })
    }

    /// Features of `items` (`(image index, flipped)`) as a batch.
    ///
    /// # Shapes
    /// - returns: `[items.len(), D, h, w]`
    pub fn batch(&self, items: &[(usize, bool)], device: &Device) -> Result<Tensor<4>, TrainError> {
        let shape = [items.len(), self.dim, self.grid.0, self.grid.1];
        match &self.store {
            Store::Memory(rows) => {
                let per = self.dim * self.grid.0 * self.grid.1;
                let mut data = Vec::with_capacity(per * items.len());
                for item in items {
                    let row = rows.get(item).ok_or(TrainError::MissingFeatures {
                        image: item.0,
                        flipped: item.1,
                    })?;
                    data.extend_from_slice(row);
                }
                Ok(Tensor::from_data(TensorData::new(data, shape), device))
            }
            Store::Cache { cache, hashes } => {
                let keys = items
                    .iter()
                    .map(|&(i, flipped)| {
                        hashes
                            .get(i)
                            .map(|h| FeatureKey {
                                content_hash: h.clone(),
                                flipped,
                            })
                            .ok_or(TrainError::MissingFeatures { image: i, flipped })
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                let batch = cache.read_batch(&keys, device)?;
                if batch.dims() != shape {
                    return Err(TrainError::FeatureShape {
                        found: batch.dims(),
                        expected: shape,
                    });
                }
                Ok(batch)
            }
        }
    }
}

/// Decode the images `refs` point to (in parallel, in order).
pub fn load_images(
    dataset: &Dataset,
    dir: &Path,
    refs: &[ImageRef],
    progress: &dyn Progress,
) -> Result<Vec<RgbImage>, TrainError> {
    let mut frames: Vec<usize> = refs.iter().map(|r| r.frame).collect();
    frames.sort_unstable();
    frames.dedup();
    let loaded = dataset.load_frames(dir, &frames, progress)?;
    let by_index: HashMap<usize, &adacrop_data::LoadedFrame> =
        loaded.iter().map(|f| (f.index, f)).collect();
    refs.iter()
        .map(|r| {
            let frame = by_index
                .get(&r.frame)
                .ok_or(TrainError::FrameNotLoaded { frame: r.frame })?;
            match r.side {
                Side::Left => Ok(frame.left.clone()),
                Side::Right => frame
                    .right
                    .clone()
                    .ok_or(TrainError::NoRightImage { frame: r.frame }),
            }
        })
        .collect()
}
