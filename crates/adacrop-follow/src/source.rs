//! The drive to follow: a dataset folder whose frames carry `stamp_ns` (as `adacrop synth
//! --sequence` and `adacrop import rosbag` write them), replayed in stamp order whatever their
//! split.

use std::path::{Path, PathBuf};

use adacrop_data::Dataset;

use crate::error::FollowError;

/// A recorded drive.
#[derive(Debug, Clone)]
pub struct Drive {
    /// The dataset folder.
    pub dir: PathBuf,
    /// The dataset (its rig gives the prior and the navigation).
    pub dataset: Dataset,
    /// Frame indices in replay order (strictly increasing stamps).
    pub order: Vec<usize>,
}

impl Drive {
    /// Load the dataset at `dir` and order its frames by stamp. Every frame needs a
    /// `stamp_ns`, and no two frames may share one.
    pub fn open(dir: &Path) -> Result<Self, FollowError> {
        let dataset = Dataset::load(dir)?;
        let drive_error = |what: String| FollowError::Drive {
            path: dir.to_path_buf(),
            what,
        };
        if dataset.frames.is_empty() {
            return Err(drive_error("has no frame".into()));
        }
        if let Some(f) = dataset.frames.iter().find(|f| f.stamp_ns.is_none()) {
            return Err(drive_error(format!(
                "frame {:?} has no stamp_ns; follow replays stamped drives (adacrop synth \
                 --sequence, adacrop import rosbag)",
                f.id
            )));
        }
        let mut order: Vec<usize> = (0..dataset.frames.len()).collect();
        order.sort_by_key(|&i| (dataset.frames[i].stamp_ns, i));
        for w in order.windows(2) {
            let (a, b) = (&dataset.frames[w[0]], &dataset.frames[w[1]]);
            if a.stamp_ns == b.stamp_ns {
                return Err(drive_error(format!(
                    "frames {:?} and {:?} share the stamp {} ns",
                    a.id,
                    b.id,
                    a.stamp_ns.unwrap_or_default()
                )));
            }
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            dataset,
            order,
        })
    }

    /// Stamp of the `seq`-th frame of the replay, ns.
    pub fn stamp_ns(&self, seq: usize) -> i64 {
        self.dataset.frames[self.order[seq]]
            .stamp_ns
            .unwrap_or_default()
    }

    /// Seconds from the first frame to the `seq`-th.
    pub fn seconds(&self, seq: usize) -> f64 {
        (self.stamp_ns(seq) - self.stamp_ns(0)) as f64 * 1e-9
    }

    /// Frames in the drive.
    pub fn len(&self) -> usize {
        self.order.len()
    }

    /// Whether the drive has no frame (never: [`Drive::open`] refuses it).
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }

    /// Whether the drive is stereo: a stereo rig and right images.
    pub fn stereo(&self) -> bool {
        self.dataset.rig.camera.is_stereo() && self.dataset.frames.iter().any(|f| f.right.is_some())
    }
}
