//! Continuous drives along the corridor (`adacrop synth --sequence`): a smooth, bounded,
//! physically consistent trajectory, frame and IMU time stamps, and the simulated IMU.
//!
//! The robot drives along the rows at a constant ground speed [`SPEED_M_S`] (distance along
//! the rows `y = v t`). Its lateral offset is a sum of [`OFFSET_TERMS`] low-frequency sinusoids
//! of the distance (random wavelengths and phases drawn from the seed), and its heading is
//! exactly the slope of that path, `heading = atan(d offset / d y)`, so the offset never jumps
//! and the heading matches the motion. The amplitudes are scaled so that `|offset|` stays within
//! the bound (the rig's `s/2 - robot_width/2`, or `--max-offset-m` if smaller, minus
//! [`OFFSET_MARGIN`] of it) and `|heading|` within `--heading-deg`, for every distance. Pitch and
//! roll are ground bumps: sums of shorter sinusoids of the distance, bounded by `--pitch-deg`
//! and `--roll-deg`.
//!
//! The IMU samples roll and pitch at `imu_hz` with Gaussian noise of `imu_sigma_deg` plus a
//! constant bias per sequence, drawn uniformly in `[-imu_sigma_deg, +imu_sigma_deg]` (one bias
//! for roll, one for pitch).

use std::f64::consts::TAU;

use adacrop_geometry::Pose;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::error::SynthError;
use crate::generate::PoseRanges;

/// Ground speed along the rows, m/s.
pub const SPEED_M_S: f64 = 0.5;
/// Number of sinusoids in the lateral offset.
pub const OFFSET_TERMS: usize = 3;
/// Fraction of the offset bound kept free as a margin.
pub const OFFSET_MARGIN: f64 = 0.1;
/// Number of sinusoids in each of pitch and roll.
const BUMP_TERMS: usize = 3;

/// One sinusoid `amp * sin(TAU * y / wavelength + phase)` of the distance `y`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Wave {
    amp: f64,
    wavelength_m: f64,
    phase: f64,
}

impl Wave {
    fn value(&self, y: f64) -> f64 {
        self.amp * (TAU * y / self.wavelength_m + self.phase).sin()
    }
    fn slope(&self, y: f64) -> f64 {
        self.amp * TAU / self.wavelength_m * (TAU * y / self.wavelength_m + self.phase).cos()
    }
}

/// Draw `n` waves with wavelengths in `[lo, hi]` metres, relative weights in `[0.5, 1]`, and
/// scale them so that the sum of amplitudes is `bound` and (when `slope_bound` is given) the
/// sum of `amp * TAU / wavelength` is at most it.
fn draw_waves(
    rng: &mut ChaCha8Rng,
    n: usize,
    (lo, hi): (f64, f64),
    bound: f64,
    slope_bound: Option<f64>,
) -> Vec<Wave> {
    let mut waves: Vec<Wave> = (0..n)
        .map(|_| Wave {
            amp: rng.random_range(0.5..=1.0),
            wavelength_m: rng.random_range(lo..=hi),
            phase: rng.random_range(0.0..TAU),
        })
        .collect();
    let sum: f64 = waves.iter().map(|w| w.amp).sum();
    let slope_sum: f64 = waves.iter().map(|w| w.amp * TAU / w.wavelength_m).sum();
    let mut scale = if sum > 0.0 { bound / sum } else { 0.0 };
    if let Some(s) = slope_bound
        && slope_sum > 0.0
    {
        scale = scale.min(s / slope_sum);
    }
    for w in &mut waves {
        w.amp *= scale;
    }
    waves
}

/// A continuous drive: the pose as a function of time.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    offset: Vec<Wave>,
    pitch: Vec<Wave>,
    roll: Vec<Wave>,
    offset_bound_m: f64,
}

impl Trajectory {
    /// Draw a drive for `seed` within `ranges` on a rig whose physical offset bound is
    /// `physical_m` (`s/2 - robot_width/2`).
    pub fn new(seed: u64, ranges: &PoseRanges, physical_m: f64) -> Result<Self, SynthError> {
        ranges.validate()?;
        if !physical_m.is_finite() || physical_m < 0.0 {
            return Err(SynthError::Request(format!(
                "physical offset bound must be >= 0 m, got {physical_m}"
            )));
        }
        let o_max = ranges
            .max_offset_m
            .map_or(physical_m, |o| o.min(physical_m));
        let offset_bound_m = o_max * (1.0 - OFFSET_MARGIN);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(7);
        let offset = draw_waves(
            &mut rng,
            OFFSET_TERMS,
            (6.0, 30.0),
            offset_bound_m,
            Some(ranges.heading_deg.to_radians().tan()),
        );
        let pitch = draw_waves(
            &mut rng,
            BUMP_TERMS,
            (0.8, 4.0),
            ranges.pitch_deg.to_radians(),
            None,
        );
        let roll = draw_waves(
            &mut rng,
            BUMP_TERMS,
            (0.8, 4.0),
            ranges.roll_deg.to_radians(),
            None,
        );
        Ok(Self {
            offset,
            pitch,
            roll,
            offset_bound_m,
        })
    }

    /// The largest |offset| the drive can reach, metres (the bound less the margin).
    pub fn offset_bound_m(&self) -> f64 {
        self.offset_bound_m
    }

    /// The pose `t` seconds into the drive.
    pub fn pose_at(&self, t: f64) -> Pose {
        let y = SPEED_M_S * t;
        let sum = |ws: &[Wave]| ws.iter().map(|w| w.value(y)).sum::<f64>();
        let slope: f64 = self.offset.iter().map(|w| w.slope(y)).sum();
        Pose {
            lateral_offset_m: sum(&self.offset),
            heading: slope.atan(),
            pitch: sum(&self.pitch),
            roll: sum(&self.roll),
        }
    }
}

/// Timing of a sequence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SequenceTiming {
    /// Duration, seconds (> 0).
    pub seconds: f64,
    /// Camera frame rate, Hz (> 0).
    pub fps: f64,
    /// IMU sample rate, Hz (>= fps).
    pub imu_hz: f64,
}

impl Default for SequenceTiming {
    fn default() -> Self {
        Self {
            seconds: 10.0,
            fps: 15.0,
            imu_hz: 200.0,
        }
    }
}

/// The first stamp of every synthetic sequence, nanoseconds.
pub const T0_NS: i64 = 0;

impl SequenceTiming {
    /// Check the values (finite, seconds > 0, 0 < fps <= 1000, fps <= imu_hz <= 100000, at
    /// most 10,000,000 frames).
    pub fn validate(&self) -> Result<(), SynthError> {
        if !self.seconds.is_finite() || self.seconds <= 0.0 {
            return Err(SynthError::Request(format!(
                "--seconds must be > 0, got {}",
                self.seconds
            )));
        }
        if !self.fps.is_finite() || self.fps <= 0.0 || self.fps > 1000.0 {
            return Err(SynthError::Request(format!(
                "--fps must lie in (0, 1000], got {}",
                self.fps
            )));
        }
        if !self.imu_hz.is_finite() || self.imu_hz < self.fps || self.imu_hz > 100_000.0 {
            return Err(SynthError::Request(format!(
                "--imu-hz must lie in [--fps, 100000] = [{}, 100000], got {}",
                self.fps, self.imu_hz
            )));
        }
        let frames = self.frames();
        if !(1..=10_000_000).contains(&frames) {
            return Err(SynthError::Request(format!(
                "--seconds {} at --fps {} gives {frames} frames (1 to 10,000,000 allowed)",
                self.seconds, self.fps
            )));
        }
        Ok(())
    }

    /// Number of frames: those with `i / fps < seconds` (at least 1 for any seconds > 0).
    pub fn frames(&self) -> usize {
        let n = (self.seconds * self.fps).ceil();
        if n.is_finite() && n >= 1.0 {
            (n as usize).min(usize::MAX / 2)
        } else {
            0
        }
    }

    /// Number of IMU samples: those with `j / imu_hz <= last frame time` plus one past it, so
    /// every frame stamp lies between two samples.
    pub fn imu_samples(&self) -> usize {
        let last = (self.frames().saturating_sub(1)) as f64 / self.fps;
        (last * self.imu_hz).floor() as usize + 2
    }

    /// Stamp of frame `i`, nanoseconds: `T0_NS + round(i * 1e9 / fps)`.
    pub fn frame_stamp_ns(&self, i: usize) -> i64 {
        T0_NS + (i as f64 * 1e9 / self.fps).round() as i64
    }

    /// Stamp of IMU sample `j`, nanoseconds.
    pub fn imu_stamp_ns(&self, j: usize) -> i64 {
        T0_NS + (j as f64 * 1e9 / self.imu_hz).round() as i64
    }
}

/// One IMU sample, a line of `imu.jsonl`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImuSample {
    /// Time, nanoseconds (same clock as the frames' `stamp_ns`).
    pub stamp_ns: i64,
    /// Measured roll, degrees, + = right side down.
    pub roll_deg: f64,
    /// Measured pitch, degrees, + = nose up.
    pub pitch_deg: f64,
}

/// The simulated IMU readings of a drive, and its biases (degrees).
#[derive(Debug, Clone, PartialEq)]
pub struct ImuTrace {
    /// The samples, stamps strictly increasing.
    pub samples: Vec<ImuSample>,
    /// The constant roll bias, degrees.
    pub roll_bias_deg: f64,
    /// The constant pitch bias, degrees.
    pub pitch_bias_deg: f64,
}

impl ImuTrace {
    /// Sample `trajectory` with noise `sigma_deg` and a bias per sequence in `[-sigma, sigma]`.
    pub fn simulate(
        trajectory: &Trajectory,
        timing: &SequenceTiming,
        sigma_deg: f64,
        seed: u64,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(11);
        let sigma = if sigma_deg.is_finite() && sigma_deg > 0.0 {
            sigma_deg
        } else {
            0.0
        };
        let bias = |rng: &mut ChaCha8Rng| {
            if sigma > 0.0 {
                rng.random_range(-sigma..=sigma)
            } else {
                0.0
            }
        };
        let roll_bias_deg = bias(&mut rng);
        let pitch_bias_deg = bias(&mut rng);
        let normal = Normal::new(0.0, sigma).ok();
        let noise = |rng: &mut ChaCha8Rng| normal.map_or(0.0, |n| n.sample(rng));
        let samples = (0..timing.imu_samples())
            .map(|j| {
                let stamp_ns = timing.imu_stamp_ns(j);
                let pose = trajectory.pose_at((stamp_ns - T0_NS) as f64 * 1e-9);
                let roll_deg = pose.roll.to_degrees() + roll_bias_deg + noise(&mut rng);
                let pitch_deg = pose.pitch.to_degrees() + pitch_bias_deg + noise(&mut rng);
                ImuSample {
                    stamp_ns,
                    roll_deg,
                    pitch_deg,
                }
            })
            .collect();
        Self {
            samples,
            roll_bias_deg,
            pitch_bias_deg,
        }
    }

    /// The roll, degrees, linearly interpolated at `stamp_ns` (clamped to the first/last sample).
    pub fn roll_at(&self, stamp_ns: i64) -> Option<f64> {
        let s = &self.samples;
        let first = s.first()?;
        let last = s.last()?;
        if stamp_ns <= first.stamp_ns {
            return Some(first.roll_deg);
        }
        if stamp_ns >= last.stamp_ns {
            return Some(last.roll_deg);
        }
        let k = s.partition_point(|x| x.stamp_ns <= stamp_ns);
        let (a, b) = (s.get(k.checked_sub(1)?)?, s.get(k)?);
        let f = (stamp_ns - a.stamp_ns) as f64 / (b.stamp_ns - a.stamp_ns) as f64;
        Some(a.roll_deg + f * (b.roll_deg - a.roll_deg))
    }

    /// The samples as JSON lines (`imu.jsonl`).
    pub fn to_jsonl(&self) -> Result<String, SynthError> {
        let mut out = String::new();
        for s in &self.samples {
            let line = serde_json::to_string(s)
                .map_err(|e| SynthError::Request(format!("cannot serialise imu.jsonl: {e}")))?;
            out.push_str(&line);
            out.push('\n');
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ranges() -> PoseRanges {
        PoseRanges::default()
    }

    #[test]
    fn trajectory_stays_within_bounds_over_a_long_drive() {
        let r = ranges();
        let phys = 0.5 * (0.76 - 0.32);
        for seed in 0..5 {
            let tr = Trajectory::new(seed, &r, phys).expect("trajectory");
            let mut peak = [0.0f64; 4];
            let mut t = 0.0;
            while t <= 600.0 {
                let p = tr.pose_at(t);
                assert!(p.lateral_offset_m.abs() <= phys * (1.0 - OFFSET_MARGIN) + 1e-12);
                assert!(p.heading.to_degrees().abs() <= r.heading_deg + 1e-9);
                assert!(p.pitch.to_degrees().abs() <= r.pitch_deg + 1e-9);
                assert!(p.roll.to_degrees().abs() <= r.roll_deg + 1e-9);
                for (k, v) in [p.lateral_offset_m, p.heading, p.pitch, p.roll]
                    .iter()
                    .enumerate()
                {
                    peak[k] = peak[k].max(v.abs());
                }
                t += 0.05;
            }
            // It actually moves: uses a good part of each range.
            assert!(
                peak[0] > 0.3 * tr.offset_bound_m(),
                "offset peak {}",
                peak[0]
            );
            assert!(peak[1] > 0.005, "heading peak {}", peak[1]);
            assert!(peak[2] > 0.3 * r.pitch_deg.to_radians());
            assert!(peak[3] > 0.3 * r.roll_deg.to_radians());
        }
    }

    #[test]
    fn max_offset_flag_tightens_the_bound() {
        let r = PoseRanges {
            max_offset_m: Some(0.05),
            ..ranges()
        };
        let tr = Trajectory::new(3, &r, 0.22).expect("trajectory");
        for i in 0..6000 {
            assert!(tr.pose_at(i as f64 * 0.1).lateral_offset_m.abs() <= 0.045 + 1e-12);
        }
    }

    #[test]
    fn heading_is_the_slope_of_the_path_and_nothing_jumps() {
        let tr = Trajectory::new(42, &ranges(), 0.22).expect("trajectory");
        let dt = 1.0 / 15.0;
        let dy = SPEED_M_S * dt;
        let max_tan = ranges().heading_deg.to_radians().tan();
        for i in 0..9000 {
            let t = i as f64 * dt;
            let (a, b) = (tr.pose_at(t), tr.pose_at(t + dt));
            let d_off = b.lateral_offset_m - a.lateral_offset_m;
            assert!(d_off.abs() <= dy * max_tan + 1e-12, "offset jump {d_off}");
            // Finite-difference slope matches the heading at the midpoint.
            let mid = tr.pose_at(t + dt / 2.0);
            assert!(
                ((d_off / dy).atan() - mid.heading).abs() < 2e-3,
                "heading {} vs slope {}",
                mid.heading,
                (d_off / dy).atan()
            );
            assert!((b.heading - a.heading).abs() < 0.01, "heading jump");
            assert!((b.roll - a.roll).abs() < 0.02, "roll jump");
        }
    }

    #[test]
    fn same_seed_same_drive_other_seed_other_drive() {
        let a = Trajectory::new(1, &ranges(), 0.22).expect("a");
        let b = Trajectory::new(1, &ranges(), 0.22).expect("b");
        let c = Trajectory::new(2, &ranges(), 0.22).expect("c");
        assert_eq!(a, b);
        assert_ne!(a.pose_at(3.0), c.pose_at(3.0));
    }

    #[test]
    fn imu_roll_matches_the_trajectory_within_noise_and_bias() {
        let tr = Trajectory::new(5, &ranges(), 0.22).expect("trajectory");
        let timing = SequenceTiming {
            seconds: 60.0,
            fps: 15.0,
            imu_hz: 200.0,
        };
        let sigma = 0.5;
        let imu = ImuTrace::simulate(&tr, &timing, sigma, 5);
        assert!(imu.roll_bias_deg.abs() <= sigma);
        assert!(
            imu.samples
                .windows(2)
                .all(|w| w[0].stamp_ns < w[1].stamp_ns)
        );
        let errs: Vec<f64> = imu
            .samples
            .iter()
            .map(|s| s.roll_deg - tr.pose_at(s.stamp_ns as f64 * 1e-9).roll.to_degrees())
            .collect();
        let n = errs.len() as f64;
        let mean = errs.iter().sum::<f64>() / n;
        let std = (errs.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n).sqrt();
        assert!((mean - imu.roll_bias_deg).abs() < 0.03, "mean {mean}");
        assert!((std - sigma).abs() < 0.03, "std {std}");
        // Interpolation between two samples stays between them.
        let s0 = imu.samples[3];
        let s1 = imu.samples[4];
        let mid = imu.roll_at((s0.stamp_ns + s1.stamp_ns) / 2).expect("roll");
        assert!((mid - 0.5 * (s0.roll_deg + s1.roll_deg)).abs() < 1e-6);
    }

    #[test]
    fn timing_validation_and_stamps() {
        let ok = SequenceTiming {
            seconds: 0.4,
            fps: 15.0,
            imu_hz: 200.0,
        };
        assert!(ok.validate().is_ok());
        assert_eq!(ok.frames(), 6);
        let stamps: Vec<i64> = (0..ok.frames()).map(|i| ok.frame_stamp_ns(i)).collect();
        for w in stamps.windows(2) {
            assert!((w[1] - w[0] - (1e9f64 / 15.0) as i64).abs() <= 1);
        }
        let last = ok.frame_stamp_ns(ok.frames() - 1);
        assert!(ok.imu_stamp_ns(ok.imu_samples() - 1) >= last);
        for bad in [
            SequenceTiming { fps: 0.0, ..ok },
            SequenceTiming { seconds: 0.0, ..ok },
            SequenceTiming {
                seconds: -1.0,
                ..ok
            },
            SequenceTiming { imu_hz: 10.0, ..ok },
            SequenceTiming {
                fps: f64::NAN,
                ..ok
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
