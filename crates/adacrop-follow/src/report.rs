//! What a follow run writes: one [`PredictionLine`] per frame in `predictions.jsonl`, and
//! `report.json` ([`FollowReport`]).

use adacrop_geometry::KeypointTriple;
use adacrop_train::adapt::{Evidence, GateDecision, LabelCounts};
use adacrop_train::metrics::Percentiles;
use serde::{Deserialize, Serialize};

use crate::config::FollowConfig;

/// `report.json`'s format tag.
pub const FOLLOW_REPORT_FORMAT: &str = "adacrop-follow-report/1";

/// Length of the accuracy windows over the drive, seconds.
pub const WINDOW_S: f64 = 10.0;

/// One line of `predictions.jsonl`: a frame's prediction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictionLine {
    /// Frame id.
    pub id: String,
    /// The left image's stamp, ns.
    pub stamp_ns: i64,
    /// Predicted keypoints in the left image's pixels.
    pub keypoints: KeypointTriple,
    /// Heatmap peak per keypoint (VP, left, right).
    pub confidence: [f64; 3],
    /// Heading, degrees (+ = yawed right); `null` when the geometry is degenerate.
    pub heading_deg: Option<f64>,
    /// Lateral offset from the corridor centre, metres (+ = right).
    pub lateral_offset_m: Option<f64>,
    /// Version of the model that predicted it (0: the source model).
    pub model_version: usize,
    /// Encoder + decoder + codec and geometry, ms (`null` with `--deterministic`, so that a
    /// seed gives the same bytes).
    pub latency_ms: Option<f64>,
    /// Whether a background adaptation job was running when the frame was predicted.
    pub adapting: bool,
    /// L1 error per keypoint against the frame's label, px (`null` when unlabelled).
    pub l1_px: Option<[f64; 3]>,
}

/// Latency percentiles of a set of frames, ms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatencyPart {
    /// Frames measured.
    pub frames: usize,
    /// p50 / p99 / max, ms.
    pub total_ms: Percentiles,
}

/// Per-frame latency (encoder + decoder + codec and geometry), with and without a background
/// job running (`null` where no frame was measured; empty with `--deterministic`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatencyReport {
    /// Every predicted frame after the first (warm-up).
    pub all: Option<LatencyPart>,
    /// Frames predicted while no adaptation job ran.
    pub idle: Option<LatencyPart>,
    /// Frames predicted while an adaptation job ran.
    pub training: Option<LatencyPart>,
}

/// One background adaptation job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobReport {
    /// 1, 2, ...
    pub index: usize,
    /// `stage 1` or `stage 2 iteration K`.
    pub kind: String,
    /// Pairs that had entered the buffer when it became due.
    pub due_at_pairs: usize,
    /// Frame (position in the replay) being predicted when it started.
    pub started_at_frame: usize,
    /// Frame being predicted when it finished.
    pub finished_at_frame: usize,
    /// Pairs it trained on (the buffer of its time).
    pub pairs: usize,
    /// Wall time, seconds (0 with `--deterministic`).
    pub seconds: f64,
    /// Its `adapt` run folder (report.json, config.json), relative to the follow run folder.
    pub folder: String,
    /// The stage-1 gate's decision (the stage-1 job).
    pub gate: Option<GateDecision>,
    /// Whether stage 1 ran, or why not (the stage-1 job).
    pub stage1: Option<String>,
    /// Pseudo-labels of its iteration (stage-2 jobs).
    pub labels: Option<LabelCounts>,
    /// Which of its steps its own keep rule kept (`before`: none, the model it started from).
    pub kept_step: Option<String>,
    /// The swap rule's verdict on the recent buffer (`null` when it kept nothing or failed).
    pub swap_verdict: Option<String>,
    /// Whether its model replaced the current one.
    pub swapped: bool,
    /// Why it failed, when it did (prediction went on with the current model).
    pub error: Option<String>,
    /// The notes of its `adapt` run (AdaBN and stage 1 kept or undone, and why; pseudo-labels
    /// rejected by reason).
    pub notes: Vec<String>,
}

/// One model swap.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SwapRecord {
    /// The frame (position in the replay) whose prediction first used the new model's
    /// predecessor no more: the next frame predicted uses `version`.
    pub frame: usize,
    /// Seconds into the drive of that frame.
    pub at_s: f64,
    /// The new model's version.
    pub version: usize,
    /// The job that produced it.
    pub job: usize,
    /// Its step (`stage 1`, `iteration 1`, ...).
    pub step: String,
    /// The current model's evidence on the recent buffer.
    pub before: Evidence,
    /// The candidate's.
    pub after: Evidence,
    /// The scores compared (VP, left, right; px).
    pub score_before: [f64; 3],
    /// See `score_before`.
    pub score_after: [f64; 3],
    /// The verdict.
    pub why: String,
}

/// Mean L1 per keypoint over one window of the drive (labelled frames only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WindowL1 {
    /// Start, seconds into the drive.
    pub start_s: f64,
    /// End, seconds.
    pub end_s: f64,
    /// Frames predicted in it.
    pub frames: usize,
    /// Labelled frames among them.
    pub labelled: usize,
    /// Mean L1 (VP, left, right), px; `null` without labelled frames.
    pub mean_l1_px: Option<[f64; 3]>,
    /// Model versions that predicted in it.
    pub versions: Vec<usize>,
}

/// The ring buffer over the run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BufferReport {
    /// Capacity, pairs.
    pub capacity: usize,
    /// Pairs that entered.
    pub admitted: usize,
    /// Pairs that entered without an IMU roll (0 assumed).
    pub without_roll: usize,
    /// Pairs that entered without a right image.
    pub monocular: usize,
}

/// `report.json` of a follow run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FollowReport {
    /// [`FOLLOW_REPORT_FORMAT`].
    pub format: String,
    /// The source checkpoint (only read).
    pub checkpoint: String,
    /// The drive.
    pub source: String,
    /// The resolved config.
    pub config: FollowConfig,
    /// Whether the background adaptation ran (`--no-adapt`: false).
    pub adapt: bool,
    /// `--realtime`: frames replayed at their stamps, dropped when prediction fell behind.
    pub realtime: bool,
    /// `--deterministic`: jobs run in the predictor's thread at fixed frame counts.
    pub deterministic: bool,
    /// Whether the run was interrupted (Ctrl-C) before the end of the drive.
    pub interrupted: bool,
    /// Frames in the drive.
    pub frames: usize,
    /// Frames predicted.
    pub predicted: usize,
    /// Frames dropped because prediction was behind (`--realtime`).
    pub dropped: usize,
    /// Latency.
    pub latency: LatencyReport,
    /// The ring buffer.
    pub buffer: BufferReport,
    /// Background jobs, in order.
    pub jobs: Vec<JobReport>,
    /// Model swaps, in order.
    pub swaps: Vec<SwapRecord>,
    /// Mean L1 per keypoint in windows of [`WINDOW_S`] over the drive.
    pub windows: Vec<WindowL1>,
    /// The model `checkpoint/` holds at the end: its version and step.
    pub final_version: usize,
    /// See `final_version`.
    pub final_step: String,
    /// Peak resident memory of the process, MB (`null` where the OS does not say).
    pub peak_rss_mb: Option<f64>,
    /// Wall time, seconds.
    pub seconds: f64,
    /// What the run noticed (monocular drive, frames without IMU roll, jobs not run).
    pub notes: Vec<String>,
}

/// Windows of [`WINDOW_S`] from `(seconds into the drive, l1, version)` per predicted frame.
pub fn windows(frames: &[(f64, Option<[f64; 3]>, usize)]) -> Vec<WindowL1> {
    let mut out: Vec<WindowL1> = Vec::new();
    for &(t, l1, version) in frames {
        let k = (t / WINDOW_S).floor().max(0.0) as usize;
        while out.len() <= k {
            let i = out.len() as f64;
            out.push(WindowL1 {
                start_s: i * WINDOW_S,
                end_s: (i + 1.0) * WINDOW_S,
                frames: 0,
                labelled: 0,
                mean_l1_px: None,
                versions: Vec::new(),
            });
        }
        let w = &mut out[k];
        w.frames += 1;
        if !w.versions.contains(&version) {
            w.versions.push(version);
        }
        if let Some(e) = l1 {
            let sum = w.mean_l1_px.unwrap_or([0.0; 3]);
            w.mean_l1_px = Some([sum[0] + e[0], sum[1] + e[1], sum[2] + e[2]]);
            w.labelled += 1;
        }
    }
    for w in &mut out {
        if let Some(s) = w.mean_l1_px.as_mut() {
            let n = w.labelled as f64;
            *s = [s[0] / n, s[1] / n, s[2] / n];
        }
    }
    out
}

/// Peak resident set size of this process, MB (Linux `VmHWM`; `None` elsewhere).
pub fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_average_the_labelled_frames_of_each_ten_seconds() {
        let w = windows(&[
            (0.0, Some([2.0, 4.0, 6.0]), 0),
            (9.9, Some([4.0, 8.0, 12.0]), 0),
            (10.0, None, 1),
            (25.0, Some([1.0, 1.0, 1.0]), 2),
        ]);
        assert_eq!(w.len(), 3);
        assert_eq!(w[0].mean_l1_px, Some([3.0, 6.0, 9.0]));
        assert_eq!((w[0].frames, w[0].labelled), (2, 2));
        assert_eq!(w[1].mean_l1_px, None);
        assert_eq!(w[1].versions, vec![1]);
        assert_eq!(w[2].start_s, 20.0);
        assert_eq!(w[2].mean_l1_px, Some([1.0, 1.0, 1.0]));
    }
}
