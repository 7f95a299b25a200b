//! `adacrop follow`: online adaptation while the robot drives (the "online" of AdaCropFollow).
//!
//! The robot keeps following rows with the model it has while it adapts from what its stereo
//! camera and IMU see:
//!
//! - a reader replays the drive ([`source::Drive`]: stamped frames, in order; paced by their
//!   stamps with `realtime`, dropping and counting frames when prediction falls behind);
//! - the predictor predicts every frame with the current model ([`buffer::ModelSlot`]) and
//!   writes `predictions.jsonl` ([`report::PredictionLine`]) as it goes;
//! - one frame in `buffer.every_frames` enters a bounded ring buffer of recent pairs
//!   ([`buffer::RingBuffer`]) with its IMU roll;
//! - a background worker ([`worker::Worker`]) runs the paper's two stages on the buffer as
//!   pairs arrive — AdaBN, the stage-1 gate and stage 1 once `schedule.stage1_at_pairs` have
//!   entered, then a stage-2 iteration every `schedule.stage2_every_pairs` — each as an
//!   `adapt` run with the current model as its source, so every step is judged against its
//!   predecessor by the label-free evidence as offline;
//! - a candidate replaces the current model only when the swap rule (`swap`, the keep rule of
//!   `adapt`) keeps it on the recent buffer: no veto signal of any keypoint worse, one better.
//!   The swap is one pointer store; prediction never waits for training; a NaN or a worse fit
//!   never reaches the predictor. `checkpoint/` holds the source model at the start and every
//!   published model after; the source checkpoint is only read.
//!
//! With `deterministic`, the jobs run in the predictor's thread as soon as they are due and no
//! time is written, so a drive and a seed give the same `predictions.jsonl`, swaps and
//! checkpoint bytes on one CPU.

pub mod buffer;
pub mod config;
pub mod error;
pub mod report;
mod run;
pub mod source;
pub mod worker;

pub use config::FollowConfig;
pub use error::FollowError;
pub use report::{FollowReport, PredictionLine};
pub use run::{FollowOptions, FollowRun, follow};
